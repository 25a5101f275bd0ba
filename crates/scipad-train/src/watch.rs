//! The evaluation service (`scipad-eval watch`): every committed checkpoint of a store is
//! evaluated once, its results and report written next to it, and the run's results index
//! updated.
//!
//! Each poll lists the checkpoints of one run (or of every run under `runs/`), and for each
//! step without `eval/results.json`: downloads and verifies every part against the manifest
//! (a corrupt checkpoint is skipped with a warning naming it, and not retried by this
//! process), evaluates it with [`evaluate_checkpoint`] on the configured split, uploads the
//! report files ([`scipad_store::Store::put_eval_file`]), then creates `results.json`
//! (conditional create: the marker that the step is done; losing that race to another watcher
//! is fine) and inserts the result into `eval_index.json`. With a [`KeepBest`] policy the run's
//! retention is applied afterwards. A restart re-lists and evaluates only what has no
//! `results.json`, so the service is idempotent.

use std::collections::{BTreeMap, BTreeSet};
use std::path::{Path, PathBuf};
use std::time::Duration;

use object_store::path::Path as StorePath;
use scipad_eval::odometry::Alignment;
use scipad_eval::protocol::Protocol;
use scipad_store::{
    BlockingStore, CheckpointInfo, EvalResult, Goal, KeepBest, RetentionPolicy, StoreError,
    StoreOptions,
};

use scipad_telemetry::metrics;

use crate::config::BackendKind;
use crate::evaluate::{
    evaluate_checkpoint, CheckpointEvalOptions, CheckpointReport, EvalError, VeloDepth,
};

/// Why the watcher stopped.
#[derive(Debug, thiserror::Error)]
pub enum WatchError {
    #[error(transparent)]
    Store(#[from] StoreError),
    #[error(transparent)]
    Eval(#[from] EvalError),
    #[error("{path}: {message}")]
    Io { path: PathBuf, message: String },
    #[error("report: {0}")]
    Report(String),
}

pub type Result<T, E = WatchError> = std::result::Result<T, E>;

/// What [`watch`] evaluates, where, and how often.
#[derive(Debug, Clone)]
pub struct WatchOptions {
    /// Store URL (folder, `file://`, `s3://bucket/prefix`, `memory://`).
    pub store: String,
    pub store_options: StoreOptions,
    /// One run, or `None`: every run under `runs/`.
    pub run: Option<String>,
    /// Dataset root and split file (see [`CheckpointEvalOptions`]).
    pub data: String,
    pub split: PathBuf,
    pub depth: bool,
    pub odometry: bool,
    pub backend: Option<BackendKind>,
    pub protocol: Protocol,
    pub median_scaling: bool,
    pub velo_depth: VeloDepth,
    pub align: Alignment,
    pub batch_size: usize,
    /// The student or the teacher of multi-frame checkpoints.
    pub depth_branch: crate::model::DepthBranch,
    /// See [`CheckpointEvalOptions::backend_check`].
    pub backend_check: bool,
    /// Also render report.html + report.md with this many depth samples.
    pub report_samples: Option<usize>,
    /// Time between polls.
    pub poll_interval: Duration,
    /// Process what exists now, then return.
    pub once: bool,
    /// Best-N retention by an evaluation metric after each poll that evaluated something.
    pub keep_best: Option<KeepBest>,
    /// Local scratch folder (checkpoint parts and evaluation outputs, removed after use).
    pub scratch: PathBuf,
}

/// A checkpoint that was passed over, and why.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct SkippedEval {
    pub run: String,
    pub step: u64,
    /// URL of the checkpoint folder.
    pub location: String,
    pub reason: String,
}

/// What [`watch`] did (over all polls).
#[derive(Debug, Clone, Default)]
pub struct WatchSummary {
    pub polls: usize,
    /// (run, step) evaluated by this process, with results written.
    pub evaluated: Vec<(String, u64)>,
    /// Evaluated here, but another watcher's `results.json` came first.
    pub lost_race: Vec<(String, u64)>,
    /// Checkpoints that do not verify (each also logged).
    pub skipped: Vec<SkippedEval>,
    /// Checkpoints found already evaluated (last poll).
    pub already_evaluated: usize,
    /// Steps deleted by retention.
    pub deleted: Vec<(String, u64)>,
}

/// `Goal` of a metric name: δ accuracies (`a1`, `a2`, `a3`) are better high, errors low.
pub fn metric_goal(metric: &str) -> Goal {
    let last = metric.rsplit('/').next().unwrap_or(metric);
    if matches!(last, "a1" | "a2" | "a3") {
        Goal::HigherIsBetter
    } else {
        Goal::LowerIsBetter
    }
}

/// Flat metric names of a report: `<protocol>/<metric>` for depth (e.g. `eigen/abs_rel`),
/// `odom/<sequence>/<metric>` per sequence and `odom/<metric>` (mean over sequences).
pub fn report_metrics(report: &CheckpointReport) -> BTreeMap<String, f64> {
    let mut m = BTreeMap::new();
    if let Some(d) = &report.depth {
        let proto = d.options.protocol.to_string();
        if let Ok(serde_json::Value::Object(o)) = serde_json::to_value(d.mean) {
            for (k, v) in o {
                if let Some(v) = v.as_f64() {
                    m.insert(format!("{proto}/{k}"), v);
                }
            }
        }
    }
    let mut sums: BTreeMap<&str, (f64, usize)> = BTreeMap::new();
    for q in &report.odometry {
        let r = &q.report;
        let vals = [
            ("ate_m", Some(r.ate_m)),
            ("rpe_trans_m", Some(r.rpe_trans_m)),
            ("rpe_rot_deg", Some(r.rpe_rot_deg)),
            ("t_err_percent", r.e_t_percent),
            ("r_err_deg_per_100m", r.e_r_deg_per_100m),
            ("snippet_ate_m", Some(q.monodepth2_snippet_ate.mean)),
        ];
        for (k, v) in vals {
            if let Some(v) = v {
                m.insert(format!("odom/{}/{k}", q.sequence), v);
                let e = sums.entry(k).or_insert((0.0, 0));
                e.0 += v;
                e.1 += 1;
            }
        }
    }
    for (k, (s, n)) in sums {
        m.insert(format!("odom/{k}"), s / n as f64);
    }
    m
}

/// Every run name under `runs/`.
fn list_runs(store: &BlockingStore) -> Result<Vec<String>> {
    let runs = store.run(|s| async move {
        let listed = s
            .object_store()
            .list_with_delimiter(Some(&StorePath::from("runs")))
            .await
            .map_err(|e| StoreError::Invalid {
                location: s.location("runs"),
                message: format!("cannot list runs: {e}"),
            })?;
        Ok(listed
            .common_prefixes
            .iter()
            .filter_map(|p| p.filename().map(str::to_string))
            .collect::<Vec<_>>())
    })?;
    Ok(runs)
}

/// Runs the service: polls until an error, or once with [`WatchOptions::once`].
pub fn watch(options: &WatchOptions) -> Result<WatchSummary> {
    let store = BlockingStore::open(&options.store, &options.store_options)?;
    let mut summary = WatchSummary::default();
    let mut bad: BTreeSet<(String, u64)> = BTreeSet::new();
    let m = metrics::eval();
    loop {
        summary.polls += 1;
        summary.already_evaluated = 0;
        m.polls.inc();
        let runs = match &options.run {
            Some(r) => vec![r.clone()],
            None => list_runs(&store)?,
        };
        for run in runs {
            let mut evaluated_any = false;
            for info in store.list_checkpoints(&run)? {
                let key = (run.clone(), info.step);
                if bad.contains(&key) {
                    continue;
                }
                if store.read_eval_result(&run, info.step)?.is_some() {
                    summary.already_evaluated += 1;
                    continue;
                }
                let outcome = evaluate_one(&store, options, &run, &info).inspect_err(|e| {
                    m.error(match e {
                        WatchError::Store(_) => "store",
                        _ => "evaluate",
                    })
                })?;
                match outcome {
                    Outcome::Done => {
                        evaluated_any = true;
                        summary.evaluated.push(key);
                        m.evaluated.inc();
                    }
                    Outcome::LostRace => {
                        summary.lost_race.push(key);
                        m.lost_race.inc();
                    }
                    Outcome::Corrupt(reason) => {
                        m.skipped.inc();
                        m.error("corrupt");
                        tracing::warn!(
                            "skipping checkpoint {} (run {run}, step {}): {reason}",
                            info.location,
                            info.step
                        );
                        summary.skipped.push(SkippedEval {
                            run: run.clone(),
                            step: info.step,
                            location: info.location.clone(),
                            reason,
                        });
                        bad.insert(key);
                    }
                }
            }
            if let (Some(best), true) = (&options.keep_best, evaluated_any) {
                let policy = RetentionPolicy {
                    keep_last: 1,
                    keep_every: None,
                    keep_best: Some(best.clone()),
                    keep_unevaluated: true,
                };
                let r = store.apply_retention(&run, &policy, None)?;
                if !r.deleted.is_empty() {
                    tracing::info!(
                        "run {run}: retention (best {} by {}) deleted steps {:?}",
                        best.n,
                        best.metric,
                        r.deleted
                    );
                }
                m.deleted.inc_by(r.deleted.len() as u64);
                summary
                    .deleted
                    .extend(r.deleted.iter().map(|&s| (run.clone(), s)));
            }
        }
        m.already_evaluated.set(summary.already_evaluated as f64);
        if options.once {
            return Ok(summary);
        }
        std::thread::sleep(options.poll_interval);
    }
}

enum Outcome {
    Done,
    LostRace,
    Corrupt(String),
}

fn io(path: &Path) -> impl Fn(std::io::Error) -> WatchError + '_ {
    move |e| WatchError::Io {
        path: path.to_path_buf(),
        message: e.to_string(),
    }
}

fn evaluate_one(
    store: &BlockingStore,
    options: &WatchOptions,
    run: &str,
    info: &CheckpointInfo,
) -> Result<Outcome> {
    tracing::info!(
        "evaluating {} (run {run}, step {})",
        info.location,
        info.step
    );
    let download = std::time::Instant::now();
    let ckpt = match store.read_checkpoint(run, info.step) {
        Ok(c) => c,
        Err(e @ StoreError::Corrupt { .. }) => return Ok(Outcome::Corrupt(e.to_string())),
        Err(e) => return Err(e.into()),
    };
    let work = options
        .scratch
        .join(format!("{run}-{:010}-{}", info.step, std::process::id()));
    let dir = work.join("checkpoint");
    let out = work.join("eval");
    let _ = std::fs::remove_dir_all(&work);
    std::fs::create_dir_all(&dir).map_err(io(&dir))?;
    for (name, bytes) in &ckpt.parts {
        let p = dir.join(name);
        std::fs::write(&p, bytes).map_err(io(&p))?;
    }
    drop(ckpt);
    metrics::eval()
        .download_seconds
        .observe(download.elapsed().as_secs_f64());
    let result = run_evaluation(store, options, run, info, &dir, &out);
    let _ = std::fs::remove_dir_all(&work);
    result
}

fn run_evaluation(
    store: &BlockingStore,
    options: &WatchOptions,
    run: &str,
    info: &CheckpointInfo,
    dir: &Path,
    out: &Path,
) -> Result<Outcome> {
    let opts = CheckpointEvalOptions {
        checkpoint: dir.to_path_buf(),
        data: options.data.clone(),
        split: options.split.clone(),
        backend: options.backend,
        depth: options.depth,
        odometry: options.odometry,
        protocol: options.protocol,
        median_scaling: options.median_scaling,
        velo_depth: options.velo_depth,
        align: options.align,
        out: out.to_path_buf(),
        batch_size: options.batch_size,
        depth_branch: options.depth_branch,
        backend_check: options.backend_check,
    };
    let evaluating = std::time::Instant::now();
    let report = evaluate_checkpoint(&opts, &mut |m| tracing::debug!("{m}"))?;
    std::fs::create_dir_all(out).map_err(io(out))?;
    let json_path = out.join("report.json");
    std::fs::write(&json_path, report.to_json()).map_err(io(&json_path))?;
    std::fs::write(out.join("report.txt"), report.format_table()).map_err(io(out))?;
    if let Some(samples) = options.report_samples {
        let inputs = crate::infer::checkpoint_report_inputs(&opts, &report, samples)?;
        scipad_eval::report::write_report(out, &inputs)
            .map_err(|e| WatchError::Report(e.to_string()))?;
    }
    metrics::eval()
        .evaluate_seconds
        .observe(evaluating.elapsed().as_secs_f64());
    let uploading = std::time::Instant::now();
    let mut files = Vec::new();
    for entry in std::fs::read_dir(out).map_err(io(out))? {
        let entry = entry.map_err(io(out))?;
        if entry.file_type().map_err(io(out))?.is_file() {
            files.push(entry.path());
        }
    }
    files.sort();
    for p in &files {
        let name = p.file_name().and_then(|n| n.to_str()).unwrap_or_default();
        if name == "results.json" {
            continue;
        }
        let bytes = std::fs::read(p).map_err(io(p))?;
        store.run({
            let (run, name) = (run.to_string(), name.to_string());
            let step = info.step;
            move |s| async move { s.put_eval_file(&run, step, &name, bytes).await }
        })?;
    }
    let metrics = report_metrics(&report);
    let mut result = EvalResult::new(info, metrics);
    result.details = serde_json::json!({
        "data": options.data,
        "split": options.split,
        "backend": report.backend,
        "files": files
            .iter()
            .filter_map(|p| p.file_name().and_then(|n| n.to_str()).map(str::to_string))
            .collect::<Vec<_>>(),
    });
    match store.write_eval_result(&result) {
        Ok(()) => {}
        Err(StoreError::AlreadyExists { location }) => {
            tracing::info!("{location}: another watcher recorded this step first");
            return Ok(Outcome::LostRace);
        }
        Err(e) => return Err(e.into()),
    }
    let recorded = result.clone();
    store.update_eval_index(run, move |index| index.insert(&recorded))?;
    let m = metrics::eval();
    m.upload_seconds.observe(uploading.elapsed().as_secs_f64());
    m.set_last_step(run, info.step);
    for (k, v) in &result.metrics {
        m.set_metric(run, k, *v);
    }
    tracing::info!(
        "evaluated {} (run {run}, step {}): {}",
        info.location,
        info.step,
        result
            .metrics
            .iter()
            .filter(|(k, _)| k.ends_with("abs_rel") || *k == "odom/ate_m")
            .map(|(k, v)| format!("{k} {v:.4}"))
            .collect::<Vec<_>>()
            .join(", ")
    );
    Ok(Outcome::Done)
}
