//! Fault injection for the reliability tests: a worker kills or stops itself at a named point.
//!
//! `SCIPAD_FAULT_KILL=POINT:STEP` makes the process SIGKILL itself when it reaches `POINT`
//! of step `STEP`: no destructor runs and no message is sent, exactly as if the machine had
//! died. `SCIPAD_FAULT_STOP=POINT:STEP` makes it SIGSTOP itself instead (a hang: the test
//! sends SIGCONT when it wants it back). `SCIPAD_FAULT_HOLD=POINT:STEP:FILE` makes the
//! calling thread wait there until `FILE` exists (a slow step: the process's other threads,
//! its heartbeats among them, go on), so a test can act while a run is at a known step. The
//! points:
//! - `step`: the gradient of the step is computed, its all-reduce not started;
//! - `allreduce`: in the middle of the all-reduce (after the first reduce-scatter chunk
//!   was sent);
//! - `applied`: the averaged update is applied on this replica, not yet committed;
//! - `upload`: a checkpoint of this step has its parts in the store, not yet its manifest.
//!
//! It lives in the store crate, the lowest one that needs a point; `scipad_dist::fault`
//! re-exports it.
//!
//! Unset (always, outside tests) it costs one environment lookup per process.

use std::sync::OnceLock;

/// The environment variables, read once per process.
pub const FAULT_KILL_ENV: &str = "SCIPAD_FAULT_KILL";
pub const FAULT_STOP_ENV: &str = "SCIPAD_FAULT_STOP";
pub const FAULT_HOLD_ENV: &str = "SCIPAD_FAULT_HOLD";

fn plan(var: &str) -> Option<(String, u64)> {
    let v = std::env::var(var).ok()?;
    let parsed = v
        .split_once(':')
        .and_then(|(point, step)| Some((point.to_string(), step.parse().ok()?)));
    if parsed.is_none() {
        eprintln!("{var}={v}: expected POINT:STEP (ignored)");
    }
    parsed
}

/// `POINT:STEP:FILE` of [`FAULT_HOLD_ENV`].
fn hold_plan() -> Option<(String, u64, std::path::PathBuf)> {
    let v = std::env::var(FAULT_HOLD_ENV).ok()?;
    let mut parts = v.splitn(3, ':');
    let parsed = match (parts.next(), parts.next(), parts.next()) {
        (Some(point), Some(step), Some(file)) if !file.is_empty() => step
            .parse()
            .ok()
            .map(|step| (point.to_string(), step, std::path::PathBuf::from(file))),
        _ => None,
    };
    if parsed.is_none() {
        eprintln!("{FAULT_HOLD_ENV}={v}: expected POINT:STEP:FILE (ignored)");
    }
    parsed
}

/// SIGKILLs or SIGSTOPs this process, or holds this thread, if a plan names `point` of `step`.
pub fn point(point: &str, step: u64) {
    static HOLD: OnceLock<Option<(String, u64, std::path::PathBuf)>> = OnceLock::new();
    if let Some((_, _, file)) = HOLD
        .get_or_init(hold_plan)
        .as_ref()
        .filter(|(p, s, _)| p == point && *s == step)
    {
        eprintln!(
            "fault injection: holding at {point} of step {step} until {} exists",
            file.display()
        );
        while !file.exists() {
            std::thread::sleep(std::time::Duration::from_millis(20));
        }
    }
    static PLANS: OnceLock<[Option<(String, u64)>; 2]> = OnceLock::new();
    let [kill, stop] = PLANS.get_or_init(|| [plan(FAULT_KILL_ENV), plan(FAULT_STOP_ENV)]);
    for (planned, signal, name) in [
        (kill, libc::SIGKILL, "SIGKILL"),
        (stop, libc::SIGSTOP, "SIGSTOP"),
    ] {
        if planned
            .as_ref()
            .is_some_and(|(p, s)| p == point && *s == step)
        {
            eprintln!("fault injection: {name} at {point} of step {step}");
            // SAFETY: raise only sends a signal to this process.
            unsafe {
                libc::raise(signal);
            }
        }
    }
}
