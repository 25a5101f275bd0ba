//! Where things live inside a store (keys relative to the store URL's root).
//!
//! ```text
//! runs/<run>/checkpoints/<step:010>/<part>              model.bpk, optimizer.bin, ...
//! runs/<run>/checkpoints/<step:010>/manifest.json       written last, conditional create
//! runs/<run>/checkpoints/<step:010>/eval/results.json   written once by the evaluator
//! runs/<run>/checkpoints/<step:010>/eval/<file>         its report files
//! runs/<run>/eval_index.json                            every result of the run
//! runs/<run>/ledger.json                                the coordinator's ledger, at each checkpoint step
//! runs/<run>/coordinator.json                           the coordinator's report, at the end
//! ```

use crate::error::{Result, StoreError};

/// File name of a checkpoint's manifest.
pub const MANIFEST: &str = "manifest.json";
/// Sub-folder of a checkpoint holding its evaluation.
pub const EVAL_DIR: &str = "eval";
/// File name of an evaluation result inside [`EVAL_DIR`].
pub const EVAL_RESULTS: &str = "results.json";
/// File name of a run's evaluation index.
pub const EVAL_INDEX: &str = "eval_index.json";

/// A name usable as a single key component: non-empty, `[A-Za-z0-9._-]`, not `.` / `..`.
pub(crate) fn check_name(what: &str, name: &str) -> Result<()> {
    let ok = !name.is_empty()
        && name != "."
        && name != ".."
        && name
            .bytes()
            .all(|b| b.is_ascii_alphanumeric() || matches!(b, b'.' | b'_' | b'-'));
    if ok {
        Ok(())
    } else {
        Err(StoreError::Usage(format!(
            "{what} `{name}` must be non-empty and use only letters, digits, `.`, `_`, `-`"
        )))
    }
}

/// Checks a part name: a valid name that is not reserved (`manifest.json`, `eval`).
pub(crate) fn check_part_name(name: &str) -> Result<()> {
    check_name("part name", name)?;
    if name == MANIFEST || name == EVAL_DIR {
        return Err(StoreError::Usage(format!(
            "part name `{name}` is reserved by the checkpoint layout"
        )));
    }
    Ok(())
}

/// `runs/<run>/checkpoints`.
pub fn checkpoints_dir(run: &str) -> String {
    format!("runs/{run}/checkpoints")
}

/// `runs/<run>/checkpoints/<step:010>`.
pub fn checkpoint_dir(run: &str, step: u64) -> String {
    format!("runs/{run}/checkpoints/{step:010}")
}

/// `runs/<run>/checkpoints/<step:010>/manifest.json`.
pub fn manifest_key(run: &str, step: u64) -> String {
    format!("{}/{MANIFEST}", checkpoint_dir(run, step))
}

/// `runs/<run>/checkpoints/<step:010>/<part>`.
pub fn part_key(run: &str, step: u64, part: &str) -> String {
    format!("{}/{part}", checkpoint_dir(run, step))
}

/// `runs/<run>/checkpoints/<step:010>/eval/<file>`.
pub fn eval_key(run: &str, step: u64, file: &str) -> String {
    format!("{}/{EVAL_DIR}/{file}", checkpoint_dir(run, step))
}

/// `runs/<run>/eval_index.json`.
pub fn eval_index_key(run: &str) -> String {
    format!("runs/{run}/{EVAL_INDEX}")
}

/// The step of a checkpoint folder name (`0000001000` → 1000); `None` for other names.
pub fn parse_step_dir(name: &str) -> Option<u64> {
    if name.is_empty() || !name.bytes().all(|b| b.is_ascii_digit()) {
        return None;
    }
    name.parse().ok()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn keys_and_names() {
        assert_eq!(
            manifest_key("r1", 1000),
            "runs/r1/checkpoints/0000001000/manifest.json"
        );
        assert_eq!(
            eval_key("r1", 7, EVAL_RESULTS),
            "runs/r1/checkpoints/0000000007/eval/results.json"
        );
        assert_eq!(parse_step_dir("0000001000"), Some(1000));
        assert_eq!(parse_step_dir("x1"), None);
        assert_eq!(parse_step_dir(""), None);
        assert!(check_part_name("model.bpk").is_ok());
        assert!(check_part_name("manifest.json").is_err());
        assert!(check_part_name("a/b").is_err());
        assert!(check_part_name("..").is_err());
        assert!(check_name("run name", "").is_err());
    }
}
