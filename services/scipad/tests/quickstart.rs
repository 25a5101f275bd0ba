//! `scipad quickstart` end to end at a tiny size: the synthetic set, the coordinator, two
//! workers and the evaluation service as real processes; the printed metrics against the
//! evaluation JSON in the store; the HTML report; resuming; Ctrl-C stopping every process.

mod observe;

use std::collections::BTreeSet;
use std::io::{BufRead, BufReader};
use std::path::Path;
use std::process::{Output, Stdio};
use std::sync::mpsc::channel;
use std::time::{Duration, Instant};

use observe::quickstart::*;
use serde_json::Value;

fn text(o: &Output) -> String {
    format!(
        "--- stdout\n{}\n--- stderr\n{}",
        String::from_utf8_lossy(&o.stdout),
        String::from_utf8_lossy(&o.stderr)
    )
}

/// The table equals results.json, and the report is there.
fn check_table(o: &Output, out: &Path, step: u64) {
    check_printed(&String::from_utf8_lossy(&o.stdout), &text(o), out, step);
}

fn run_ok(out: &Path, steps: u64) -> Output {
    let o = quickstart(out, steps).output().expect("scipad starts");
    assert!(
        o.status.success(),
        "quickstart --steps {steps} failed:\n{}",
        text(&o)
    );
    o
}

#[test]
fn quickstart_trains_evaluates_resumes_and_reprints() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("qs");

    let first = run_ok(&out, 3);
    let err = String::from_utf8_lossy(&first.stderr);
    assert!(
        err.contains("training run quickstart: 3 steps, 2 workers"),
        "{}",
        text(&first)
    );
    for name in ["coord", "worker0", "worker1", "eval"] {
        let log = out.join(format!("logs/{name}.log"));
        assert!(
            std::fs::metadata(&log).unwrap().len() > 0,
            "{} is empty",
            log.display()
        );
    }
    check_table(&first, &out, 3);

    // More steps: the run continues from its last checkpoint, not from step 0.
    let second = run_ok(&out, 5);
    let err = String::from_utf8_lossy(&second.stderr);
    assert!(
        err.contains("resuming run quickstart from its checkpoint at step 3"),
        "{}",
        text(&second)
    );
    assert!(err.contains("dataset: reusing"), "{}", text(&second));
    let report: Value = serde_json::from_slice(
        &std::fs::read(out.join("store/runs/quickstart/coordinator.json")).unwrap(),
    )
    .unwrap();
    assert_eq!(report["resumed_from"], 3, "{report}");
    assert_eq!(report["committed_steps"], 5, "{report}");
    let steps: Vec<u64> = report["steps"]
        .as_array()
        .unwrap()
        .iter()
        .map(|s| s["step"].as_u64().unwrap())
        .collect();
    // The first run's steps came back from the store's ledger.json: the whole run.
    assert_eq!(steps, [1, 2, 3, 4, 5], "{report}");
    assert_eq!(report["ledger_since"], 0, "{report}");
    check_table(&second, &out, 5);

    // The same steps again: nothing to train, the same table.
    let third = run_ok(&out, 5);
    let err = String::from_utf8_lossy(&third.stderr);
    assert!(err.contains("already done"), "{}", text(&third));
    assert!(!err.contains("started coord"), "{}", text(&third));
    check_table(&third, &out, 5);
    assert_eq!(
        printed_metrics(&String::from_utf8_lossy(&third.stdout)),
        printed_metrics(&String::from_utf8_lossy(&second.stdout))
    );
}

#[test]
fn ctrl_c_stops_every_service() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("qs");
    let mut child = quickstart(&out, 500)
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let (tx, rx) = channel();
    let stderr = child.stderr.take().unwrap();
    std::thread::spawn(move || {
        for line in BufReader::new(stderr).lines().map_while(Result::ok) {
            let _ = tx.send(line);
        }
    });
    // Until the first committed step: every service is up and working.
    let mut seen = Vec::new();
    let mut pids = BTreeSet::new();
    let limit = Instant::now() + Duration::from_secs(240);
    while !seen
        .iter()
        .any(|l: &String| l.starts_with("[quickstart] step 1/"))
    {
        assert!(
            Instant::now() < limit,
            "no step in time:\n{}",
            seen.join("\n")
        );
        if let Ok(line) = rx.recv_timeout(Duration::from_millis(200)) {
            if let Some(rest) = line.split_once("(pid ").map(|(_, r)| r) {
                if line.starts_with("[quickstart] started") {
                    pids.insert(rest.split(')').next().unwrap().parse::<u32>().unwrap());
                }
            }
            seen.push(line);
        }
        if let Some(st) = child.try_wait().unwrap() {
            panic!("quickstart exited early ({st}):\n{}", seen.join("\n"));
        }
    }
    assert_eq!(
        pids.len(),
        4,
        "coord, 2 workers, eval:\n{}",
        seen.join("\n")
    );
    let all = descendants(child.id());
    assert!(all.is_superset(&pids), "{all:?} vs {pids:?}");

    // SAFETY: kill(2) on our own child.
    unsafe {
        libc::kill(child.id() as libc::pid_t, libc::SIGINT);
    }
    let started = Instant::now();
    let status = loop {
        if let Some(st) = child.try_wait().unwrap() {
            break st;
        }
        assert!(
            started.elapsed() < Duration::from_secs(30),
            "quickstart did not stop after SIGINT"
        );
        std::thread::sleep(Duration::from_millis(50));
    };
    while let Ok(line) = rx.recv_timeout(Duration::from_millis(500)) {
        seen.push(line);
    }
    assert_eq!(status.code(), Some(130), "{}", seen.join("\n"));
    assert!(
        seen.iter().any(|l| l.contains("interrupted by Ctrl-C")),
        "{}",
        seen.join("\n")
    );
    // No process of the run is left: the services and what they started.
    let deadline = Instant::now() + Duration::from_secs(5);
    loop {
        let left: Vec<u32> = all.iter().copied().filter(|&p| alive(p)).collect();
        if left.is_empty() {
            break;
        }
        assert!(
            Instant::now() < deadline,
            "still running after Ctrl-C: {left:?}"
        );
        std::thread::sleep(Duration::from_millis(100));
    }
}
