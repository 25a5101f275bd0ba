//! `scipad-eval watch`: every checkpoint of a store evaluated once, results and index in the
//! store, idempotent across runs, corrupt checkpoints skipped with a message naming them.

use std::path::Path;
use std::process::Command;

use scipad_synth::{generate, SynthOptions};
use scipad_testkit::process::ok;
use serde_json::Value;

fn watch(d: &Path) -> String {
    ok(&Command::new(env!("CARGO_BIN_EXE_scipad-eval"))
        .args([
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
            "--once",
            "--keep-best",
            "5",
            "--metric",
            "eigen/abs_rel",
        ])
        .current_dir(d)
        .env("RUST_LOG", "info")
        .output()
        .expect("scipad-eval starts"))
}

fn ckpt(step: u64) -> String {
    format!("store/runs/wt/checkpoints/{step:010}")
}

#[test]
fn watch_evaluates_each_checkpoint_once_and_skips_corrupt_ones() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    let mut o = SynthOptions::new(d.join("synth"));
    o.drives = 2;
    o.frames_per_drive = 6;
    o.size = Some((192, 64));
    generate(&o, &|_, _| {}).unwrap();

    // Three checkpoints (steps 1, 2, 3); step 3 is held back until the third watch.
    ok(&Command::new(env!("CARGO_BIN_EXE_scipad-worker"))
        .args([
            "--data",
            "synth",
            "--max-steps",
            "3",
            "--store",
            "store",
            "--batch-size",
            "2",
            "--name",
            "wt",
            "--no-progress",
            "--set",
            "model.size=tiny",
            "--set",
            "data.height=64",
            "--set",
            "data.width=192",
            "--set",
            "run.checkpoint_every=1",
            "--set",
            "run.keep_last=10",
        ])
        .current_dir(d)
        .env("RUST_LOG", "warn")
        .output()
        .unwrap());
    for s in 1..=3 {
        assert!(d.join(ckpt(s)).join("manifest.json").is_file(), "step {s}");
    }
    std::fs::rename(d.join(ckpt(3)), d.join("held-back")).unwrap();

    let t = watch(d);
    assert!(
        t.contains("2 evaluated, 0 already evaluated, 0 skipped"),
        "{t}"
    );
    let mut results = Vec::new();
    for s in 1..=2 {
        let p = d.join(ckpt(s)).join("eval/results.json");
        let bytes = std::fs::read(&p).unwrap();
        let r: Value = serde_json::from_slice(&bytes).unwrap();
        assert_eq!(r["step"], s);
        assert_eq!(r["run"], "wt");
        let abs_rel = r["metrics"]["eigen/abs_rel"].as_f64().unwrap();
        assert!(abs_rel.is_finite() && abs_rel >= 0.0, "{r}");
        assert!(
            r["metrics"]["odom/ate_m"].as_f64().unwrap().is_finite(),
            "{r}"
        );
        assert!(d.join(ckpt(s)).join("eval/report.json").is_file());
        results.push(bytes);
    }
    let index: Value = serde_json::from_str(
        &std::fs::read_to_string(d.join("store/runs/wt/eval_index.json")).unwrap(),
    )
    .unwrap();
    let steps: Vec<&String> = index["results"].as_object().unwrap().keys().collect();
    assert_eq!(steps, ["1", "2"], "{index}");

    // Again: nothing to do, nothing rewritten.
    let t = watch(d);
    assert!(
        t.contains("0 evaluated, 2 already evaluated, 0 skipped"),
        "{t}"
    );
    for s in 1..=2 {
        let now = std::fs::read(d.join(ckpt(s)).join("eval/results.json")).unwrap();
        assert_eq!(now, results[s as usize - 1], "step {s} was rewritten");
    }

    // A third checkpoint arrives with a flipped byte in its weights: skipped, named.
    std::fs::rename(d.join("held-back"), d.join(ckpt(3))).unwrap();
    let model = d.join(ckpt(3)).join("model.bpk");
    let mut bytes = std::fs::read(&model).unwrap();
    let mid = bytes.len() / 2;
    bytes[mid] ^= 0x01;
    std::fs::write(&model, bytes).unwrap();
    let t = watch(d);
    assert!(
        t.contains("0 evaluated, 2 already evaluated, 1 skipped"),
        "{t}"
    );
    assert!(
        t.contains("0000000003") && t.contains("model.bpk") && t.contains("corrupt"),
        "{t}"
    );
    assert!(!d.join(ckpt(3)).join("eval/results.json").exists());
    for s in 1..=2 {
        let now = std::fs::read(d.join(ckpt(s)).join("eval/results.json")).unwrap();
        assert_eq!(now, results[s as usize - 1]);
    }
}
