//! The coordinator's status page in a real headless browser (Debian's chromium): a real run
//! (coordinator, two workers, the evaluation service, as separate processes on loopback),
//! the DOM as chromium rendered it (`--dump-dom`) against the coordinator's `/metrics` and
//! the evaluation JSON in the store, and a screenshot that must not be blank.
//!
//! Without chromium the test is skipped with a message, unless `SCIPAD_REQUIRE_CHROMIUM=1`
//! (CI), which makes it fail.

mod observe;

use std::net::SocketAddr;
use std::time::Duration;

use observe::browser::*;
use observe::*;
use serde_json::Value;

const LIMIT: Duration = Duration::from_secs(600);
const STEPS: u64 = 4;

fn s(v: &[&str]) -> Vec<String> {
    v.iter().map(|x| x.to_string()).collect()
}

#[test]
fn the_status_page_shows_what_metrics_and_the_evaluation_say_in_a_real_browser() {
    let Some(browser) = chromium_or_skip("the status page test") else {
        return;
    };
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    // As eval_watch.rs: two drives of six frames, whose split the evaluation scores.
    synth(d, 2, 6);
    let (port, http) = (free_port(), free_port());
    let coord_addr = format!("127.0.0.1:{port}");
    let http_addr: SocketAddr = format!("127.0.0.1:{http}").parse().unwrap();

    let mut args = s(&TINY);
    args.extend(s(&[
        "--listen",
        &coord_addr,
        "--insecure",
        "--workers",
        "2",
        "--data",
        "synth",
        "--store",
        "store",
        "--max-steps",
        &STEPS.to_string(),
        "--set",
        "optim.batch_size=1",
        "--set",
        "optim.epochs=5",
        "--set",
        "run.name=sp",
        "--set",
        "run.checkpoint_every=2",
        "--metrics",
        &http_addr.to_string(),
        "--linger",
        "300",
    ]));
    let coord = Proc::start("coordinator", env!("CARGO_BIN_EXE_scipad-coord"), &args, d);
    let worker = |name: &str| {
        Proc::start(
            name,
            env!("CARGO_BIN_EXE_scipad-worker"),
            &s(&[
                "--coord",
                &coord_addr,
                "--insecure",
                "--no-progress",
                "--data",
                "synth",
                "--store",
                "store",
            ]),
            d,
        )
    };
    let (mut w0, mut w1) = (worker("worker0"), worker("worker1"));
    let eval = Proc::start(
        "eval",
        env!("CARGO_BIN_EXE_scipad-eval"),
        &s(&[
            "watch",
            "--store",
            "store",
            "--run",
            "sp",
            "--data",
            "synth",
            "--split",
            "synth",
            "--kind",
            "both",
            "--batch-size",
            "4",
            "--poll-interval",
            "0.5",
            "--report",
            "--report-samples",
            "2",
        ]),
        d,
    );

    // While the run is on, the page is served and says so.
    let early = wait_for(
        LIMIT,
        || coord.output(),
        || get(http_addr, "/?refresh=0").ok(),
    );
    assert_eq!(early.status, 200);
    assert!(early.text().contains("id=\"run-state\""));

    w0.finish(LIMIT);
    w1.finish(LIMIT);
    // The last checkpoint evaluated, with its report files.
    let index: Value = wait_for(
        LIMIT,
        || format!("{}\n{}", eval.output(), coord.output()),
        || {
            let v: Value = serde_json::from_slice(
                &std::fs::read(d.join("store/runs/sp/eval_index.json")).ok()?,
            )
            .ok()?;
            v["results"].get(STEPS.to_string()).is_some().then_some(v)
        },
    );
    let results: Value = serde_json::from_slice(
        &std::fs::read(d.join(format!(
            "store/runs/sp/checkpoints/{STEPS:010}/eval/results.json"
        )))
        .unwrap(),
    )
    .unwrap();
    assert_eq!(
        index["results"][STEPS.to_string()]["metrics"],
        results["metrics"]
    );
    drop(eval);

    // The run has ended: /metrics and the page are stable now.
    let (text, m) = scrape(http_addr).unwrap();
    let url = format!("http://{http_addr}/?refresh=0");
    let profile = d.join("chromium-profile");
    let (html, dom) = rendered_dom(&browser, &profile, &url);

    check_finished_run(&dom, &html, &m, &text, 2);
    assert_eq!(dom.number("committed-step"), STEPS as f64);
    assert_eq!(
        attr_number(dom.by_id("loss-curve"), "data-points"),
        STEPS as f64
    );
    assert_eq!(
        attr_number(dom.by_id("throughput-curve"), "data-points"),
        STEPS as f64
    );
    assert!(
        dom.0.iter().any(|t| t.name == "polyline"),
        "the loss curve is drawn"
    );

    // The latest evaluation equals results.json of the newest step in eval_index.json.
    check_latest_evaluation(&dom, "sp", STEPS, &results);
    check_eval_images(&dom, &html, http_addr);
    assert_eq!(
        get(http_addr, "/eval/4/..%2Fmanifest.json").unwrap().status,
        400
    );
    // Nothing on the page points elsewhere.
    for t in &dom.0 {
        for attr in ["src", "href"] {
            if let Some(v) = t.attrs.get(attr) {
                assert!(
                    v.starts_with('/'),
                    "{} {attr}={v} is not served here",
                    t.name
                );
            }
        }
    }

    // The screenshot: decoded, and far from one flat colour.
    let shot = d.join("status.png");
    check_screenshot(&browser, &profile, &url, &shot);
    drop(coord);
}
