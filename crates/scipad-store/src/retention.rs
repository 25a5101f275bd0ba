//! Which checkpoints to keep: the last K, every M-th step, the best N by an evaluation
//! metric. [`plan_retention`] decides (a pure function); [`Store::apply_retention`] deletes.

use std::collections::{BTreeMap, BTreeSet};

use crate::error::{Result, StoreError};
use crate::layout;
use crate::store::Store;

/// Whether smaller or larger metric values are better.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Goal {
    /// E.g. Abs Rel, RMSE, ATE.
    LowerIsBetter,
    /// E.g. δ < 1.25.
    HigherIsBetter,
}

/// Keep the best `n` checkpoints by `metric`.
#[derive(Debug, Clone, PartialEq)]
pub struct KeepBest {
    pub n: usize,
    /// Metric name as written in the evaluation results (e.g. `eigen/abs_rel`); used by
    /// [`Store::apply_retention`] to read values from the run's evaluation index.
    pub metric: String,
    pub goal: Goal,
}

/// A retention policy. A checkpoint is kept if any rule keeps it; the newest is always kept.
#[derive(Debug, Clone, PartialEq)]
pub struct RetentionPolicy {
    /// Keep the newest `keep_last` checkpoints (at least the newest one is always kept).
    pub keep_last: usize,
    /// Keep every checkpoint whose step is a multiple of this (`None` or 0: off).
    pub keep_every: Option<u64>,
    /// Keep the best N by an evaluation metric (`None`: off).
    pub keep_best: Option<KeepBest>,
    /// With `keep_best`, keep checkpoints that have no metric value yet: they may turn out
    /// to be among the best once evaluated, so they are not yet superseded. On by default;
    /// turn off only when no evaluator runs (or nothing would ever be deleted).
    pub keep_unevaluated: bool,
}

impl Default for RetentionPolicy {
    /// Keep the last 3; nothing else.
    fn default() -> Self {
        RetentionPolicy {
            keep_last: 3,
            keep_every: None,
            keep_best: None,
            keep_unevaluated: true,
        }
    }
}

/// Steps of `checkpoints` to delete under `policy`, ascending. `metrics` maps step → value of
/// the `keep_best` metric (steps missing from it are unevaluated; NaN counts as evaluated
/// and worst). Ties between equal values go to the newer step. The newest checkpoint is never
/// in the result.
pub fn plan_retention(
    checkpoints: &[u64],
    policy: &RetentionPolicy,
    metrics: &BTreeMap<u64, f64>,
) -> Vec<u64> {
    let steps: BTreeSet<u64> = checkpoints.iter().copied().collect();
    let mut keep: BTreeSet<u64> = steps
        .iter()
        .rev()
        .take(policy.keep_last.max(1))
        .copied()
        .collect();
    if let Some(m) = policy.keep_every.filter(|&m| m > 0) {
        keep.extend(steps.iter().filter(|&&s| s % m == 0));
    }
    if let Some(best) = &policy.keep_best {
        let mut scored: Vec<(u64, f64)> = Vec::new();
        for &s in &steps {
            match metrics.get(&s) {
                Some(&v) => scored.push((s, v)),
                None if policy.keep_unevaluated => {
                    keep.insert(s);
                }
                None => {}
            }
        }
        // Best first: NaN last, then by value in the goal's direction, then newer step first.
        scored.sort_by(|&(sa, a), &(sb, b)| {
            let by_value = match (a.is_nan(), b.is_nan()) {
                (true, true) => std::cmp::Ordering::Equal,
                (true, false) => std::cmp::Ordering::Greater,
                (false, true) => std::cmp::Ordering::Less,
                (false, false) => match best.goal {
                    Goal::LowerIsBetter => a.total_cmp(&b),
                    Goal::HigherIsBetter => b.total_cmp(&a),
                },
            };
            by_value.then(sb.cmp(&sa))
        });
        keep.extend(
            scored
                .iter()
                .filter(|(_, v)| !v.is_nan())
                .take(best.n)
                .map(|&(s, _)| s),
        );
    }
    steps.difference(&keep).copied().collect()
}

/// What [`Store::apply_retention`] did.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct RetentionReport {
    /// Committed checkpoints deleted, ascending.
    pub deleted: Vec<u64>,
    /// Committed checkpoints kept, ascending.
    pub kept: Vec<u64>,
    /// The newest checkpoint that verified, protected whatever the plan said.
    pub protected: Option<u64>,
    /// Uncommitted folders (parts without a manifest, older than the newest checkpoint)
    /// removed.
    pub orphans_removed: Vec<u64>,
}

impl Store {
    /// Applies `policy` to `run`. `metrics` gives the `keep_best` values by step; `None` reads
    /// them from the run's evaluation index ([`Store::read_eval_index`]).
    ///
    /// The newest checkpoint that verifies (sizes and SHA-256, streamed: each pass downloads
    /// it once) is never deleted, even if the plan would (e.g. the newest listed one is
    /// corrupt). Each deletion removes the manifest first, so a
    /// half-deleted checkpoint is invisible, then every other object in its folder (parts,
    /// evaluation results). Entries of the evaluation index are kept as history.
    /// Uncommitted folders older than the newest committed checkpoint (left by killed
    /// writers) are removed too; newer ones may be uploads in progress and are left alone.
    pub async fn apply_retention(
        &self,
        run: &str,
        policy: &RetentionPolicy,
        metrics: Option<&BTreeMap<u64, f64>>,
    ) -> Result<RetentionReport> {
        let listed = self.list_checkpoints(run).await?;
        let steps: Vec<u64> = listed.iter().map(|c| c.step).collect();
        let from_index;
        let metrics = match (metrics, &policy.keep_best) {
            (Some(m), _) => m,
            (None, Some(best)) => {
                from_index = match self.read_eval_index(run).await? {
                    Some(index) => index.metric(&best.metric),
                    None => BTreeMap::new(),
                };
                &from_index
            }
            (None, None) => {
                from_index = BTreeMap::new();
                &from_index
            }
        };
        let mut delete: BTreeSet<u64> = plan_retention(&steps, policy, metrics)
            .into_iter()
            .collect();

        let mut protected = None;
        for info in listed.iter().rev() {
            match self.verify_checkpoint(info).await {
                Ok(()) => {
                    protected = Some(info.step);
                    break;
                }
                Err(e @ StoreError::Corrupt { .. }) => {
                    tracing::warn!(
                        "retention: checkpoint {} does not verify: {e}",
                        info.location
                    );
                }
                Err(e) => return Err(e),
            }
        }
        if let Some(p) = protected {
            delete.remove(&p);
        }

        for &step in &delete {
            self.delete_checkpoint(run, step).await?;
        }

        let mut orphans_removed = Vec::new();
        if let Some(&newest) = steps.last() {
            let committed: BTreeSet<u64> = steps.iter().copied().collect();
            let mut folders = BTreeSet::new();
            for m in self.list(&layout::checkpoints_dir(run)).await? {
                if let Some(step) = m
                    .location
                    .parts()
                    .nth(3)
                    .and_then(|p| layout::parse_step_dir(p.as_ref()))
                {
                    folders.insert(step);
                }
            }
            for step in folders {
                if step < newest && !committed.contains(&step) && !delete.contains(&step) {
                    // Re-check: a manifest could be unreadable rather than absent.
                    if self.exists(&layout::manifest_key(run, step)).await? {
                        continue;
                    }
                    self.delete_folder(&layout::checkpoint_dir(run, step))
                        .await?;
                    orphans_removed.push(step);
                }
            }
        }

        let kept = steps
            .iter()
            .copied()
            .filter(|s| !delete.contains(s))
            .collect();
        Ok(RetentionReport {
            deleted: delete.into_iter().collect(),
            kept,
            protected,
            orphans_removed,
        })
    }

    /// Deletes one checkpoint: the manifest first (it is invisible from then on), then every
    /// other object in its folder. Deleting a missing checkpoint is not an error.
    pub async fn delete_checkpoint(&self, run: &str, step: u64) -> Result<()> {
        layout::check_name("run name", run)?;
        self.delete(&layout::manifest_key(run, step)).await?;
        self.delete_folder(&layout::checkpoint_dir(run, step))
            .await?;
        tracing::info!(
            "deleted checkpoint {}",
            self.location(&layout::checkpoint_dir(run, step))
        );
        Ok(())
    }

    async fn delete_folder(&self, dir: &str) -> Result<()> {
        for m in self.list(dir).await? {
            self.delete(m.location.as_ref()).await?;
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn metrics(pairs: &[(u64, f64)]) -> BTreeMap<u64, f64> {
        pairs.iter().copied().collect()
    }

    #[test]
    fn keep_last_two() {
        let p = RetentionPolicy {
            keep_last: 2,
            ..Default::default()
        };
        let steps = [500, 1000, 1500, 2000, 2500];
        assert_eq!(
            plan_retention(&steps, &p, &BTreeMap::new()),
            [500, 1000, 1500]
        );
        // Unsorted input, duplicates: same answer.
        assert_eq!(
            plan_retention(&[2500, 500, 2000, 1000, 1500, 500], &p, &BTreeMap::new()),
            [500, 1000, 1500]
        );
        assert!(plan_retention(&[], &p, &BTreeMap::new()).is_empty());
    }

    #[test]
    fn keep_last_zero_still_keeps_the_newest() {
        let p = RetentionPolicy {
            keep_last: 0,
            ..Default::default()
        };
        assert_eq!(plan_retention(&[1, 2, 3], &p, &BTreeMap::new()), [1, 2]);
    }

    #[test]
    fn keep_last_two_and_every_thousand() {
        let p = RetentionPolicy {
            keep_last: 2,
            keep_every: Some(1000),
            ..Default::default()
        };
        let steps = [500, 1000, 1500, 2000, 2500, 3000, 3500];
        assert_eq!(
            plan_retention(&steps, &p, &BTreeMap::new()),
            [500, 1500, 2500]
        );
        let off = RetentionPolicy {
            keep_every: Some(0),
            ..p
        };
        assert_eq!(
            plan_retention(&steps, &off, &BTreeMap::new()),
            [500, 1000, 1500, 2000, 2500]
        );
    }

    #[test]
    fn keep_best_one_by_abs_rel_lower_is_better() {
        let p = RetentionPolicy {
            keep_last: 2,
            keep_every: Some(1000),
            keep_best: Some(KeepBest {
                n: 1,
                metric: "eigen/abs_rel".into(),
                goal: Goal::LowerIsBetter,
            }),
            keep_unevaluated: true,
        };
        let steps = [500, 1000, 1500, 2000, 2500, 3000, 3500];
        // 1500 is the best (0.11); 3500 is not evaluated yet but is among the last 2 anyway.
        let m = metrics(&[
            (500, 0.20),
            (1000, 0.15),
            (1500, 0.11),
            (2000, 0.12),
            (2500, 0.13),
            (3000, 0.14),
        ]);
        assert_eq!(plan_retention(&steps, &p, &m), [500, 2500]);
        // Higher is better: 500 (0.20) is kept instead of 1500.
        let hi = RetentionPolicy {
            keep_best: Some(KeepBest {
                goal: Goal::HigherIsBetter,
                ..p.keep_best.clone().unwrap()
            }),
            ..p.clone()
        };
        assert_eq!(plan_retention(&steps, &hi, &m), [1500, 2500]);
    }

    #[test]
    fn keep_best_unevaluated_nan_and_ties() {
        let best = |n| {
            Some(KeepBest {
                n,
                metric: "abs_rel".into(),
                goal: Goal::LowerIsBetter,
            })
        };
        let p = RetentionPolicy {
            keep_last: 1,
            keep_every: None,
            keep_best: best(1),
            keep_unevaluated: true,
        };
        let steps = [1, 2, 3, 4, 5];
        // 2 is not evaluated: kept while keep_unevaluated; NaN (3) is never "best".
        let m = metrics(&[(1, 0.3), (3, f64::NAN), (4, 0.2)]);
        assert_eq!(plan_retention(&steps, &p, &m), [1, 3]);
        let no_pending = RetentionPolicy {
            keep_unevaluated: false,
            ..p.clone()
        };
        assert_eq!(plan_retention(&steps, &no_pending, &m), [1, 2, 3]);
        // Ties go to the newer step.
        let tie = metrics(&[(1, 0.2), (2, 0.2), (3, 0.2), (4, 0.2)]);
        assert_eq!(plan_retention(&steps, &p, &tie), [1, 2, 3]);
        // Best 0 keeps only by the other rules (plus unevaluated 5, which is last anyway).
        let zero = RetentionPolicy {
            keep_best: best(0),
            ..p
        };
        assert_eq!(plan_retention(&steps, &zero, &tie), [1, 2, 3, 4]);
    }
}
