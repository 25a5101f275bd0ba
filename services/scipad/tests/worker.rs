//! `scipad-worker` as users run it: real processes, real files.

use std::path::Path;
use std::process::{Command, Output};

use scipad_synth::{generate, SynthOptions};

fn worker(args: &[&str], cwd: &Path) -> Output {
    Command::new(env!("CARGO_BIN_EXE_scipad-worker"))
        .args(args)
        .current_dir(cwd)
        .env("RUST_LOG", "info")
        .output()
        .expect("scipad-worker starts")
}

fn text(o: &Output) -> String {
    format!(
        "{}{}",
        String::from_utf8_lossy(&o.stdout),
        String::from_utf8_lossy(&o.stderr)
    )
}

#[test]
fn trains_on_its_own_and_writes_a_checkpoint() {
    let dir = tempfile::tempdir().unwrap();
    let mut synth = SynthOptions::new(dir.path().join("synth"));
    synth.drives = 1;
    synth.frames_per_drive = 6;
    synth.size = Some((192, 64));
    generate(&synth, &|_, _| {}).unwrap();
    let out = worker(
        &[
            "--data",
            "synth",
            "--max-steps",
            "2",
            "--store",
            "store",
            "--batch-size",
            "2",
            "--name",
            "cli",
            "--set",
            "model.size=tiny",
            "--set",
            "data.height=64",
            "--set",
            "data.width=192",
            "--set",
            "data.intrinsics=calibration",
            "--set",
            "run.log_every=1",
        ],
        dir.path(),
    );
    let log = text(&out);
    assert!(out.status.success(), "{log}");
    assert!(
        log.contains("training done") && log.contains("effective configuration"),
        "{log}"
    );
    let ck = dir.path().join("store/runs/cli/checkpoints/0000000002");
    for f in ["model.bpk", "optimizer.bin", "config.toml", "state.json"] {
        assert!(ck.join(f).is_file(), "{} missing; {log}", f);
    }
    let saved = std::fs::read_to_string(ck.join("config.toml")).unwrap();
    let saved = scipad_train::TrainConfig::from_toml_str(&saved, "config.toml").unwrap();
    assert_eq!(saved.optim.batch_size, 2);
    assert_eq!(saved.run.max_steps, 2);
}

#[test]
fn print_config_shows_the_effective_configuration() {
    let dir = tempfile::tempdir().unwrap();
    let out = worker(
        &[
            "--print-config",
            "--batch-size",
            "12",
            "--set",
            "optim.lr_milestones=[15]",
        ],
        dir.path(),
    );
    let t = text(&out);
    assert!(out.status.success(), "{t}");
    let c =
        scipad_train::TrainConfig::from_toml_str(&String::from_utf8_lossy(&out.stdout), "stdout")
            .unwrap();
    assert_eq!(c.optim.batch_size, 12);
    assert_eq!(c.optim.lr_milestones, vec![15]);
}

#[test]
fn bad_input_is_a_clear_error_not_a_panic() {
    let dir = tempfile::tempdir().unwrap();
    std::fs::write(dir.path().join("bad.toml"), "[run]\nmax_step = 3\n").unwrap();
    let cases: Vec<(Vec<&str>, &str)> = vec![
        (vec!["--config", "bad.toml"], "run.max_step"),
        (
            vec!["--data", "no-such-folder", "--max-steps", "1"],
            "no-such-folder",
        ),
        (vec!["--backend", "tpu"], "tpu"),
        (vec!["--max-steps", "1"], "--data"),
    ];
    for (args, needle) in cases {
        let out = worker(&args, dir.path());
        let t = text(&out);
        assert_eq!(out.status.code(), Some(1), "{args:?}: {t}");
        assert!(
            t.contains("scipad-worker: error:") && t.contains(needle),
            "{args:?}: {t}"
        );
        assert!(!t.contains("panicked"), "{args:?}: {t}");
    }
    if !cfg!(feature = "cuda") {
        let out = worker(&["--backend", "cuda", "--data", "x"], dir.path());
        let t = text(&out);
        assert_eq!(out.status.code(), Some(1), "{t}");
        assert!(
            t.contains("not compiled into this binary") && t.contains("flex, ndarray"),
            "{t}"
        );
    }
}
