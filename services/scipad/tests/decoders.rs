//! Decode workers feeding the trainer (issue 7), with real processes and real shared memory:
//! the batches and the whole run are bit for bit those of in-process loading, with spawned
//! decoders, with a decoder killed mid-run, and with a sidecar the worker connects to.

use std::io::{BufRead, BufReader};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use scipad_synth::{generate, SynthOptions};
use scipad_train::batch::HostBatch;
use scipad_train::batch_source::{decode_config, BatchSource, SourcePlan};
use scipad_train::error::TrainError;
use scipad_train::TrainConfig;

const WORKER: &str = env!("CARGO_BIN_EXE_scipad-worker");
const LIMIT: Duration = Duration::from_secs(600);

/// 8 frames at 160×64: 6 snippets.
fn synth(dir: &Path) -> PathBuf {
    let mut synth = SynthOptions::new(dir.join("synth"));
    synth.drives = 1;
    synth.frames_per_drive = 8;
    synth.size = Some((160, 64));
    synth.threads = Some(1);
    generate(&synth, &|_, _| {}).unwrap();
    dir.join("synth")
}

/// The run every test trains: the tiny model at 64×160, augmentation on (flips and jitter
/// drawn per snippet), batch 2, 5 steps (3 per epoch, so the source crosses an epoch end).
fn run_args(name: &str) -> Vec<String> {
    [
        "--data",
        "synth",
        "--store",
        "store",
        "--max-steps",
        "5",
        "--batch-size",
        "2",
        "--name",
        name,
        "--no-progress",
        "--log-format",
        "json",
        "--set",
        "model.size=tiny",
        "--set",
        "data.height=64",
        "--set",
        "data.width=160",
        "--set",
        "data.intrinsics=calibration",
        "--set",
        "data.augment=true",
        "--set",
        "run.seed=7",
        "--set",
        "run.log_every=1",
    ]
    .iter()
    .map(|s| s.to_string())
    .collect()
}

/// A running `scipad-worker` whose stderr lines are collected on a thread.
struct Running {
    child: Child,
    lines: std::sync::mpsc::Receiver<String>,
    log: Vec<String>,
}

fn start(args: &[String], cwd: &Path) -> Running {
    let mut child = Command::new(WORKER)
        .args(args)
        .current_dir(cwd)
        .env("RUST_LOG", "info")
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .expect("scipad-worker starts");
    let stderr = child.stderr.take().unwrap();
    let (tx, lines) = std::sync::mpsc::channel();
    std::thread::spawn(move || {
        for line in BufReader::new(stderr).lines().map_while(Result::ok) {
            if tx.send(line).is_err() {
                return;
            }
        }
    });
    Running {
        child,
        lines,
        log: Vec::new(),
    }
}

impl Running {
    /// Collects lines until `until` matches one (true) or the process ends (false).
    fn wait_for(&mut self, until: impl Fn(&str) -> bool) -> bool {
        let started = Instant::now();
        while started.elapsed() < LIMIT {
            match self.lines.recv_timeout(Duration::from_millis(100)) {
                Ok(line) => {
                    let hit = until(&line);
                    self.log.push(line);
                    if hit {
                        return true;
                    }
                }
                Err(std::sync::mpsc::RecvTimeoutError::Disconnected) => return false,
                Err(std::sync::mpsc::RecvTimeoutError::Timeout) => {}
            }
        }
        let _ = self.child.kill();
        panic!(
            "no matching line within {LIMIT:?}:\n{}",
            self.log.join("\n")
        );
    }

    /// Waits for the end; returns the whole log after asserting success.
    fn finish(mut self, what: &str) -> Vec<String> {
        self.wait_for(|_| false);
        let status = self.child.wait().unwrap();
        assert!(status.success(), "{what}:\n{}", self.log.join("\n"));
        self.log
    }
}

/// The JSON log lines whose message is `message`.
fn events(log: &[String], message: &str) -> Vec<serde_json::Value> {
    log.iter()
        .filter_map(|l| serde_json::from_str::<serde_json::Value>(l).ok())
        .filter(|v| v["fields"]["message"] == message)
        .collect()
}

/// `(step, loss)` of every step line, as logged (f32 values, printed exactly).
fn losses(log: &[String]) -> Vec<(u64, String)> {
    events(log, "step")
        .iter()
        .map(|v| {
            (
                v["fields"]["step"].as_u64().unwrap(),
                v["fields"]["loss"].to_string(),
            )
        })
        .collect()
}

fn parameters(dir: &Path, name: &str, step: u64) -> Vec<u32> {
    let ck = dir.join(format!("store/runs/{name}/checkpoints/{step:010}"));
    let (_, model) =
        scipad_train::probe::load_checkpoint(&ck, &burn::tensor::Device::flex()).unwrap();
    scipad_dist::flat::parameter_values(&model)
        .iter()
        .map(|v| v.to_bits())
        .collect()
}

/// The process ids of `pid`'s children that run `scipad-worker decode`.
fn decoder_children(pid: u32) -> Vec<u32> {
    let mut out = Vec::new();
    for entry in std::fs::read_dir("/proc").unwrap().flatten() {
        let Some(child) = entry
            .file_name()
            .to_str()
            .and_then(|n| n.parse::<u32>().ok())
        else {
            continue;
        };
        // /proc/<pid>/stat: "pid (comm) state ppid ..."; comm may hold spaces.
        let stat = std::fs::read_to_string(entry.path().join("stat")).unwrap_or_default();
        let ppid = stat
            .rsplit_once(')')
            .and_then(|(_, rest)| rest.split_whitespace().nth(1))
            .and_then(|p| p.parse::<u32>().ok());
        if ppid != Some(pid) {
            continue;
        }
        let cmdline = std::fs::read(entry.path().join("cmdline")).unwrap_or_default();
        if cmdline.split(|&b| b == 0).nth(1) == Some(&b"decode"[..]) {
            out.push(child);
        }
    }
    out
}

fn sample_config(data: &Path, extra: &[&str]) -> TrainConfig {
    let mut args = vec![
        format!("data.path=\"{}\"", data.display()),
        "data.height=64".into(),
        "data.width=160".into(),
        "data.intrinsics=\"calibration\"".into(),
        "run.seed=7".into(),
    ];
    args.extend(extra.iter().map(|a| a.to_string()));
    let mut c = TrainConfig::load(None, &args).unwrap();
    c.data.loader_threads = 1;
    c
}

fn bits(v: &[f32]) -> Vec<u32> {
    v.iter().map(|x| x.to_bits()).collect()
}

fn assert_same_batch(a: &HostBatch, b: &HostBatch) {
    assert_eq!(a.indices, b.indices);
    assert_eq!(a.offsets, b.offsets);
    assert_eq!(a.shape, b.shape);
    for (x, y) in a.frames.iter().zip(&b.frames) {
        assert!(bits(x) == bits(y), "frames of {:?}", a.indices);
    }
    for (x, y) in a.frames_aug.iter().zip(&b.frames_aug) {
        assert!(bits(x) == bits(y), "augmented frames of {:?}", a.indices);
    }
    assert_eq!(a.target_pyramid.len(), 3);
    for (x, y) in a.target_pyramid.iter().zip(&b.target_pyramid) {
        assert!(bits(x) == bits(y), "pyramid of {:?}", a.indices);
    }
    assert_eq!(bits(&a.k), bits(&b.k));
    assert_eq!(bits(&a.inv_k), bits(&b.inv_k));
    assert!(
        a.labels.as_deref().map(bits) == b.labels.as_deref().map(bits),
        "labels of {:?}",
        a.indices
    );
}

/// Every batch of a source over `groups`, with its tag; the error that ends it, if any.
fn drain(
    plan: SourcePlan,
    groups: Vec<Result<(usize, Vec<usize>), TrainError>>,
) -> (Vec<(usize, HostBatch)>, Option<String>) {
    let mut source = BatchSource::start(plan, groups.into_iter(), 2).expect("source starts");
    let mut out = Vec::new();
    while let Some((item, _waited)) = source.next_batch() {
        match item {
            Ok(b) => out.push(b),
            Err(e) => return (out, Some(e.to_string())),
        }
    }
    (out, None)
}

#[test]
fn decoded_batches_are_the_in_process_batches_bit_for_bit() {
    let dir = tempfile::tempdir().unwrap();
    let data = synth(dir.path());
    // With the synthetic set's semantic labels, which travel as a plane of class ids.
    let config = sample_config(
        &data,
        &[
            "loss.preset=\"scipad_release\"",
            "data.semantic_labels=true",
        ],
    );
    let loader = scipad_train::trainer::open_training_data(&config).unwrap();
    assert_eq!(loader.len(), 6);
    // Overlapping groups in no particular order, a repeated snippet, then an error from the
    // group iterator: it arrives after the batches before it, in both sources.
    let groups = || -> Vec<Result<(usize, Vec<usize>), TrainError>> {
        vec![
            Ok((0, vec![4, 1])),
            Ok((1, vec![0, 5, 2])),
            Ok((2, vec![3, 3])),
            Ok((3, vec![1, 2, 0, 4])),
            Err(TrainError::Runtime("lease 5 refused".into())),
            Ok((4, vec![5])),
        ]
    };
    let (local, local_err) = drain(
        SourcePlan::InProcess {
            loader: loader.clone(),
            threads: 1,
        },
        groups(),
    );
    let shared = SourcePlan::Shared {
        k: 2,
        connect: false,
        config: decode_config(&config).unwrap(),
        options: scipad_decode::PoolOptions {
            program: Some(WORKER.into()),
            program_args: vec!["decode".into()],
            ..scipad_decode::PoolOptions::default()
        },
        fallback: None,
    };
    let (decoded, decoded_err) = drain(shared, groups());
    assert_eq!(local.len(), 4);
    let labels = local[0].1.labels.as_ref().expect("labels were asked for");
    assert_eq!(labels.len(), 2 * 64 * 160);
    assert!(
        labels.iter().any(|&c| c != labels[0]),
        "more than one class"
    );
    assert_eq!(
        decoded.iter().map(|(t, _)| *t).collect::<Vec<_>>(),
        vec![0, 1, 2, 3]
    );
    for ((ta, a), (tb, b)) in local.iter().zip(&decoded) {
        assert_eq!(ta, tb);
        assert_same_batch(a, b);
    }
    for err in [local_err, decoded_err] {
        assert!(
            err.as_deref()
                .unwrap_or_default()
                .contains("lease 5 refused"),
            "{err:?}"
        );
    }
    // Decoders that cannot start are an error naming them (no silent fallback unless
    // data.decoders = "auto").
    let broken = SourcePlan::Shared {
        k: 1,
        connect: false,
        config: decode_config(&config).unwrap(),
        options: scipad_decode::PoolOptions {
            program: Some(dir.path().join("no-such-decoder")),
            ..scipad_decode::PoolOptions::default()
        },
        fallback: None,
    };
    let err = BatchSource::<usize, TrainError>::start(broken, std::iter::empty(), 1)
        .err()
        .expect("no decoder program");
    assert!(err.to_string().contains("no-such-decoder"), "{err}");
    // With the auto fallback, the same failure loads in-process.
    let fallback = SourcePlan::Shared {
        k: 1,
        connect: false,
        config: decode_config(&config).unwrap(),
        options: scipad_decode::PoolOptions {
            program: Some(dir.path().join("no-such-decoder")),
            ..scipad_decode::PoolOptions::default()
        },
        fallback: Some((loader.clone(), 1)),
    };
    let (batches, err) = drain(fallback, vec![Ok((0, vec![4, 1]))]);
    assert!(err.is_none(), "{err:?}");
    assert_same_batch(&batches[0].1, &local[0].1);
}

#[test]
fn a_run_fed_by_decoders_is_the_in_process_run_bit_for_bit() {
    let dir = tempfile::tempdir().unwrap();
    synth(dir.path());
    // A sidecar for run "sidecar": started first, with the decode configuration the worker
    // prints for the same run options.
    let pool = format!("scipad-test-{}-sidecar", std::process::id());
    let mut print = run_args("sidecar");
    print.push("--print-decode-config".into());
    let printed = Command::new(WORKER)
        .args(&print)
        .current_dir(dir.path())
        .output()
        .unwrap();
    assert!(
        printed.status.success(),
        "{}",
        String::from_utf8_lossy(&printed.stderr)
    );
    let decode_json: serde_json::Value = serde_json::from_slice(&printed.stdout).unwrap();
    assert_eq!(decode_json["payload"], "u8");
    assert_eq!(decode_json["seed"], 7);
    std::fs::write(dir.path().join("decode.json"), &printed.stdout).unwrap();
    let mut sidecar = Command::new(WORKER)
        .args([
            "decode",
            "--pool",
            pool.as_str(),
            "--slot",
            "0",
            "--config",
            "decode.json",
        ])
        .current_dir(dir.path())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();

    let with = |name: &str, extra: &[&str]| {
        let mut a = run_args(name);
        a.extend(extra.iter().map(|s| s.to_string()));
        a
    };
    let local = start(&with("local", &["--decoders", "0"]), dir.path());
    let spawned = start(&with("spawned", &["--decoders", "2"]), dir.path());
    let side = start(
        &with(
            "sidecar",
            &["--decoders", "1", "--decoder-service", pool.as_str()],
        ),
        dir.path(),
    );
    let mut killed = start(&with("killed", &["--decoders", "2"]), dir.path());
    // Kill one of its decoders once the first step is done (steps 2..5 are still ahead,
    // some of their snippets assigned to it).
    assert!(
        killed.wait_for(|l| l.contains("\"message\":\"step\"")),
        "{}",
        killed.log.join("\n")
    );
    let victims = decoder_children(killed.child.id());
    assert_eq!(victims.len(), 2, "decoders of the worker: {victims:?}");
    let status = Command::new("kill")
        .args(["-KILL", &victims[0].to_string()])
        .status()
        .unwrap();
    assert!(status.success());

    let logs: Vec<(&str, Vec<String>)> = vec![
        ("local", local.finish("--decoders 0")),
        ("spawned", spawned.finish("--decoders 2")),
        ("sidecar", side.finish("--decoder-service")),
        ("killed", killed.finish("--decoders 2, one killed")),
    ];
    // The sidecar exits once its pool (the worker) is gone.
    let started = Instant::now();
    while sidecar.try_wait().unwrap().is_none() {
        assert!(
            started.elapsed() < Duration::from_secs(30),
            "the sidecar did not exit"
        );
        std::thread::sleep(Duration::from_millis(50));
    }
    let mut sidecar_log = String::new();
    std::io::Read::read_to_string(&mut sidecar.stderr.take().unwrap(), &mut sidecar_log).unwrap();
    assert!(sidecar.wait().unwrap().success(), "{sidecar_log}");

    // Each run says where its batches came from, and how long it waited for them.
    let source = |log: &[String]| events(log, "training starts")[0]["fields"]["data"].to_string();
    assert!(source(&logs[0].1).contains("in-process"), "{:?}", logs[0].1);
    assert!(
        source(&logs[1].1).contains("2 decoder process"),
        "{:?}",
        logs[1].1
    );
    assert!(source(&logs[2].1).contains(&pool), "{:?}", logs[2].1);
    for (name, log) in &logs {
        let done = &events(log, "training done")[0]["fields"];
        let wait: f64 = done["data_wait_s"].as_str().unwrap().parse().unwrap();
        assert!(wait >= 0.0 && wait.is_finite(), "{name}: {done}");
        assert!(events(log, "step")
            .iter()
            .all(|s| s["fields"]["data_wait_ms"].is_string()));
    }
    let killed_log = logs[3].1.join("\n");
    assert!(killed_log.contains("decoder lost"), "{killed_log}");

    // The same losses at every step and the same final weights, bit for bit.
    let reference = losses(&logs[0].1);
    assert_eq!(reference.len(), 5, "{:?}", logs[0].1);
    let weights = parameters(dir.path(), "local", 5);
    for (name, log) in &logs[1..] {
        assert_eq!(
            losses(log),
            reference,
            "{name}: losses differ from in-process loading"
        );
        assert!(
            parameters(dir.path(), name, 5) == weights,
            "{name}: the final weights differ from in-process loading"
        );
    }
}

#[test]
fn bad_decoder_flags_are_clear_errors() {
    let dir = tempfile::tempdir().unwrap();
    synth(dir.path());
    let run = |extra: &[&str]| {
        let mut a = run_args("bad");
        a.extend(extra.iter().map(|s| s.to_string()));
        Command::new(WORKER)
            .args(&a)
            .current_dir(dir.path())
            .output()
            .unwrap()
    };
    let out = run(&["--decoders", "many"]);
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        !out.status.success() && err.contains("--decoders") && err.contains("many"),
        "{err}"
    );
    let out = run(&["--decoder-service", "pool-x"]);
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        !out.status.success() && err.contains("data.decoders") && err.contains("pool-x"),
        "{err}"
    );
}
