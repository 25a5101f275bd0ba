//! The ledger: which snippets each committed step used, kept in the store so that a
//! restarted coordinator still knows the steps its predecessor committed.
//!
//! The coordinator writes `runs/<run>/ledger.json` (the whole ledger and the step records so
//! far) when it commits a checkpoint step, before any rank hears of the commit, so rank 0's
//! checkpoint of step `s` is never in the store without a ledger that reaches `s`. A
//! coordinator resumed from checkpoint `s` keeps the file's steps `1..=s` (the steps after
//! it are redone) and goes on appending, so the run's final `coordinator.json` covers every
//! committed step once, across any number of restarts.

use serde::{Deserialize, Deserializer, Serialize};

use crate::coordinator::StepRecord;

/// The file's name inside the run's folder.
pub const LEDGER_FILE: &str = "ledger.json";
/// Its format; a file of another is not read (the report then starts at the checkpoint).
const FORMAT: u32 = 1;

/// The snippets of one committed step, by data rank.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct LedgerStep {
    pub step: u64,
    pub epoch: u32,
    pub snippets: Vec<u64>,
}

/// `ledger.json`.
#[derive(Debug, Clone, Deserialize)]
pub struct LedgerFile {
    pub format: u32,
    pub world_size: usize,
    pub steps_per_epoch: u64,
    /// Every committed step from 1, in order.
    pub ledger: Vec<LedgerStep>,
    pub steps: Vec<StepRecord>,
}

/// `ledger.json`'s bytes for these steps. Serialised from borrowed slices: the coordinator
/// writes it with its state locked, at every checkpoint step, so it copies nothing.
pub fn to_json(
    world_size: usize,
    steps_per_epoch: u64,
    ledger: &[LedgerStep],
    steps: &[StepRecord],
) -> Vec<u8> {
    #[derive(Serialize)]
    struct Out<'a> {
        format: u32,
        world_size: usize,
        steps_per_epoch: u64,
        ledger: &'a [LedgerStep],
        steps: &'a [StepRecord],
    }
    serde_json::to_vec(&Out {
        format: FORMAT,
        world_size,
        steps_per_epoch,
        ledger,
        steps,
    })
    .expect("ledger serialises")
}

impl LedgerFile {
    /// The file's steps `1..=step`, for a run of `world_size` data ranks and `steps_per_epoch`
    /// resumed from the checkpoint of `step`.
    ///
    /// # Errors
    /// Why the file cannot continue this run (another format, world or epoch length, or a gap
    /// before `step`), naming `location`.
    pub fn until(
        mut self,
        step: u64,
        world_size: usize,
        steps_per_epoch: u64,
        location: &str,
    ) -> Result<(Vec<LedgerStep>, Vec<StepRecord>), String> {
        if self.format != FORMAT {
            return Err(format!(
                "{location}: format {} (this build reads {FORMAT})",
                self.format
            ));
        }
        if (self.world_size, self.steps_per_epoch) != (world_size, steps_per_epoch) {
            return Err(format!(
                "{location} was written for {} data ranks and {} steps per epoch, this run has \
                 {world_size} and {steps_per_epoch}",
                self.world_size, self.steps_per_epoch
            ));
        }
        self.ledger.retain(|l| l.step <= step);
        self.steps.retain(|r| r.step <= step);
        if let Some((i, l)) = self
            .ledger
            .iter()
            .enumerate()
            .find(|(i, l)| l.step != *i as u64 + 1)
        {
            return Err(format!(
                "{location}: entry {i} is step {}, expected step {}",
                l.step,
                i + 1
            ));
        }
        if (self.ledger.len() as u64) < step {
            return Err(format!(
                "{location} reaches step {}, the checkpoint step {step}",
                self.ledger.len()
            ));
        }
        Ok((self.ledger, self.steps))
    }
}

/// The ledger per epoch, each in commit order (data-rank order within a step): the shape of
/// `coordinator.json`'s `ledger`.
pub fn by_epoch(ledger: &[LedgerStep]) -> Vec<Vec<u64>> {
    let mut epochs: Vec<Vec<u64>> = Vec::new();
    for l in ledger {
        let e = l.epoch as usize;
        if epochs.len() <= e {
            epochs.resize(e + 1, Vec::new());
        }
        epochs[e].extend(&l.snippets);
    }
    epochs
}

/// A metric that was NaN (a worker without metrics) is written as JSON `null`: read it back
/// as NaN.
pub(crate) fn nan_if_null<'de, D: Deserializer<'de>>(d: D) -> Result<f64, D::Error> {
    Ok(Option::<f64>::deserialize(d)?.unwrap_or(f64::NAN))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn step(step: u64) -> LedgerStep {
        LedgerStep {
            step,
            epoch: ((step - 1) / 2) as u32,
            snippets: vec![step * 10, step * 10 + 1],
        }
    }

    fn record(step: u64) -> StepRecord {
        StepRecord {
            step,
            epoch: 0,
            loss: f64::NAN,
            photometric: 0.5,
            smoothness: 0.1,
            images_per_second: 3.0,
            allreduce_seconds: 0.0,
        }
    }

    /// A file as the coordinator writes it, read back.
    fn file(world: usize, per_epoch: u64, l: &[LedgerStep], s: &[StepRecord]) -> LedgerFile {
        serde_json::from_slice(&to_json(world, per_epoch, l, s)).unwrap()
    }

    /// [`file`] of 2 data ranks and 2 steps per epoch, without step records.
    fn file_of(l: &[LedgerStep]) -> LedgerFile {
        file(2, 2, l, &[])
    }

    #[test]
    fn a_file_read_back_is_cut_at_the_checkpoint_step_and_nan_survives() {
        let ledger: Vec<_> = (1..=5).map(step).collect();
        let steps: Vec<_> = (1..=5).map(record).collect();
        let back = file(2, 2, &ledger, &steps);
        let (ledger, steps) = back.until(4, 2, 2, "ledger.json").unwrap();
        assert_eq!(ledger, (1..=4).map(step).collect::<Vec<_>>());
        assert_eq!(steps.len(), 4);
        assert!(steps[0].loss.is_nan());
        assert_eq!(
            by_epoch(&ledger),
            vec![vec![10, 11, 20, 21], vec![30, 31, 40, 41]]
        );
    }

    #[test]
    fn a_file_that_cannot_continue_the_run_says_why() {
        let file = file_of(&[step(1), step(3)]);
        let e = file.clone().until(3, 2, 2, "L").unwrap_err();
        assert!(e.contains("entry 1 is step 3, expected step 2"), "{e}");
        let e = file.clone().until(1, 3, 2, "L").unwrap_err();
        assert!(
            e.contains("2 data ranks and 2 steps per epoch, this run has 3 and 2"),
            "{e}"
        );
        let e = file_of(&[step(1)]).until(2, 2, 2, "L").unwrap_err();
        assert!(e.contains("reaches step 1, the checkpoint step 2"), "{e}");
    }
}
