//! `scipad quickstart` end to end at a tiny size: the synthetic set, the coordinator, two
//! workers and the evaluation service as real processes; the printed metrics against the
//! evaluation JSON in the store; the HTML report; resuming; Ctrl-C stopping every process.

use std::collections::{BTreeMap, BTreeSet};
use std::io::{BufRead, BufReader};
use std::path::{Path, PathBuf};
use std::process::{Command, Output, Stdio};
use std::sync::mpsc::channel;
use std::time::{Duration, Instant};

use serde_json::Value;

/// The tiny run: 48x160 frames (trained at 64x160), 2 drives of 8 frames (5 training
/// snippets: 2 steps per epoch with 2 workers x batch 1; 8 test frames).
fn quickstart(out: &Path, steps: u64) -> Command {
    let coord = PathBuf::from(env!("CARGO_BIN_EXE_scipad-coord"));
    let mut c = Command::new(env!("CARGO_BIN_EXE_scipad"));
    c.arg("quickstart")
        .arg("--out")
        .arg(out)
        .args([
            "--preset",
            "tiny",
            "--drives",
            "2",
            "--frames",
            "8",
            "--workers",
            "2",
            "--batch-size",
            "1",
            "--checkpoint-every",
            "0",
            "--steps",
        ])
        .arg(steps.to_string())
        // The binaries cargo built for this test; no `cargo build` from inside the test.
        .env("SCIPAD_BIN_DIR", coord.parent().unwrap())
        .env_remove("CARGO")
        .env("RAYON_NUM_THREADS", "1")
        .env("RUST_LOG", "info");
    c
}

fn text(o: &Output) -> String {
    format!(
        "--- stdout\n{}\n--- stderr\n{}",
        String::from_utf8_lossy(&o.stdout),
        String::from_utf8_lossy(&o.stderr)
    )
}

fn run_ok(out: &Path, steps: u64) -> Output {
    let o = quickstart(out, steps).output().expect("scipad starts");
    assert!(o.status.success(), "quickstart --steps {steps} failed:\n{}", text(&o));
    o
}

/// The metrics the table printed: `eigen/abs_rel`, `odom/02/ate_m`, `odom/ate_m` (the mean
/// row), ... → the printed value.
fn printed_metrics(stdout: &str) -> BTreeMap<String, String> {
    let mut m = BTreeMap::new();
    let mut header: Option<(bool, Vec<String>)> = None;
    for line in stdout.lines() {
        let words: Vec<&str> = line.split_whitespace().collect();
        match words.first() {
            Some(&"protocol") => header = Some((false, words[1..].iter().map(|s| s.to_string()).collect())),
            Some(&"sequence") => header = Some((true, words[1..].iter().map(|s| s.to_string()).collect())),
            Some(_) if line.starts_with("  ") => {
                let (odom, cols) = header.as_ref().expect("a row after a header");
                assert_eq!(words.len(), cols.len() + 1, "row `{line}` vs header {cols:?}");
                for (c, v) in cols.iter().zip(&words[1..]) {
                    if *v == "-" {
                        continue;
                    }
                    let key = match (*odom, words[0]) {
                        (true, "mean") => format!("odom/{c}"),
                        (true, seq) => format!("odom/{seq}/{c}"),
                        (false, proto) => format!("{proto}/{c}"),
                    };
                    m.insert(key, v.to_string());
                }
            }
            _ => header = None,
        }
    }
    m
}

fn results(out: &Path, step: u64) -> Value {
    let p = out.join(format!(
        "store/runs/quickstart/checkpoints/{step:010}/eval/results.json"
    ));
    serde_json::from_slice(&std::fs::read(&p).unwrap_or_else(|e| panic!("{}: {e}", p.display())))
        .unwrap()
}

/// The table equals results.json: every metric, to the 4 decimals printed.
fn check_table(o: &Output, out: &Path, step: u64) {
    let stdout = String::from_utf8_lossy(&o.stdout);
    let r = results(out, step);
    assert_eq!(r["step"], step, "{r}");
    assert!(
        stdout.contains(&format!("at step {step} ")),
        "{}",
        text(o)
    );
    let expected: BTreeMap<String, String> = r["metrics"]
        .as_object()
        .unwrap()
        .iter()
        .map(|(k, v)| (k.clone(), format!("{:.4}", v.as_f64().unwrap())))
        .collect();
    assert!(expected.contains_key("eigen/abs_rel") && expected.contains_key("odom/ate_m"), "{r}");
    assert_eq!(printed_metrics(&stdout), expected, "{}", text(o));
    // The report: a real HTML file next to the results.
    let report = stdout
        .lines()
        .find_map(|l| l.strip_prefix("report: "))
        .unwrap_or_else(|| panic!("no report line:\n{}", text(o)));
    let report = PathBuf::from(report);
    assert_eq!(
        report,
        std::fs::canonicalize(out)
            .unwrap()
            .join(format!("store/runs/quickstart/checkpoints/{step:010}/eval/report.html"))
    );
    let html = std::fs::read_to_string(&report).unwrap();
    assert!(html.starts_with("<!DOCTYPE html>") && html.trim_end().ends_with("</html>"), "{html}");
    assert!(html.contains("abs_rel") || html.contains("Abs Rel"), "{html}");
}

#[test]
fn quickstart_trains_evaluates_resumes_and_reprints() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("qs");

    let first = run_ok(&out, 3);
    let err = String::from_utf8_lossy(&first.stderr);
    assert!(err.contains("training run quickstart: 3 steps, 2 workers"), "{}", text(&first));
    for name in ["coord", "worker0", "worker1", "eval"] {
        let log = out.join(format!("logs/{name}.log"));
        assert!(std::fs::metadata(&log).unwrap().len() > 0, "{} is empty", log.display());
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
    assert_eq!(steps, [4, 5], "{report}");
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

/// Every descendant of `pid` (children, their children, ...), from /proc.
fn descendants(pid: u32) -> BTreeSet<u32> {
    let mut parent_of = BTreeMap::new();
    for e in std::fs::read_dir("/proc").unwrap().flatten() {
        let Ok(p) = e.file_name().to_string_lossy().parse::<u32>() else {
            continue;
        };
        if let Ok(stat) = std::fs::read_to_string(format!("/proc/{p}/stat")) {
            // `pid (comm) state ppid ...`; comm may hold spaces, so split after the last ')'.
            if let Some(rest) = stat.rsplit_once(')').map(|(_, r)| r) {
                let f: Vec<&str> = rest.split_whitespace().collect();
                if let Ok(ppid) = f[1].parse::<u32>() {
                    parent_of.insert(p, ppid);
                }
            }
        }
    }
    let mut found = BTreeSet::new();
    let mut frontier = vec![pid];
    while let Some(p) = frontier.pop() {
        for (&c, &pp) in &parent_of {
            if pp == p && found.insert(c) {
                frontier.push(c);
            }
        }
    }
    found
}

/// Alive = exists and is not a zombie.
fn alive(pid: u32) -> bool {
    match std::fs::read_to_string(format!("/proc/{pid}/stat")) {
        Ok(stat) => stat
            .rsplit_once(')')
            .map(|(_, r)| !r.trim_start().starts_with('Z'))
            .unwrap_or(false),
        Err(_) => false,
    }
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
    while !seen.iter().any(|l: &String| l.starts_with("[quickstart] step 1/")) {
        assert!(Instant::now() < limit, "no step in time:\n{}", seen.join("\n"));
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
    assert_eq!(pids.len(), 4, "coord, 2 workers, eval:\n{}", seen.join("\n"));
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
        assert!(Instant::now() < deadline, "still running after Ctrl-C: {left:?}");
        std::thread::sleep(Duration::from_millis(100));
    }
}
