//! `--metrics` on the coordinator, a worker and the evaluation service, as separate processes
//! on loopback: each `/metrics` parses as the Prometheus text format, and holds what the run
//! did (the coordinator's values equal its `coordinator.json`, the evaluator's the results it
//! wrote into the store).

mod observe;

use std::time::Duration;

use observe::*;
use serde_json::Value;

const LIMIT: Duration = Duration::from_secs(600);
const STEPS: u64 = 4;

fn s(v: &[&str]) -> Vec<String> {
    v.iter().map(|x| x.to_string()).collect()
}

#[test]
fn coordinator_worker_and_evaluator_expose_parseable_metrics_that_match_the_run() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    // As eval_watch.rs: two drives of six frames, whose split the evaluation scores.
    synth(d, 2, 6);
    let (port, coord_http, w0_http, eval_http) =
        (free_port(), free_port(), free_port(), free_port());
    let coord_addr = format!("127.0.0.1:{port}");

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
        "run.name=m",
        "--set",
        "run.checkpoint_every=2",
        "--metrics",
        &format!("127.0.0.1:{coord_http}"),
        "--linger",
        "300",
    ]));
    let coord = Proc::start("coordinator", env!("CARGO_BIN_EXE_scipad-coord"), &args, d);
    let worker_args = |rank: &str, extra: &[&str]| {
        let mut a = s(&[
            "--coord",
            &coord_addr,
            "--insecure",
            "--no-progress",
            "--data",
            "synth",
            "--store",
            "store",
            "--rank",
            rank,
        ]);
        a.extend(s(extra));
        a
    };
    let w0_metrics = format!("127.0.0.1:{w0_http}");
    let mut w0 = Proc::start(
        "worker0",
        env!("CARGO_BIN_EXE_scipad-worker"),
        &worker_args("0", &["--metrics", &w0_metrics, "--log-format", "json"]),
        d,
    );
    let mut w1 = Proc::start(
        "worker1",
        env!("CARGO_BIN_EXE_scipad-worker"),
        &worker_args("1", &[]),
        d,
    );

    // The worker's endpoint, scraped while it trains: rank 0 writes the checkpoints, so once a
    // step is counted its checkpoint (step 2) or at least its all-reduce is in too.
    let w0_addr = w0_metrics.parse().unwrap();
    let mut last_scrape = None;
    let w0_log = w0.stderr_path.clone();
    let what = || {
        format!(
            "two steps on worker 0\n{}",
            std::fs::read_to_string(&w0_log).unwrap_or_default()
        )
    };
    let (text, m) = wait_for(LIMIT, what, || {
        if !w0.running() {
            panic!(
                "worker 0 ended before two steps were scraped; last scrape:\n{}\n{}",
                last_scrape.clone().unwrap_or_default(),
                w0.output()
            );
        }
        let (text, m) = scrape(w0_addr).ok()?;
        last_scrape = Some(text.clone());
        (m.value("scipad_worker_steps_total", &[])? >= 2.0).then_some((text, m))
    });
    assert_eq!(
        printed_address(&w0, "scipad-worker: metrics on "),
        Some(w0_addr),
        "{}",
        w0.output()
    );
    let steps = value(&m, "scipad_worker_steps_total", &[], &text);
    assert_eq!(m.family_type("scipad_worker_steps_total"), Some("counter"));
    assert_eq!(value(&m, "scipad_worker_rank", &[], &text), 0.0);
    assert_eq!(value(&m, "scipad_worker_world_size", &[], &text), 2.0);
    assert_eq!(
        value(&m, "scipad_worker_total_steps", &[], &text),
        STEPS as f64
    );
    // One snippet per step (batch 1); counters are read in one pass, so allow one step of
    // skew between families recorded one after the other.
    let images = value(&m, "scipad_worker_images_total", &[], &text);
    assert!(
        (images - steps).abs() <= 1.0,
        "images {images}, steps {steps}"
    );
    for h in [
        "scipad_worker_step_seconds",
        "scipad_worker_data_wait_seconds",
        "scipad_worker_allreduce_seconds",
    ] {
        assert_eq!(m.family_type(h), Some("histogram"), "{h}");
        let n = value(&m, &format!("{h}_count"), &[], &text);
        assert!(
            n >= 1.0 && (n - steps).abs() <= 1.0,
            "{h}: {n} for {steps} steps"
        );
        assert!(value(&m, &format!("{h}_sum"), &[], &text) >= 0.0);
    }
    assert!(value(&m, "scipad_worker_allreduce_sent_bytes_total", &[], &text) > 0.0);
    assert!(
        value(&m, "scipad_worker_checkpoints_total", &[], &text) >= 1.0,
        "{text}"
    );
    assert!(
        value(
            &m,
            "scipad_worker_checkpoint_upload_seconds_count",
            &[],
            &text
        ) >= 1.0
    );
    for term in ["total", "photometric", "smoothness"] {
        let l = value(&m, "scipad_worker_loss", &[("term", term)], &text);
        assert!(l.is_finite() && l > 0.0, "{term}: {l}");
    }
    assert!(value(&m, "scipad_worker_images_per_second", &[], &text) > 0.0);

    w0.finish(LIMIT);
    w1.finish(LIMIT);
    // The JSON log lines carry the step span (its fields) around the step's events.
    let log = std::fs::read_to_string(&w0.stderr_path).unwrap();
    let lines: Vec<Value> = log
        .lines()
        .filter(|l| l.starts_with('{'))
        .map(|l| serde_json::from_str(l).unwrap_or_else(|e| panic!("{e}: {l}")))
        .collect();
    assert!(!lines.is_empty(), "{log}");
    assert!(
        lines
            .iter()
            .any(|l| l["span"]["name"] == "step" && l["span"]["rank"] == 0),
        "no event inside a step span:\n{log}"
    );

    // The coordinator lingers: its final state against its own report.
    let coord_addr_http = format!("127.0.0.1:{coord_http}").parse().unwrap();
    let report: Value = wait_for(
        LIMIT,
        || coord.output(),
        || {
            let p = d.join("store/runs/m/coordinator.json");
            serde_json::from_slice(&std::fs::read(p).ok()?).ok()
        },
    );
    let (text, m) = scrape(coord_addr_http).unwrap();
    let last = &report["steps"][STEPS as usize - 1];
    assert_eq!(
        value(&m, "scipad_coord_committed_step", &[], &text),
        STEPS as f64
    );
    assert_eq!(
        value(&m, "scipad_coord_steps_committed_total", &[], &text),
        STEPS as f64
    );
    assert_eq!(value(&m, "scipad_coord_run_finished", &[], &text), 1.0);
    assert_eq!(value(&m, "scipad_coord_workers_joined", &[], &text), 2.0);
    assert_eq!(
        value(&m, "scipad_coord_loss", &[("term", "total")], &text),
        last["loss"].as_f64().unwrap()
    );
    assert_eq!(
        value(&m, "scipad_coord_images_per_second", &[], &text),
        last["images_per_second"].as_f64().unwrap()
    );
    assert_eq!(
        value(&m, "scipad_coord_allreduce_last_seconds", &[], &text),
        last["allreduce_seconds"].as_f64().unwrap()
    );
    assert_eq!(
        value(
            &m,
            "scipad_coord_rpc_requests_total",
            &[("method", "Commit"), ("code", "Ok")],
            &text
        ),
        2.0 * STEPS as f64
    );
    for rank in ["0", "1"] {
        assert_eq!(
            value(&m, "scipad_coord_worker_up", &[("rank", rank)], &text),
            1.0
        );
        assert_eq!(
            value(
                &m,
                "scipad_coord_worker_last_step",
                &[("rank", rank)],
                &text
            ),
            STEPS as f64
        );
    }
    assert_eq!(
        value(&m, "scipad_coord_step_seconds_count", &[], &text),
        STEPS as f64
    );
    drop(coord);

    // The evaluation service: its metrics equal the results it wrote.
    let eval_metrics = format!("127.0.0.1:{eval_http}");
    let eval = Proc::start(
        "eval",
        env!("CARGO_BIN_EXE_scipad-eval"),
        &s(&[
            "watch",
            "--store",
            "store",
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
            "--metrics",
            &eval_metrics,
        ]),
        d,
    );
    let eval_addr = eval_metrics.parse().unwrap();
    // Checkpoints every 2 steps, at each epoch's end (3 steps) and at the last step.
    let checkpoints = std::fs::read_dir(d.join("store/runs/m/checkpoints"))
        .unwrap()
        .count() as f64;
    assert!(checkpoints >= 2.0);
    let (text, m) = wait_for(
        LIMIT,
        || eval.output(),
        || {
            let (text, m) = scrape(eval_addr).ok()?;
            (m.value("scipad_eval_checkpoints_evaluated_total", &[])? >= checkpoints
                && m.value("scipad_eval_last_step", &[("run", "m")])? == STEPS as f64)
                .then_some((text, m))
        },
    );
    assert!(value(&m, "scipad_eval_polls_total", &[], &text) >= 1.0);
    assert_eq!(
        value(&m, "scipad_eval_checkpoints_skipped_total", &[], &text),
        0.0
    );
    assert_eq!(
        value(&m, "scipad_eval_checkpoints_evaluated_total", &[], &text),
        checkpoints
    );
    for h in ["download", "evaluate", "upload"] {
        let n = value(&m, &format!("scipad_eval_{h}_seconds_count"), &[], &text);
        assert_eq!(n, checkpoints, "{h}");
    }
    let results: Value = serde_json::from_slice(
        &std::fs::read(d.join(format!(
            "store/runs/m/checkpoints/{STEPS:010}/eval/results.json"
        )))
        .unwrap(),
    )
    .unwrap();
    let metrics = results["metrics"].as_object().unwrap();
    assert!(metrics.contains_key("eigen/abs_rel") && metrics.contains_key("odom/ate_m"));
    let exposed: Vec<_> = m.series("scipad_eval_metric").collect();
    assert_eq!(exposed.len(), metrics.len(), "{text}");
    for (k, v) in metrics {
        assert_eq!(
            value(
                &m,
                "scipad_eval_metric",
                &[("run", "m"), ("metric", k)],
                &text
            ),
            v.as_f64().unwrap(),
            "{k}"
        );
    }
}
