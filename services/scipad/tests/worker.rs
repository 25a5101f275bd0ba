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

/// stdout + stderr, without the log's ANSI colour codes (`key=value` is split by them).
fn text(o: &Output) -> String {
    let all = format!(
        "{}{}",
        String::from_utf8_lossy(&o.stdout),
        String::from_utf8_lossy(&o.stderr)
    );
    let mut out = String::with_capacity(all.len());
    let mut rest = all.as_str();
    while let Some(i) = rest.find('\x1b') {
        out.push_str(&rest[..i]);
        rest = &rest[i..];
        rest = match rest.find('m') {
            Some(j) => &rest[j + 1..],
            None => "",
        };
    }
    out.push_str(rest);
    out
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

/// The tiny run the resume tests share: 8 frames make 6 snippets, batch 2 → 3 steps per
/// epoch, 2 epochs → 6 steps, a checkpoint after every step.
fn resume_args<'a>(store: &'a str, name: &'a str) -> Vec<&'a str> {
    vec![
        "--data",
        "synth",
        "--store",
        store,
        "--name",
        name,
        "--batch-size",
        "2",
        "--no-progress",
        "--set",
        "model.size=tiny",
        "--set",
        "data.height=64",
        "--set",
        "data.width=192",
        "--set",
        "data.intrinsics=calibration",
        "--set",
        "optim.epochs=2",
        "--set",
        "run.checkpoint_every=1",
        "--set",
        "run.keep_last=2",
        "--set",
        "run.log_every=1",
    ]
}

fn synth8(dir: &Path) {
    let mut synth = SynthOptions::new(dir.join("synth"));
    synth.drives = 1;
    synth.frames_per_drive = 8;
    synth.size = Some((192, 64));
    generate(&synth, &|_, _| {}).unwrap();
}

fn parameters(ck: &Path) -> Vec<f32> {
    use burn::module::{Module, ModuleVisitor, Param};
    struct Values(Vec<f32>);
    impl ModuleVisitor for Values {
        fn visit_float<const D: usize>(&mut self, param: &Param<burn::tensor::Tensor<D>>) {
            self.0.extend(param.val().into_data().iter::<f32>());
        }
    }
    let (_, model) =
        scipad_train::probe::load_checkpoint(ck, &burn::tensor::Device::flex()).unwrap();
    let mut v = Values(Vec::new());
    model.visit(&mut v);
    v.0
}

#[test]
fn a_killed_worker_resumes_and_ends_where_an_uninterrupted_run_does() {
    let dir = tempfile::tempdir().unwrap();
    synth8(dir.path());
    // SIGKILL once step 3's checkpoint is committed (step 4's may be under way).
    let mut child = std::process::Command::new(env!("CARGO_BIN_EXE_scipad-worker"))
        .args(resume_args("store", "k"))
        .current_dir(dir.path())
        .env("RUST_LOG", "info")
        .stdout(std::process::Stdio::null())
        .stderr(std::process::Stdio::null())
        .spawn()
        .unwrap();
    let ck = |step: u64| {
        dir.path()
            .join(format!("store/runs/k/checkpoints/{step:010}"))
    };
    let started = std::time::Instant::now();
    while !ck(3).join("manifest.json").exists() {
        assert!(
            child.try_wait().unwrap().is_none(),
            "the worker ended before step 3"
        );
        assert!(started.elapsed().as_secs() < 600, "no checkpoint at step 3");
        std::thread::sleep(std::time::Duration::from_millis(20));
    }
    child.kill().unwrap();
    let _ = child.wait();
    // Without --resume the run is refused, not overwritten.
    let out = worker(&resume_args("store", "k"), dir.path());
    let log = text(&out);
    assert!(!out.status.success() && log.contains("--resume"), "{log}");

    // Damage the newest committed checkpoint: the resume names it and takes the one before.
    let newest = (3..=6)
        .rev()
        .find(|&s| ck(s).join("manifest.json").exists())
        .unwrap();
    let model = ck(newest).join("model.bpk");
    let mut bytes = std::fs::read(&model).unwrap();
    let at = bytes.len() / 3;
    bytes[at] ^= 0x40;
    std::fs::write(&model, bytes).unwrap();
    let mut a = resume_args("store", "k");
    a.push("--resume");
    let out = worker(&a, dir.path());
    let log = text(&out);
    assert!(out.status.success(), "{log}");
    assert!(
        log.contains("skipping checkpoint")
            && log.contains(&format!("{newest:010}"))
            && log.contains("model.bpk"),
        "{log}"
    );
    assert!(
        log.contains(&format!("resumed_from={}", newest - 1)),
        "{log}"
    );
    // Retention kept the last 2.
    assert!(ck(6).join("manifest.json").is_file() && ck(5).join("manifest.json").is_file());
    assert!(!ck(3).exists(), "retention should have deleted step 3");

    let out = worker(&resume_args("store", "full"), dir.path());
    assert!(out.status.success(), "{}", text(&out));
    let full = parameters(&dir.path().join("store/runs/full/checkpoints/0000000006"));
    let resumed = parameters(&ck(6));
    assert_eq!(full.len(), resumed.len());
    assert!(
        full.iter()
            .zip(&resumed)
            .all(|(a, b)| a.to_bits() == b.to_bits()),
        "the resumed run's weights differ from the uninterrupted run's"
    );
}

/// A real S3 server (scipad-testkit's SeaweedFS); skipped with a message when `weed` is
/// missing, unless `SCIPAD_REQUIRE_S3` is set.
mod s3 {
    pub use scipad_testkit::seaweed::{Seaweed, ACCESS_KEY, BUCKET, SECRET_KEY};

    /// The store the tests' runs write to.
    pub fn store(server: &Seaweed) -> scipad_store::BlockingStore {
        let options = scipad_store::StoreOptions {
            endpoint: Some(server.endpoint.clone()),
            region: Some("us-east-1".into()),
            access_key_id: Some(ACCESS_KEY.into()),
            secret_access_key: Some(SECRET_KEY.into()),
            allow_http: Some(true),
            ..Default::default()
        };
        scipad_store::BlockingStore::open(&format!("s3://{BUCKET}/ci"), &options).unwrap()
    }

    /// The keys, for the worker processes.
    pub fn env() -> Vec<(&'static str, String)> {
        vec![
            ("AWS_ACCESS_KEY_ID", ACCESS_KEY.into()),
            ("AWS_SECRET_ACCESS_KEY", SECRET_KEY.into()),
            ("AWS_REGION", "us-east-1".into()),
        ]
    }
}

#[test]
fn trains_into_s3_and_resumes_from_it() {
    let Some(server) = s3::Seaweed::start("trains_into_s3_and_resumes_from_it") else {
        return;
    };
    let dir = tempfile::tempdir().unwrap();
    synth8(dir.path());
    let store = format!("s3://{}/ci", s3::BUCKET);
    let endpoint = format!("store.endpoint={:?}", server.endpoint);
    let run = |extra: &[&str]| {
        let mut a = resume_args(&store, "s3run");
        a.extend(["--set", endpoint.as_str(), "--set", "store.allow_http=true"]);
        a.extend_from_slice(extra);
        let out = Command::new(env!("CARGO_BIN_EXE_scipad-worker"))
            .args(&a)
            .current_dir(dir.path())
            .env("RUST_LOG", "info")
            .envs(s3::env())
            .output()
            .unwrap();
        let log = text(&out);
        assert!(out.status.success(), "{log}");
        log
    };
    run(&["--max-steps", "2"]);
    let log = run(&["--max-steps", "4", "--resume"]);
    assert!(log.contains("resumed_from=2"), "{log}");
    let listed = s3::store(&server).list_checkpoints("s3run").unwrap();
    let steps: Vec<u64> = listed.iter().map(|c| c.step).collect();
    assert_eq!(steps, vec![3, 4], "keep_last = 2");
    assert_eq!(listed[1].manifest.world_size, 1);
    assert!(listed[1].manifest.parts.contains_key("optimizer.bin"));
    // Nothing was written locally.
    assert!(!dir.path().join("s3:").exists() && !dir.path().join("scipad-runs").exists());
}
