//! `scipad quickstart` as the tests run it (quickstart.rs, quickstart_observe.rs): the tiny
//! run, the printed metrics table against the evaluation JSON, and the process tree.

use std::collections::{BTreeMap, BTreeSet};
use std::path::{Path, PathBuf};
use std::process::Command;

use serde_json::Value;

/// The tiny run: 48x160 frames (trained at 64x160), 2 drives of 8 frames (5 training
/// snippets: 2 steps per epoch with 2 workers x batch 1; 8 test frames).
pub fn quickstart(out: &Path, steps: u64) -> Command {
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

/// The metrics the table printed: `eigen/abs_rel`, `odom/02/ate_m`, `odom/ate_m` (the mean
/// row), ... → the printed value.
pub fn printed_metrics(stdout: &str) -> BTreeMap<String, String> {
    let mut m = BTreeMap::new();
    let mut header: Option<(bool, Vec<String>)> = None;
    for line in stdout.lines() {
        let words: Vec<&str> = line.split_whitespace().collect();
        match words.first() {
            Some(&"protocol") => {
                header = Some((false, words[1..].iter().map(|s| s.to_string()).collect()))
            }
            Some(&"sequence") => {
                header = Some((true, words[1..].iter().map(|s| s.to_string()).collect()))
            }
            Some(_) if line.starts_with("  ") => {
                let (odom, cols) = header.as_ref().expect("a row after a header");
                assert_eq!(
                    words.len(),
                    cols.len() + 1,
                    "row `{line}` vs header {cols:?}"
                );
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

/// `results.json` of the quickstart run's checkpoint at `step`.
pub fn results(out: &Path, step: u64) -> Value {
    let p = out.join(format!(
        "store/runs/quickstart/checkpoints/{step:010}/eval/results.json"
    ));
    serde_json::from_slice(&std::fs::read(&p).unwrap_or_else(|e| panic!("{}: {e}", p.display())))
        .unwrap()
}

/// The table on `stdout` equals results.json: every metric, to the 4 decimals printed; the
/// report line names a real HTML file next to the results. `context` (the whole output)
/// goes into failure messages.
pub fn check_printed(stdout: &str, context: &str, out: &Path, step: u64) {
    let r = results(out, step);
    assert_eq!(r["step"], step, "{r}");
    assert!(stdout.contains(&format!("at step {step} ")), "{context}");
    let expected: BTreeMap<String, String> = r["metrics"]
        .as_object()
        .unwrap()
        .iter()
        .map(|(k, v)| (k.clone(), format!("{:.4}", v.as_f64().unwrap())))
        .collect();
    assert!(
        expected.contains_key("eigen/abs_rel") && expected.contains_key("odom/ate_m"),
        "{r}"
    );
    assert_eq!(printed_metrics(stdout), expected, "{context}");
    let report = stdout
        .lines()
        .find_map(|l| l.strip_prefix("report: "))
        .unwrap_or_else(|| panic!("no report line:\n{context}"));
    let report = PathBuf::from(report);
    assert_eq!(
        report,
        std::fs::canonicalize(out).unwrap().join(format!(
            "store/runs/quickstart/checkpoints/{step:010}/eval/report.html"
        ))
    );
    let html = std::fs::read_to_string(&report).unwrap();
    assert!(
        html.starts_with("<!DOCTYPE html>") && html.trim_end().ends_with("</html>"),
        "{html}"
    );
    assert!(
        html.contains("abs_rel") || html.contains("Abs Rel"),
        "{html}"
    );
}

/// Every descendant of `pid` (children, their children, ...), from /proc.
pub fn descendants(pid: u32) -> BTreeSet<u32> {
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
pub fn alive(pid: u32) -> bool {
    match std::fs::read_to_string(format!("/proc/{pid}/stat")) {
        Ok(stat) => stat
            .rsplit_once(')')
            .map(|(_, r)| !r.trim_start().starts_with('Z'))
            .unwrap_or(false),
        Err(_) => false,
    }
}
