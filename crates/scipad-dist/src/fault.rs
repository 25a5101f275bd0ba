//! Fault injection for the reliability tests: a worker kills itself at a named point.
//!
//! `SCIPAD_FAULT_KILL=POINT:STEP` makes the process SIGKILL itself when it reaches `POINT`
//! of step `STEP`: no destructor runs and no message is sent, exactly as if the machine had
//! died. The points:
//! - `step`: the gradient of the step is computed, its all-reduce not started;
//! - `allreduce`: in the middle of the all-reduce (after the first reduce-scatter chunk
//!   was sent);
//! - `applied`: the averaged update is applied on this replica, not yet committed.
//!
//! Unset (always, outside tests) it costs one environment lookup per process.

use std::sync::OnceLock;

/// The environment variable read once per process.
pub const FAULT_KILL_ENV: &str = "SCIPAD_FAULT_KILL";

fn planned() -> Option<&'static (String, u64)> {
    static PLAN: OnceLock<Option<(String, u64)>> = OnceLock::new();
    PLAN.get_or_init(|| {
        let v = std::env::var(FAULT_KILL_ENV).ok()?;
        let (point, step) = v.split_once(':')?;
        match step.parse() {
            Ok(step) => Some((point.to_string(), step)),
            Err(_) => {
                eprintln!("{FAULT_KILL_ENV}={v}: expected POINT:STEP (ignored)");
                None
            }
        }
    })
    .as_ref()
}

/// SIGKILLs this process if the plan names `point` of `step`.
pub fn point(point: &str, step: u64) {
    if let Some((p, s)) = planned() {
        if p == point && *s == step {
            eprintln!("fault injection: SIGKILL at {point} of step {step}");
            // SAFETY: raise only sends a signal to this process.
            unsafe {
                libc::raise(libc::SIGKILL);
            }
        }
    }
}
