//! `scipad quickstart --status ADDR --linger SECS` end to end at the tiny size: while the
//! quickstart lingers after its metrics table, the report against results.json, the
//! coordinator's `/metrics` against the run, and the status page in headless chromium
//! against both; then Ctrl-C ends the linger early with exit status 0 and no process left.
//!
//! Without chromium the browser part is skipped with a message, unless
//! `SCIPAD_REQUIRE_CHROMIUM=1` (CI), which makes it fail.

mod observe;

use std::io::{BufRead, BufReader, Read};
use std::net::SocketAddr;
use std::process::{Child, Stdio};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use observe::browser::*;
use observe::quickstart::*;
use observe::*;
use serde_json::Value;

const STEPS: u64 = 3;
/// Far longer than the checks take: the test ends the linger with SIGINT.
const LINGER_SECS: u64 = 120;

/// A stream's lines, collected as they come.
fn collect(stream: impl Read + Send + 'static) -> Arc<Mutex<Vec<String>>> {
    let lines = Arc::new(Mutex::new(Vec::new()));
    let sink = lines.clone();
    std::thread::spawn(move || {
        for l in BufReader::new(stream).lines().map_while(Result::ok) {
            sink.lock().unwrap().push(l);
        }
    });
    lines
}

/// The quickstart process, killed if the test fails (its services die with it:
/// `PR_SET_PDEATHSIG`).
struct Running(Child);

impl Drop for Running {
    fn drop(&mut self) {
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

#[test]
fn quickstart_serves_its_status_page_and_metrics_while_it_lingers() {
    let browser = chromium_or_skip("the browser part of the quickstart's status page test");
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("qs");
    let status: SocketAddr = format!("127.0.0.1:{}", free_port()).parse().unwrap();
    let mut qs = Running(
        quickstart(&out, STEPS)
            .args(["--status", &status.to_string()])
            .args(["--linger", &LINGER_SECS.to_string()])
            .stdout(Stdio::piped())
            .stderr(Stdio::piped())
            .spawn()
            .expect("scipad starts"),
    );
    let stdout = collect(qs.0.stdout.take().unwrap());
    let stderr = collect(qs.0.stderr.take().unwrap());
    let output = || {
        format!(
            "--- stdout\n{}\n--- stderr\n{}",
            stdout.lock().unwrap().join("\n"),
            stderr.lock().unwrap().join("\n")
        )
    };
    let said = |prefix: &str| {
        stderr
            .lock()
            .unwrap()
            .iter()
            .find(|l| l.starts_with(prefix))
            .cloned()
    };

    // Trained, evaluated, the table printed: now it lingers.
    let lingering = wait_for(Duration::from_secs(300), output, || {
        if let Some(st) = qs.0.try_wait().unwrap() {
            panic!(
                "the quickstart exited ({st}) before lingering:\n{}",
                output()
            );
        }
        said("[quickstart] lingering: ")
    });
    let url = format!("http://{status}/");
    assert!(
        lingering.contains(&format!("stays up at {url} for {LINGER_SECS} s")),
        "{lingering}"
    );
    assert_eq!(
        said("[quickstart] status page: "),
        Some(format!(
            "[quickstart] status page: {url} (metrics: {url}metrics)"
        )),
        "{}",
        output()
    );
    // The workers and the evaluator served their own metrics on free ports of that host.
    for name in ["worker0", "worker1"] {
        let prefix = format!("[{name}] scipad-worker: metrics on http://127.0.0.1:");
        assert!(said(&prefix).is_some(), "no `{prefix}`:\n{}", output());
    }
    let prefix = "[eval] scipad-eval: metrics on http://127.0.0.1:";
    assert!(said(prefix).is_some(), "no `{prefix}`:\n{}", output());

    // (a) The table and the report against results.json.
    let printed = stdout.lock().unwrap().join("\n");
    check_printed(&printed, &output(), &out, STEPS);
    let results = results(&out, STEPS);

    // (b) /metrics: the finished run, every committed step counted.
    let report: Value = serde_json::from_slice(
        &std::fs::read(out.join("store/runs/quickstart/coordinator.json")).unwrap(),
    )
    .unwrap();
    assert_eq!(report["committed_steps"], STEPS, "{report}");
    let (text, m) = scrape(status).unwrap();
    for name in [
        "scipad_coord_committed_step",
        "scipad_coord_steps_committed_total",
        "scipad_coord_total_steps",
        "scipad_coord_step_seconds_count",
    ] {
        assert_eq!(value(&m, name, &[], &text), STEPS as f64, "{name}");
    }
    assert_eq!(value(&m, "scipad_coord_run_finished", &[], &text), 1.0);
    assert_eq!(value(&m, "scipad_coord_workers_joined", &[], &text), 2.0);
    for rank in ["0", "1"] {
        let l: &[(&str, &str)] = &[("rank", rank)];
        assert_eq!(
            value(&m, "scipad_coord_worker_last_step", l, &text),
            STEPS as f64
        );
    }

    // (c) The status page as chromium renders it: the run finished at its last step, both
    // workers, the latest evaluation equal to results.json, and a screenshot that is not blank.
    if let Some(browser) = &browser {
        let page = format!("{url}?refresh=0");
        let profile = dir.path().join("chromium-profile");
        let (html, dom) = rendered_dom(browser, &profile, &page);
        check_finished_run(&dom, &html, &m, &text, 2);
        assert_eq!(dom.number("committed-step"), STEPS as f64);
        assert_eq!(dom.number("total-steps"), STEPS as f64);
        check_latest_evaluation(&dom, "quickstart", STEPS, &results);
        check_eval_images(&dom, &html, status);
        check_screenshot(browser, &profile, &page, &dir.path().join("status.png"));
    }

    // Ctrl-C ends the linger early: exit 0, the page down, nothing of the run left.
    let tree = descendants(qs.0.id());
    assert!(!tree.is_empty(), "the coordinator is still serving");
    // SAFETY: kill(2) on our own child.
    unsafe {
        libc::kill(qs.0.id() as libc::pid_t, libc::SIGINT);
    }
    let started = Instant::now();
    let exit = loop {
        if let Some(st) = qs.0.try_wait().unwrap() {
            break st;
        }
        assert!(
            started.elapsed() < Duration::from_secs(30),
            "the quickstart did not stop after SIGINT:\n{}",
            output()
        );
        std::thread::sleep(Duration::from_millis(50));
    };
    // The readers drain what the pipes still hold.
    std::thread::sleep(Duration::from_millis(300));
    assert_eq!(exit.code(), Some(0), "{}", output());
    assert!(
        said("[quickstart] interrupted: ending the linger early").is_some(),
        "{}",
        output()
    );
    assert!(
        said("[quickstart] the status page is down").is_some(),
        "{}",
        output()
    );
    let deadline = Instant::now() + Duration::from_secs(5);
    loop {
        let left: Vec<u32> = tree.iter().copied().filter(|&p| alive(p)).collect();
        if left.is_empty() {
            break;
        }
        assert!(
            Instant::now() < deadline,
            "still running after Ctrl-C: {left:?}"
        );
        std::thread::sleep(Duration::from_millis(100));
    }
    assert!(
        get(status, "/metrics").is_err(),
        "the status page still answers"
    );
}
