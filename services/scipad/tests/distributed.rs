//! `scipad-coord` and `scipad-worker` as separate processes on loopback: a real gRPC
//! coordinator, real ring all-reduce between the workers, real files.

use std::path::{Path, PathBuf};
use std::process::{Child, Command, Output, Stdio};
use std::time::{Duration, Instant};

use burn::tensor::Device;
use scipad_synth::{generate, SynthOptions};

mod proxy;
use proxy::{FaultProxy, Impairment};
use scipad_testkit::process::text;

/// The run shared by the tests: the tiny model at 64×192 on the synthetic set.
const TINY: [&str; 10] = [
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
];

fn synth(dir: &Path, frames: usize) -> PathBuf {
    let mut synth = SynthOptions::new(dir.join("synth"));
    synth.drives = 1;
    synth.frames_per_drive = frames;
    synth.size = Some((192, 64));
    generate(&synth, &|_, _| {}).unwrap();
    dir.join("synth")
}

fn free_port() -> u16 {
    std::net::TcpListener::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap()
        .port()
}

fn spawn(bin: &str, args: &[String], cwd: &Path) -> Child {
    Command::new(bin)
        .args(args)
        .current_dir(cwd)
        .env("RUST_LOG", "info")
        .env_remove("RANK")
        .env_remove("WORLD_SIZE")
        .env_remove("MASTER_ADDR")
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .expect("binary starts")
}

fn coord(args: &[&str], port: u16, cwd: &Path) -> Child {
    // Loopback, no token: --insecure (tests/security.rs covers the token and TLS).
    let mut all: Vec<String> = vec![
        "--listen".into(),
        format!("127.0.0.1:{port}"),
        "--insecure".into(),
    ];
    all.extend(args.iter().map(|s| s.to_string()));
    spawn(env!("CARGO_BIN_EXE_scipad-coord"), &all, cwd)
}

fn worker(args: &[&str], port: u16, cwd: &Path) -> Child {
    let mut all: Vec<String> = vec![
        "--coord".into(),
        format!("127.0.0.1:{port}"),
        "--no-progress".into(),
        "--insecure".into(),
    ];
    all.extend(args.iter().map(|s| s.to_string()));
    spawn(env!("CARGO_BIN_EXE_scipad-worker"), &all, cwd)
}

/// Waits for a child with a deadline (a hung run fails the test instead of hanging CI).
fn finish(child: Child, what: &str, limit: Duration) -> Output {
    let started = Instant::now();
    let mut child = child;
    loop {
        if child.try_wait().unwrap().is_some() {
            return child.wait_with_output().unwrap();
        }
        if started.elapsed() > limit {
            let _ = child.kill();
            let out = child.wait_with_output().unwrap();
            panic!("{what} did not finish in {limit:?}:\n{}", text(&out));
        }
        std::thread::sleep(Duration::from_millis(50));
    }
}

fn args<'a>(extra: &[&'a str]) -> Vec<&'a str> {
    let mut v: Vec<&str> = TINY.to_vec();
    v.extend_from_slice(extra);
    v
}

const LIMIT: Duration = Duration::from_secs(600);

#[test]
fn two_workers_train_two_epochs_using_every_snippet_once_per_epoch() {
    let dir = tempfile::tempdir().unwrap();
    // 8 frames make 6 snippets: 2 workers × batch 1 → 3 steps per epoch.
    synth(dir.path(), 8);
    let port = free_port();
    let c = coord(
        &args(&[
            "--workers",
            "2",
            "--data",
            "synth",
            "--store",
            "store",
            "--set",
            "optim.batch_size=1",
            "--set",
            "optim.epochs=3",
            "--set",
            "optim.learning_rate=0.001",
            "--set",
            "run.name=dp",
            "--set",
            "run.checksum_every=1",
        ]),
        port,
        dir.path(),
    );
    let w0 = worker(&["--data", "synth", "--store", "store"], port, dir.path());
    let w1 = worker(
        &["--data", "synth", "--store", "store", "--backend", "flex"],
        port,
        dir.path(),
    );
    let (o0, o1) = (finish(w0, "worker", LIMIT), finish(w1, "worker", LIMIT));
    let oc = finish(c, "coordinator", LIMIT);
    assert!(o0.status.success(), "worker:\n{}", text(&o0));
    assert!(o1.status.success(), "worker:\n{}", text(&o1));
    assert!(oc.status.success(), "coordinator:\n{}", text(&oc));

    let report = run_report(dir.path(), "dp");
    assert_eq!(report["world_size"], 2);
    let snippets = report["snippets"].as_u64().unwrap();
    assert_eq!(snippets, 6);
    assert_eq!(report["committed_steps"], 9);
    // The ledger: every snippet exactly once in each epoch.
    let ledger = report["ledger"].as_array().unwrap();
    assert_eq!(ledger.len(), 3);
    for (epoch, used) in ledger.iter().enumerate() {
        let mut used: Vec<u64> = used
            .as_array()
            .unwrap()
            .iter()
            .map(|v| v.as_u64().unwrap())
            .collect();
        used.sort();
        assert_eq!(used, (0..snippets).collect::<Vec<_>>(), "epoch {epoch}");
    }
    // Losses fall: the last epoch's mean photometric error is below the first's.
    let steps = report["steps"].as_array().unwrap();
    let mean = |epoch: u64| {
        let v: Vec<f64> = steps
            .iter()
            .filter(|s| s["epoch"].as_u64() == Some(epoch))
            .map(|s| s["photometric"].as_f64().unwrap())
            .collect();
        v.iter().sum::<f64>() / v.len() as f64
    };
    assert!(mean(2) < mean(0), "photometric {} -> {}", mean(0), mean(2));
    // Rank 0 checkpointed each epoch end; checksums agreed at every step (else the run fails).
    for step in [3, 6, 9] {
        let ck = dir
            .path()
            .join(format!("store/runs/dp/checkpoints/{step:010}/model.bpk"));
        assert!(ck.is_file(), "{} missing", ck.display());
        // The data cursor: an epoch's end checkpoints as "next epoch, nothing done yet".
        let state: serde_json::Value =
            serde_json::from_slice(&std::fs::read(ck.with_file_name("state.json")).unwrap())
                .unwrap();
        assert_eq!(state["epoch"], step / 3, "{state}");
        assert_eq!(state["batches_done"], 0, "{state}");
    }
    assert!(text(&oc).contains("step committed"), "{}", text(&oc));
}

/// The Euclidean distance between two parameter vectors.
fn norm_diff(a: &[f32], b: &[f32]) -> f64 {
    a.iter()
        .zip(b)
        .map(|(x, y)| (*x as f64 - *y as f64).powi(2))
        .sum::<f64>()
        .sqrt()
}

/// The model of the checkpoint at `step` of run `name`.
fn checkpoint_model(store: &Path, name: &str, step: u64) -> scipad_train::model::ScipadModel {
    let dir = store.join(format!("runs/{name}/checkpoints/{step:010}"));
    scipad_train::probe::load_checkpoint(&dir, &Device::flex())
        .unwrap()
        .1
}

/// Parameters of the checkpoint at `step` of run `name`.
fn parameters(store: &Path, name: &str, step: u64) -> Vec<f32> {
    scipad_dist::flat::parameter_values(&checkpoint_model(store, name, step))
}

/// ManyDepth's framework over two workers: the replicas stay identical every step (the
/// coordinator compares checksums, which cover the depth-bin range each replica updates from
/// its own batch), and at `optim.freeze_teacher_epoch` both freeze the teacher together.
#[test]
fn two_workers_train_the_multi_frame_framework_and_freeze_its_teacher_together() {
    let dir = tempfile::tempdir().unwrap();
    // 8 frames make 6 snippets: 2 workers × batch 1 → 3 steps per epoch.
    synth(dir.path(), 8);
    let port = free_port();
    let c = coord(
        &args(&[
            "--workers",
            "2",
            "--data",
            "synth",
            "--store",
            "store",
            "--set",
            "loss.preset=\"manydepth\"",
            "--set",
            "optim.batch_size=1",
            "--set",
            "optim.epochs=2",
            "--set",
            "optim.freeze_teacher_epoch=1",
            "--set",
            "run.name=\"md\"",
            "--set",
            "run.checksum_every=1",
        ]),
        port,
        dir.path(),
    );
    let ws: Vec<Child> = (0..2)
        .map(|_| worker(&["--data", "synth", "--store", "store"], port, dir.path()))
        .collect();
    let outs: Vec<Output> = ws.into_iter().map(|w| finish(w, "worker", LIMIT)).collect();
    let oc = finish(c, "coordinator", LIMIT);
    for o in &outs {
        assert!(o.status.success(), "worker:\n{}", text(o));
        assert!(
            text(o).contains("teacher DepthNet and PoseNet frozen"),
            "{}",
            text(o)
        );
    }
    assert!(oc.status.success(), "coordinator:\n{}", text(&oc));
    let store = dir.path().join("store");
    let (epoch0, last) = (
        checkpoint_model(&store, "md", 3),
        checkpoint_model(&store, "md", 6),
    );
    use scipad_dist::flat::parameter_values as pv;
    assert_eq!(
        pv(&epoch0.depth),
        pv(&last.depth),
        "the frozen teacher moved"
    );
    assert_eq!(pv(&epoch0.pose), pv(&last.pose), "the frozen PoseNet moved");
    let (s0, s1) = (epoch0.multi.unwrap(), last.multi.unwrap());
    assert_ne!(pv(&s0), pv(&s1), "the student stopped training");
    let (r0, r1) = (s0.depth_bin_tracker(), s1.depth_bin_tracker());
    assert_eq!(r0, r1, "the range followed a frozen teacher");
    assert_ne!(
        (r0.min_depth, r0.max_depth),
        (0.1, 10.0),
        "the range never followed the teacher"
    );
}

/// Over a ring striped three ways (`--ring-stripes 3`: three connections per link, each
/// all-reducing a third of the gradient); the other split checks use one.
#[test]
fn two_workers_with_batch_b_match_one_worker_with_batch_2b() {
    let parameters = batch_split_matches_whole(&["--ring-stripes", "3"], 1e-2);
    // Not vacuous: a stripe is never under a chunk, so the gradient must span 3 chunks.
    assert!(
        parameters > 3 * scipad_dist::ring::CHUNK_ELEMENTS,
        "{parameters} values: too few to be striped three ways"
    );
}

/// The same with ManyDepth's framework, whose depth-bin range, averaged over the replicas,
/// must be the whole batch's (its matching augmentation draws per sample, so it is off here).
/// The bound is looser: the cost volume's argmin over depth bins and the consistency mask are
/// per-pixel discontinuities that float32 summation order can flip (measured 1.65e-2 of a
/// step, session 8; a wrongly scaled or missing gradient part is of the order of a step).
#[test]
fn two_workers_with_batch_b_match_one_worker_with_batch_2b_in_the_multi_frame_framework() {
    batch_split_matches_whole(&MULTI_FRAME, 5e-2);
}

/// ManyDepth's framework for the split-against-whole checks (the matching augmentation draws
/// per sample, so it is off; 30 epochs keep the teacher unfrozen).
const MULTI_FRAME: [&str; 6] = [
    "--set",
    "loss.preset=\"manydepth\"",
    "--set",
    "loss.matching_augmentation=false",
    "--set",
    "optim.epochs=30",
];

/// Synchronised BatchNorm in training mode: the two replicas' statistics are the whole
/// batch's, so 2 × batch 2 must match 1 × batch 4 with BatchNorm on batch statistics (which
/// per-replica statistics, `batch`, do not: see ARCHITECTURE.md for the measured gap).
#[test]
fn two_workers_with_synchronised_batch_norm_match_one_worker_with_the_whole_batch() {
    let (differ, moved, _) = split_against_whole(&["--set", "model.batch_norm=\"sync\""]);
    // Measured 5.6e-4 of a step (session 21).
    assert!(
        differ < 1e-2 * moved,
        "synchronised: split differs by {differ:e}, one step moves {moved:e}"
    );
    // Not vacuous: with per-replica statistics the same split is 0.38 of a step off.
    let (differ, moved, _) = split_against_whole(&["--set", "model.batch_norm=\"batch\""]);
    assert!(
        differ > 0.1 * moved,
        "per-replica statistics: split differs by only {differ:e}, one step moves {moved:e}"
    );
}

/// The same in ManyDepth's framework, whose lookup frames also pass the encoder's BatchNorms
/// (outside autodiff: forward-only sums).
#[test]
fn synchronised_batch_norm_in_the_multi_frame_framework_matches_the_whole_batch() {
    let sync = [&MULTI_FRAME[..], &["--set", "model.batch_norm=\"sync\""]].concat();
    batch_split_matches_whole(&sync, 5e-2);
}

/// Runs 3 SGD steps as 2 workers × batch 2 and as 1 worker × batch 4 and compares the
/// weights, relative to one step's size, against `bound`; returns the model's number of
/// checkpointed values.
fn batch_split_matches_whole(extra: &[&str], bound: f64) -> usize {
    let (differ, moved, parameters) = split_against_whole(extra);
    // A wrongly scaled or missing gradient part differs by the order of a step (ratio ~1).
    // float32 summation order (and per-pixel minimum / auto-mask ties it can flip) stay far
    // below: measured 1.8e-3 of a step with the rich synthetic textures (session 5), 100x
    // under this bound and 500x under a real fault.
    assert!(
        differ < bound * moved,
        "split differs by {differ:e}, one step moves {moved:e}"
    );
    parameters
}

/// 3 SGD steps as 2 workers × batch 2 and as 1 worker × batch 4: how far apart the weights
/// (and buffers) end, how far one step moves them, and how many values they are.
fn split_against_whole(extra: &[&str]) -> (f64, f64, usize) {
    let dir = tempfile::tempdir().unwrap();
    synth(dir.path(), 10);
    // SGD (Adam would hide a wrongly scaled gradient), BatchNorm on its running statistics,
    // no augmentation, and the loss without its per-pixel discontinuities (minimum over
    // sources, auto-mask ties), so float32 summation order is the only other difference.
    let common = [
        "--data",
        "synth",
        "--store",
        "store",
        "--max-steps",
        "3",
        "--set",
        "optim.optimizer=\"sgd\"",
        "--set",
        "optim.learning_rate=0.05",
        "--set",
        "model.batch_norm=\"running\"",
        "--set",
        "data.augment=false",
        "--set",
        "loss.automask=false",
        "--set",
        "loss.avg_reprojection=true",
    ];
    let mut runs = Vec::new();
    for (name, workers, batch) in [("split", 2, "2"), ("whole", 1, "4")] {
        let port = free_port();
        let workers_s = workers.to_string();
        let batch_set = format!("optim.batch_size={batch}");
        let name_set = format!("run.name=\"{name}\"");
        let mut a = args(&common);
        a.extend_from_slice(extra);
        a.extend([
            "--workers",
            workers_s.as_str(),
            "--set",
            batch_set.as_str(),
            "--set",
            name_set.as_str(),
        ]);
        let c = coord(&a, port, dir.path());
        let ws: Vec<Child> = (0..workers)
            .map(|_| worker(&["--data", "synth", "--store", "store"], port, dir.path()))
            .collect();
        runs.push((c, ws));
    }
    for (c, ws) in runs {
        for w in ws {
            let o = finish(w, "worker", LIMIT);
            assert!(o.status.success(), "worker:\n{}", text(&o));
        }
        let o = finish(c, "coordinator", LIMIT);
        assert!(o.status.success(), "coordinator:\n{}", text(&o));
    }
    let store = dir.path().join("store");
    let split = parameters(&store, "split", 3);
    let whole = parameters(&store, "whole", 3);
    // Step 2 ends the first epoch (8 snippets / 4 per step), so it is checkpointed too: how far
    // one SGD step moved the weights sets the scale the difference is measured against.
    let whole_before = parameters(&store, "whole", 2);
    assert_eq!(split.len(), whole.len());
    let moved = norm_diff(&whole, &whole_before);
    let differ = norm_diff(&split, &whole);
    eprintln!("|one SGD step| = {moved:e}; |split - whole| after 3 steps = {differ:e}");
    assert!(
        moved > 1e-4,
        "SGD barely moved the weights ({moved:e}): the check would be vacuous"
    );
    let range = |name: &str| {
        checkpoint_model(&store, name, 3)
            .multi
            .map(|m| m.depth_bin_tracker())
    };
    // Measured 1e-6 m apart; rank 0's range broadcast instead of the mean would be off by
    // 0.01 of the batches' difference in teacher range (1e-3 m and more).
    if let (Some(s), Some(w)) = (range("split"), range("whole")) {
        eprintln!("depth-bin range: split {s:?}, whole {w:?}");
        assert!(
            (s.min_depth - w.min_depth).abs() < 1e-4 && (s.max_depth - w.max_depth).abs() < 1e-4,
            "the replicas' range {s:?} is not the whole batch's {w:?}"
        );
    }
    (differ, moved, split.len())
}

#[test]
fn bad_joins_are_refused_with_clear_errors() {
    let dir = tempfile::tempdir().unwrap();
    synth(dir.path(), 6);
    // No coordinator: the worker retries, then names the address.
    let port = free_port();
    let o = finish(
        worker(
            &["--data", "synth", "--connect-timeout", "1"],
            port,
            dir.path(),
        ),
        "worker",
        LIMIT,
    );
    assert!(!o.status.success());
    let log = text(&o);
    assert!(
        log.contains(&format!("127.0.0.1:{port}")) && log.contains("cannot reach"),
        "{log}"
    );
    // A striping the ring cannot have: the coordinator refuses to start, naming the flag.
    for stripes in ["0", "17"] {
        let o = finish(
            coord(
                &args(&[
                    "--workers",
                    "2",
                    "--data",
                    "synth",
                    "--ring-stripes",
                    stripes,
                ]),
                free_port(),
                dir.path(),
            ),
            "coordinator",
            LIMIT,
        );
        let log = text(&o);
        assert!(
            !o.status.success(),
            "--ring-stripes {stripes} was accepted:\n{log}"
        );
        assert!(
            log.contains(&format!("--ring-stripes {stripes}")) && log.contains("between 1 and 16"),
            "{log}"
        );
    }

    // A worker given its own, different configuration; then a rank collision.
    let port = free_port();
    let c = coord(
        &args(&[
            "--workers",
            "2",
            "--data",
            "synth",
            "--store",
            "store",
            "--set",
            "optim.batch_size=1",
            "--heartbeat-timeout",
            "3",
            // Every loss is fatal (the default goes on with the survivors: see
            // a_worker_killed_mid_step_...).
            "--min-workers",
            "2",
        ]),
        port,
        dir.path(),
    );
    std::fs::write(
        dir.path().join("other.toml"),
        "[optim]\nlearning_rate = 0.5\n",
    )
    .unwrap();
    let o = finish(
        worker(
            &["--data", "synth", "--config", "other.toml"],
            port,
            dir.path(),
        ),
        "worker",
        LIMIT,
    );
    assert!(!o.status.success());
    let log = text(&o);
    assert!(log.contains("differs from the run's"), "{log}");

    let first = worker(&["--data", "synth", "--rank", "1"], port, dir.path());
    std::thread::sleep(Duration::from_millis(1500));
    let o = finish(
        worker(&["--data", "synth", "--rank", "1"], port, dir.path()),
        "worker",
        LIMIT,
    );
    assert!(!o.status.success());
    let log = text(&o);
    assert!(log.contains("rank 1 is already taken"), "{log}");

    // A worker that dies while waiting for the others frees its rank: a new one takes it,
    // the world completes and training starts.
    let mut first = first;
    first.kill().unwrap();
    let _ = first.wait();
    std::thread::sleep(Duration::from_millis(500));
    let mut w1 = worker(&["--data", "synth", "--rank", "1"], port, dir.path());
    let mut w0 = worker(&["--data", "synth", "--rank", "0"], port, dir.path());
    // Kill rank 0 once training is under way (step 2 ends the first epoch and is
    // checkpointed): the coordinator notices the silence and, with --min-workers 2, fails
    // the run naming the worker; the survivor is told and exits with an error too.
    let started = Instant::now();
    let mut c = c;
    while !dir
        .path()
        .join("store/runs/run-0/checkpoints/0000000002")
        .exists()
    {
        let exited = [c.try_wait(), w0.try_wait(), w1.try_wait()];
        if started.elapsed() > LIMIT || exited.iter().any(|e| matches!(e, Ok(Some(_)))) {
            let _ = (c.kill(), w0.kill(), w1.kill());
            let logs: Vec<String> = [c, w0, w1]
                .into_iter()
                .map(|p| text(&p.wait_with_output().unwrap()))
                .collect();
            panic!("no first checkpoint:\n{}", logs.join("\n----\n"));
        }
        std::thread::sleep(Duration::from_millis(100));
    }
    w0.kill().unwrap();
    let _ = w0.wait();
    let o = finish(c, "coordinator", LIMIT);
    assert!(!o.status.success());
    let log = text(&o);
    // Whichever notices first: the coordinator's watchdog (silence), or the survivor whose
    // ring stream to rank 0 broke (it reports through Abort). Both name rank 0.
    assert!(
        log.contains("rank 0")
            && (log.contains("sent no heartbeat") || log.contains("sending to rank 0")),
        "{log}"
    );
    let o = finish(w1, "surviving worker", LIMIT);
    assert!(!o.status.success(), "{}", text(&o));
}

#[test]
fn one_step_on_ndarray() {
    one_step_on("ndarray");
}

/// burn's wgpu backend segfaults in the first compute pipeline of Debian 12's lavapipe
/// (../shared/STACK.md), so this cannot pass on CI's machines; it is a known failure, kept
/// visible. Run it where a Vulkan GPU exists:
/// `cargo test -p scipad --features wgpu --test distributed -- --ignored one_step_on_wgpu`.
#[test]
#[ignore = "known failure: burn-wgpu crashes in Debian 12's lavapipe; needs a Vulkan GPU and --features wgpu"]
fn one_step_on_wgpu() {
    one_step_on("wgpu");
}

/// A coordinator on `port` for two workers, one step of batch 1.
fn coord_two_one_step(port: u16, dir: &Path) -> Child {
    coord(
        &args(&[
            "--workers",
            "2",
            "--data",
            "synth",
            "--store",
            "store",
            "--max-steps",
            "1",
            "--set",
            "optim.batch_size=1",
        ]),
        port,
        dir,
    )
}

/// A coordinator and two workers on `backend` through one step.
fn one_step_on(backend: &str) {
    let dir = tempfile::tempdir().unwrap();
    synth(dir.path(), 6);
    let port = free_port();
    let c = coord_two_one_step(port, dir.path());
    let flags = ["--data", "synth", "--backend", backend];
    let ws = [
        worker(&flags, port, dir.path()),
        worker(&flags, port, dir.path()),
    ];
    for w in ws {
        let o = finish(w, "worker", LIMIT);
        assert!(o.status.success(), "{}", text(&o));
    }
    let o = finish(c, "coordinator", LIMIT);
    assert!(o.status.success(), "{}", text(&o));
}

/// Runs a coordinator and two workers (`workers[r]`: extra flags of worker r) to the end;
/// returns the coordinator's log and the workers' logs.
fn run_two(dir: &Path, extra: &[&str], workers: [&[&str]; 2]) -> (String, Vec<String>) {
    let port = free_port();
    let mut a = args(&[
        "--workers",
        "2",
        "--data",
        "synth",
        "--store",
        "store",
        "--set",
        "optim.batch_size=1",
        "--set",
        "optim.epochs=2",
        "--set",
        "run.keep_last=10",
    ]);
    a.extend_from_slice(extra);
    let c = coord(&a, port, dir);
    let ws: Vec<Child> = workers
        .iter()
        .map(|own| {
            let mut a = vec!["--data", "synth", "--store", "store"];
            a.extend_from_slice(own);
            worker(&a, port, dir)
        })
        .collect();
    let mut logs = Vec::new();
    for w in ws {
        let o = finish(w, "worker", LIMIT);
        assert!(o.status.success(), "worker:\n{}", text(&o));
        logs.push(text(&o));
    }
    let o = finish(c, "coordinator", LIMIT);
    assert!(o.status.success(), "coordinator:\n{}", text(&o));
    (text(&o), logs)
}

/// Also the decode workers' check in a data-parallel run: the uninterrupted reference run
/// loads its batches through decoders (rank by rank: 1 and 2 decoder processes), the other
/// in-process, and both must end on the same bits.
#[test]
fn a_resumed_distributed_run_continues_the_leases_and_ends_on_the_same_weights() {
    let dir = tempfile::tempdir().unwrap();
    // 6 snippets, 2 workers × batch 1: 3 steps per epoch, 6 in all.
    synth(dir.path(), 8);
    let in_process: [&[&str]; 2] = [&["--decoders", "0"], &["--decoders", "0"]];
    run_two(
        dir.path(),
        &["--set", "run.name=part", "--max-steps", "4"],
        in_process,
    );
    // As if the checkpoint came from a build without the ledger: the resumed coordinator
    // says its report starts at the checkpoint (the crash test reads a ledger back).
    let ledger = dir.path().join("store/runs/part/ledger.json");
    assert!(ledger.is_file(), "no ledger.json after the first part");
    std::fs::remove_file(&ledger).unwrap();
    let (log, _) = run_two(
        dir.path(),
        &["--set", "run.name=part", "--resume"],
        in_process,
    );
    assert!(log.contains("resuming"), "{log}");
    assert!(
        log.contains(
            "ledger.json does not exist: this coordinator's ledger and report start after step 4"
        ),
        "{log}"
    );
    let report = run_report(dir.path(), "part");
    assert_eq!(report["resumed_from"], 4);
    assert_eq!(report["ledger_since"], 4);
    assert_eq!(report["committed_steps"], 6);
    // This coordinator served steps 5 and 6: the last two batches of epoch 1.
    assert_eq!(report["steps"].as_array().unwrap().len(), 2);
    assert_eq!(report["ledger"][1].as_array().unwrap().len(), 4);
    let (_, logs) = run_two(
        dir.path(),
        &["--set", "run.name=full"],
        [&["--decoders", "1"], &["--decoders", "2"]],
    );
    for (log, k) in logs.iter().zip([1, 2]) {
        assert!(
            log.contains(&format!("{k} decoder process(es)")),
            "a worker did not use its decoders:\n{log}"
        );
    }
    assert!(
        same_bits(dir.path(), "part", "full", 6),
        "the resumed run's weights (in-process loading) differ from the uninterrupted run's \
         (decode workers)"
    );
}

/// The seed that picks a fault: `SCIPAD_FAULT_SEED`, else the clock (logged, so a failure
/// can be replayed).
fn fault_seed() -> u64 {
    std::env::var("SCIPAD_FAULT_SEED")
        .ok()
        .and_then(|s| s.parse().ok())
        .unwrap_or_else(|| {
            std::time::SystemTime::now()
                .duration_since(std::time::UNIX_EPOCH)
                .unwrap()
                .as_nanos() as u64
        })
}

/// Three workers with fixed ranks; `fault`: (rank, `SCIPAD_FAULT_KILL` value) for one.
/// Rank 1 loads through a decode worker (shared memory), the others in-process, so a fault
/// hits a worker with decoders or a survivor whose decoders take a lost rank's leases.
/// Returns each worker's output and the coordinator's.
fn run_three(dir: &Path, name: &str, fault: Option<(usize, &str)>) -> (Vec<Output>, Output) {
    run_three_with(dir, name, &[], fault)
}

/// [`run_three`] with `extra` coordinator flags.
fn run_three_with(
    dir: &Path,
    name: &str,
    extra: &[&str],
    fault: Option<(usize, &str)>,
) -> (Vec<Output>, Output) {
    let (ws, c) = start_three_with(dir, name, free_port(), extra, &|rank, a, cmd| {
        if rank == 1 {
            a.extend(["--decoders".to_string(), "1".to_string()]);
        }
        if let Some((_, kill)) = fault.filter(|(k, _)| *k == rank) {
            cmd.env(scipad_dist::fault::FAULT_KILL_ENV, kill);
        }
    });
    let outs: Vec<Output> = ws.into_iter().map(|w| finish(w, "worker", LIMIT)).collect();
    (outs, finish(c, "coordinator", LIMIT))
}

/// What a test changes in one worker's command: (rank, arguments, command with its env).
type Customize<'a> = &'a dyn Fn(usize, &mut Vec<String>, &mut Command);

/// The processes of [`run_three`], started (the coordinator on `port`); `customize` edits
/// each worker's arguments (`--coord 127.0.0.1:PORT` first) and environment.
/// The coordinator of the three-worker runs: 12 snippets, batch 1, 8 steps, SGD on running
/// BatchNorm statistics, every step checkpointed; `extra` appended.
fn coord_three(dir: &Path, name: &str, port: u16, extra: &[&str]) -> Child {
    let name_set = format!("run.name=\"{name}\"");
    let mut a = args(&[
        "--workers",
        "3",
        "--heartbeat-timeout",
        "2",
        "--data",
        "synth",
        "--store",
        "store",
        "--set",
        "optim.batch_size=1",
        "--set",
        "optim.epochs=2",
        "--set",
        "optim.optimizer=\"sgd\"",
        "--set",
        "optim.learning_rate=0.05",
        "--set",
        "model.batch_norm=\"running\"",
        "--set",
        "data.augment=false",
        "--set",
        "loss.automask=false",
        "--set",
        "loss.avg_reprojection=true",
        "--set",
        "run.checksum_every=1",
        "--set",
        "run.checkpoint_every=1",
        "--set",
        "run.keep_last=10",
        "--set",
        name_set.as_str(),
    ]);
    a.extend_from_slice(extra);
    coord(&a, port, dir)
}

fn start_three(dir: &Path, name: &str, port: u16, customize: Customize) -> (Vec<Child>, Child) {
    start_three_with(dir, name, port, &[], customize)
}

/// [`start_three`] with `extra` coordinator flags.
fn start_three_with(
    dir: &Path,
    name: &str,
    port: u16,
    extra: &[&str],
    customize: Customize,
) -> (Vec<Child>, Child) {
    let c = coord_three(dir, name, port, extra);
    let ws: Vec<Child> = (0..3)
        .map(|rank| worker_three(dir, port, Some(rank), customize))
        .collect();
    (ws, c)
}

/// A worker of [`start_three`]'s runs: `rank` fixed, or (`None`) assigned by the
/// coordinator; `customize` sees `usize::MAX` for the latter.
fn worker_three(dir: &Path, port: u16, rank: Option<usize>, customize: Customize) -> Child {
    let mut a: Vec<String> = [
        "--coord",
        &format!("127.0.0.1:{port}"),
        "--no-progress",
        "--insecure",
        "--data",
        "synth",
        "--store",
        "store",
    ]
    .map(String::from)
    .to_vec();
    if let Some(r) = rank {
        a.extend(["--rank".to_string(), r.to_string()]);
    }
    let mut cmd = Command::new(env!("CARGO_BIN_EXE_scipad-worker"));
    cmd.current_dir(dir)
        .env("RUST_LOG", "info")
        .env_remove("RANK")
        .env_remove("WORLD_SIZE")
        .env_remove(scipad_dist::fault::FAULT_KILL_ENV)
        .env_remove(scipad_dist::fault::FAULT_STOP_ENV)
        .env_remove(scipad_dist::fault::FAULT_HOLD_ENV)
        .stdout(Stdio::piped())
        .stderr(Stdio::piped());
    customize(rank.unwrap_or(usize::MAX), &mut a, &mut cmd);
    cmd.args(&a).spawn().expect("worker starts")
}

/// A coordinator's stderr, read as it comes (its stdout stays for `finish`).
struct CoordinatorLog(std::sync::Arc<std::sync::Mutex<String>>);

impl CoordinatorLog {
    fn follow(c: &mut Child) -> Self {
        use std::io::BufRead;
        let log = std::sync::Arc::new(std::sync::Mutex::new(String::new()));
        let stderr = c.stderr.take().unwrap();
        let l = log.clone();
        std::thread::spawn(move || {
            for line in std::io::BufReader::new(stderr).lines() {
                let mut l = l.lock().unwrap();
                l.push_str(&line.unwrap_or_default());
                l.push('\n');
            }
        });
        CoordinatorLog(log)
    }

    fn text(&self) -> String {
        self.0.lock().unwrap().clone()
    }

    fn wait_for(&self, needle: &str) {
        let started = Instant::now();
        while !self.text().contains(needle) {
            assert!(
                started.elapsed() < LIMIT,
                "no {needle:?} in the coordinator's log:\n{}",
                self.text()
            );
            std::thread::sleep(Duration::from_millis(50));
        }
    }
}

/// Waits until run `name` has committed (and checkpointed) `step`.
fn wait_for_checkpoint(dir: &Path, name: &str, step: u64) {
    let manifest = dir.join(format!(
        "store/runs/{name}/checkpoints/{step:010}/manifest.json"
    ));
    let started = Instant::now();
    while !manifest.exists() {
        assert!(started.elapsed() < LIMIT, "no checkpoint {step} of {name}");
        std::thread::sleep(Duration::from_millis(20));
    }
}

/// A run's `coordinator.json`.
fn run_report(dir: &Path, name: &str) -> serde_json::Value {
    let p = dir.join(format!("store/runs/{name}/coordinator.json"));
    let bytes = std::fs::read(&p).unwrap_or_else(|e| panic!("{}: {e}", p.display()));
    serde_json::from_slice(&bytes).unwrap()
}

/// The uninterrupted three-worker run `ref` (`extra` coordinator flags) a fault test compares
/// with; its report.
fn reference_run(dir: &Path, extra: &[&str]) -> serde_json::Value {
    let (refs, rc) = run_three_with(dir, "ref", extra, None);
    for o in refs.iter().chain([&rc]) {
        assert!(o.status.success(), "reference run:\n{}", text(o));
    }
    run_report(dir, "ref")
}

/// Whether runs `a` and `b` hold bit-identical parameters after `step`.
fn same_bits(dir: &Path, a: &str, b: &str, step: u64) -> bool {
    let store = dir.join("store");
    let (x, y) = (parameters(&store, a, step), parameters(&store, b, step));
    x.len() == y.len() && x.iter().zip(&y).all(|(p, q)| p.to_bits() == q.to_bits())
}

/// How many times a run's world was re-formed, from its report's generations (the reforms
/// recorded must agree).
fn generations(report: &serde_json::Value) -> u64 {
    let n = report["generation"].as_u64().unwrap() - report["first_generation"].as_u64().unwrap();
    assert_eq!(
        report["reforms"].as_array().unwrap().len() as u64,
        n,
        "{report}"
    );
    n
}

/// Every snippet exactly once in each epoch of a run's ledger (12 snippets).
fn assert_exactly_once(report: &serde_json::Value) {
    for (epoch, used) in report["ledger"].as_array().unwrap().iter().enumerate() {
        let mut used: Vec<u64> = used
            .as_array()
            .unwrap()
            .iter()
            .map(|v| v.as_u64().unwrap())
            .collect();
        used.sort();
        assert_eq!(used, (0..12).collect::<Vec<_>>(), "epoch {epoch}");
    }
}

/// A hang, not a crash: a worker SIGSTOPs itself in step 3. The coordinator declares it lost
/// within the heartbeat timeout, the survivors go on; woken (SIGCONT) after the re-form, the
/// worker finds itself fenced out, exits with an error saying so, and cannot end the run.
#[test]
fn a_stopped_worker_is_declared_lost_and_fenced_out_when_it_wakes() {
    let dir = tempfile::tempdir().unwrap();
    synth(dir.path(), 14);
    let (mut ws, mut c) = start_three(dir.path(), "hang", free_port(), &|rank, _, cmd| {
        if rank == 1 {
            cmd.env(scipad_dist::fault::FAULT_STOP_ENV, "step:3");
        }
    });
    let log = CoordinatorLog::follow(&mut c);
    log.wait_for("world re-formed");
    let stopped = ws.remove(1);
    // SAFETY: a signal to our own child.
    assert_eq!(unsafe { libc::kill(stopped.id() as i32, libc::SIGCONT) }, 0);
    let woken = finish(stopped, "the woken worker", LIMIT);
    let outs: Vec<Output> = ws.into_iter().map(|w| finish(w, "worker", LIMIT)).collect();
    let oc = finish(c, "coordinator", LIMIT);
    let log = log.text();
    assert!(
        !woken.status.success(),
        "the woken worker:\n{}",
        text(&woken)
    );
    assert!(
        text(&woken).contains("fault injection: SIGSTOP") && text(&woken).contains("fenced out"),
        "the woken worker:\n{}",
        text(&woken)
    );
    for o in &outs {
        assert!(o.status.success(), "survivor:\n{}", text(o));
    }
    assert!(oc.status.success(), "coordinator:\n{}{log}", text(&oc));
    assert!(
        log.contains("worker rank 1 of generation 1") && log.contains("sent no heartbeat for 2 s"),
        "{log}"
    );
    let report = run_report(dir.path(), "hang");
    assert_eq!(report["committed_steps"], 8, "{report}");
    assert_eq!(generations(&report), 1, "{report}");
    assert_eq!(report["reforms"][0]["committed_step"], 2, "{report}");
    assert_exactly_once(&report);
}

#[test]
fn a_worker_killed_mid_step_leaves_the_run_to_the_survivors_losing_no_snippet() {
    use std::os::unix::process::ExitStatusExt;
    let seed = fault_seed();
    let point = ["step", "allreduce", "applied", "upload"][(seed / 3 % 4) as usize];
    // 12 snippets, 3 workers × batch 1: 4 steps per epoch, 8 in all; the kill is in 2..=7
    // (2..=6 for an upload, so that two steps follow it). Rank 0 writes the checkpoints.
    let (rank, step) = if point == "upload" {
        (0, 2 + seed / 12 % 5)
    } else {
        ((seed % 3) as usize, 2 + seed / 12 % 6)
    };
    // The first step the re-formed world computes: the one in flight, or after an upload
    // (which follows the commit) the next.
    let void = if point == "upload" { step + 1 } else { step };
    eprintln!(
        "fault seed {seed}: SIGKILL rank {rank} at {point} of step {step} \
         (replay: SCIPAD_FAULT_SEED={seed})"
    );
    let dir = tempfile::tempdir().unwrap();
    synth(dir.path(), 14);
    let kill = format!("{point}:{step}");
    let (outs, oc) = run_three(dir.path(), "elastic", Some((rank, &kill)));
    for (r, o) in outs.iter().enumerate() {
        if r == rank {
            assert_eq!(
                o.status.signal(),
                Some(9),
                "rank {r} was to be killed:\n{}",
                text(o)
            );
            assert!(text(o).contains("fault injection: SIGKILL"), "{}", text(o));
        } else {
            assert!(o.status.success(), "survivor rank {r}:\n{}", text(o));
            assert!(
                text(o).contains("rejoined the re-formed world"),
                "{}",
                text(o)
            );
        }
    }
    assert!(oc.status.success(), "coordinator:\n{}", text(&oc));
    assert!(
        text(&outs[1]).contains("1 decoder process(es)"),
        "rank 1 did not load through a decode worker:\n{}",
        text(&outs[1])
    );
    let (report, reference) = (
        run_report(dir.path(), "elastic"),
        reference_run(dir.path(), &[]),
    );
    assert_eq!(report["committed_steps"], 8, "{report}");
    assert_eq!(generations(&report), 1, "{report}");
    let reform = &report["reforms"][0];
    assert_eq!(reform["committed_step"], void - 1, "{reform}");
    assert_eq!(reform["workers"], 2, "{reform}");
    let mut data_ranks: Vec<u64> = reform["data_ranks"]
        .as_array()
        .unwrap()
        .iter()
        .flat_map(|d| d.as_array().unwrap().iter().map(|v| v.as_u64().unwrap()))
        .collect();
    data_ranks.sort();
    assert_eq!(
        data_ranks,
        [0, 1, 2],
        "every data rank still computed: {reform}"
    );
    // Every snippet exactly once per epoch, in the reference run's order.
    assert_eq!(report["ledger"], reference["ledger"]);
    assert_exactly_once(&report);
    // Before the loss, the same bits as the reference; after, the same steps summed in
    // another order: a float32 rounding apart, far less than one step moves the weights.
    let (steps, ref_steps) = (
        report["steps"].as_array().unwrap(),
        reference["steps"].as_array().unwrap(),
    );
    for (a, b) in steps.iter().zip(ref_steps).take(void as usize - 1) {
        assert_eq!(a["loss"], b["loss"], "step {} before the fault", a["step"]);
    }
    // The void step, done again from the rolled-back state, sees the same weights and
    // batches: its loss is the reference's but for the order of the mean's terms. A replica
    // that kept a half-applied update would be a whole step off.
    let loss = |s: &serde_json::Value| s["loss"].as_f64().unwrap();
    for (a, b) in steps.iter().zip(ref_steps).skip(void as usize - 1) {
        eprintln!(
            "step {}: loss {} vs reference {} (relative difference {:e})",
            a["step"],
            loss(a),
            loss(b),
            (loss(a) - loss(b)).abs() / loss(b)
        );
    }
    let (redone, was) = (&steps[void as usize - 1], &ref_steps[void as usize - 1]);
    assert!(
        (loss(redone) - loss(was)).abs() <= 1e-6 * loss(was),
        "step {void} after the re-form: loss {} vs {}",
        loss(redone),
        loss(was)
    );
    // The first update after the fault: the same gradients summed in another order, a
    // float32 rounding apart. A lost or doubled data rank would be a third of a step off.
    let store = dir.path().join("store");
    if point == "upload" {
        // The interrupted checkpoint has no manifest: no reader takes it.
        let dir = store.join(format!("runs/elastic/checkpoints/{step:010}"));
        assert!(!dir.join("manifest.json").exists(), "{}", dir.display());
    }
    let after = void + 1;
    let want = parameters(&store, "ref", after);
    let moved = norm_diff(&want, &parameters(&store, "ref", after - 1));
    let differ = norm_diff(&parameters(&store, "elastic", after), &want);
    let last = norm_diff(
        &parameters(&store, "elastic", 8),
        &parameters(&store, "ref", 8),
    );
    // Later steps amplify the rounding (this tiny network at lr 0.05 is chaotic around
    // step 7: up to a fifth of a step at the end, measured in session 7), so only the
    // first update after the fault is held to a tight bound.
    eprintln!(
        "step {after}: |one step| = {moved:e}, |elastic - reference| = {differ:e}; \
         after step 8: {last:e}"
    );
    assert!(moved > 1e-4, "SGD barely moved the weights ({moved:e})");
    assert!(
        differ < 1e-2 * moved,
        "step {after}: the elastic run differs by {differ:e}, one step moves {moved:e}"
    );
}

/// A ring connection reset in the middle of an all-reduce (through a proxy in front of rank
/// 1's collective service): nobody is lost, so the world re-forms with the same three
/// workers and the same data ranks, the void step is redone from the rolled-back state, and
/// the run ends on exactly the uninterrupted run's weights.
#[test]
fn a_ring_connection_reset_mid_all_reduce_reforms_the_same_world_and_ends_on_the_same_bits() {
    let dir = tempfile::tempdir().unwrap();
    synth(dir.path(), 14);
    let listen = free_port();
    let ring = FaultProxy::start(format!("127.0.0.1:{listen}"));
    let via = ring.address();
    let (ws, c) = start_three(dir.path(), "reset", free_port(), &|rank, a, _| {
        if rank == 1 {
            a.extend(["--listen".into(), format!("127.0.0.1:{listen}")]);
            a.extend(["--advertise".into(), via.clone()]);
        }
    });
    wait_for_checkpoint(dir.path(), "reset", 2);
    // Hold rank 0 → rank 1 traffic until step 3's all-reduce is stuck in the proxy, then
    // break the connection under it.
    ring.hold();
    let started = Instant::now();
    while ring.held() == 0 {
        assert!(started.elapsed() < LIMIT, "no all-reduce traffic held");
        std::thread::sleep(Duration::from_millis(10));
    }
    ring.reset();
    ring.heal();
    let outs: Vec<Output> = ws.into_iter().map(|w| finish(w, "worker", LIMIT)).collect();
    let oc = finish(c, "coordinator", LIMIT);
    for o in outs.iter().chain([&oc]) {
        assert!(o.status.success(), "{}", text(o));
    }
    let (report, reference) = (
        run_report(dir.path(), "reset"),
        reference_run(dir.path(), &[]),
    );
    assert!(generations(&report) >= 1, "{report}");
    let reform = &report["reforms"][0];
    assert_eq!(reform["workers"], 3, "{reform}");
    assert_eq!(
        reform["data_ranks"],
        serde_json::json!([[0], [1], [2]]),
        "{reform}"
    );
    assert!(
        reform["lost"][0]
            .as_str()
            .unwrap()
            .contains("failed all-reduce"),
        "{reform}"
    );
    assert_eq!(report["ledger"], reference["ledger"]);
    assert_exactly_once(&report);
    assert!(
        same_bits(dir.path(), "reset", "ref", 8),
        "the re-formed run's weights differ from the uninterrupted run's"
    );
}

/// A slow, lossy network (a proxy on rank 1's ring link and on rank 2's coordinator link:
/// 20 ms latency each way, 5 % of reads retransmitted 200 ms late, holding back everything
/// behind them, every write split at a random point) slows the run but changes nothing: no
/// re-form, the same ledger and the same bits as on loopback. The impairment's draws come
/// from the logged seed.
#[test]
fn a_slow_lossy_network_changes_nothing_but_the_time() {
    let seed = fault_seed();
    eprintln!("impairment seed {seed} (replay: SCIPAD_FAULT_SEED={seed})");
    let dir = tempfile::tempdir().unwrap();
    synth(dir.path(), 14);
    let (listen, port) = (free_port(), free_port());
    let ring = FaultProxy::start(format!("127.0.0.1:{listen}"));
    let link = FaultProxy::start(format!("127.0.0.1:{port}"));
    for (i, proxy) in [&ring, &link].into_iter().enumerate() {
        proxy.impair(Impairment {
            latency: Duration::from_millis(20),
            loss: 0.05,
            retransmit: Duration::from_millis(200),
            seed: seed.wrapping_add(i as u64),
        });
    }
    let (ring_via, link_via) = (ring.address(), link.address());
    let (ws, c) = start_three(dir.path(), "lossy", port, &|rank, a, _| {
        if rank == 1 {
            a.extend(["--listen".into(), format!("127.0.0.1:{listen}")]);
            a.extend(["--advertise".into(), ring_via.clone()]);
        }
        if rank == 2 {
            a[1] = link_via.clone();
        }
    });
    let outs: Vec<Output> = ws.into_iter().map(|w| finish(w, "worker", LIMIT)).collect();
    let oc = finish(c, "coordinator", LIMIT);
    for o in outs.iter().chain([&oc]) {
        assert!(o.status.success(), "seed {seed}:\n{}", text(o));
    }
    for (name, proxy) in [("ring", &ring), ("coordinator", &link)] {
        let (chunks, lost) = proxy.tally();
        eprintln!("{name} link: {chunks} reads forwarded, {lost} retransmitted late");
        assert!(
            lost > 0,
            "the {name} link lost nothing in {chunks} reads (seed {seed})"
        );
    }
    let (report, reference) = (
        run_report(dir.path(), "lossy"),
        reference_run(dir.path(), &[]),
    );
    assert_eq!(generations(&report), 0, "seed {seed}: {report}");
    assert_eq!(report["ledger"], reference["ledger"]);
    assert!(
        same_bits(dir.path(), "lossy", "ref", 8),
        "seed {seed}: the run over the lossy links ended on other weights than the reference"
    );
}

/// A worker cut off from the coordinator (a partition through a proxy: heartbeats and its
/// commit stop arriving, its ring links still work): declared lost after the heartbeat
/// timeout, the other two go on; when the partition heals, its held calls are refused and
/// it exits fenced out, without ending the run.
#[test]
fn a_worker_partitioned_from_the_coordinator_is_fenced_out_and_the_run_goes_on() {
    let dir = tempfile::tempdir().unwrap();
    synth(dir.path(), 14);
    let port = free_port();
    let link = FaultProxy::start(format!("127.0.0.1:{port}"));
    let via = link.address();
    let (mut ws, mut c) = start_three(dir.path(), "partition", port, &|rank, a, _| {
        if rank == 2 {
            a[1] = via.clone();
        }
    });
    let log = CoordinatorLog::follow(&mut c);
    wait_for_checkpoint(dir.path(), "partition", 2);
    link.hold();
    log.wait_for("world re-formed");
    link.heal();
    let cut = finish(ws.remove(2), "the partitioned worker", LIMIT);
    let outs: Vec<Output> = ws.into_iter().map(|w| finish(w, "worker", LIMIT)).collect();
    let oc = finish(c, "coordinator", LIMIT);
    assert!(!cut.status.success(), "{}", text(&cut));
    assert!(text(&cut).contains("fenced out"), "{}", text(&cut));
    for o in outs.iter().chain([&oc]) {
        assert!(o.status.success(), "{}{}", text(o), log.text());
    }
    let report = run_report(dir.path(), "partition");
    assert_eq!(report["committed_steps"], 8, "{report}");
    assert_eq!(report["reforms"][0]["workers"], 2, "{report}");
    assert!(
        report["reforms"][0]["lost"][0]
            .as_str()
            .unwrap()
            .contains("worker rank 2 of generation 1"),
        "{report}"
    );
    assert_exactly_once(&report);
}

/// SIGKILL the coordinator mid-run and start it again with `--resume` on the same address:
/// the workers notice, reconnect with back-off and join its run, which goes on from the
/// last checkpoint; a new incarnation's generations fence out anything of the old one, and
/// the run ends on exactly the uninterrupted run's weights.
#[test]
fn a_killed_coordinator_restarted_with_resume_is_rejoined_and_the_run_ends_on_the_same_bits() {
    let dir = tempfile::tempdir().unwrap();
    synth(dir.path(), 14);
    let port = free_port();
    let (ws, mut c) = start_three(dir.path(), "crash", port, &|_, _, _| {});
    wait_for_checkpoint(dir.path(), "crash", 3);
    c.kill().unwrap();
    let _ = c.wait();
    let c = coord_three(dir.path(), "crash", port, &["--resume"]);
    let outs: Vec<Output> = ws.into_iter().map(|w| finish(w, "worker", LIMIT)).collect();
    let oc = finish(c, "restarted coordinator", LIMIT);
    for o in &outs {
        assert!(o.status.success(), "worker:\n{}", text(o));
        assert!(
            text(o).contains("the coordinator is gone; reconnecting"),
            "{}",
            text(o)
        );
    }
    assert!(oc.status.success(), "restarted coordinator:\n{}", text(&oc));
    assert!(
        text(&oc).contains("the earlier steps' ledger read back"),
        "{}",
        text(&oc)
    );
    let report = run_report(dir.path(), "crash");
    let resumed = report["resumed_from"].as_u64().unwrap();
    assert!((3..8).contains(&resumed), "{report}");
    assert_eq!(report["committed_steps"], 8, "{report}");
    // The killed coordinator's steps up to the checkpoint came back from the store's
    // ledger.json, the restarted one's were appended: the whole run, each snippet once per
    // epoch, and a step record for every step.
    assert_eq!(report["ledger_since"], 0, "{report}");
    assert_exactly_once(&report);
    let steps: Vec<u64> = report["steps"]
        .as_array()
        .unwrap()
        .iter()
        .map(|r| r["step"].as_u64().unwrap())
        .collect();
    assert_eq!(steps, (1..=8).collect::<Vec<_>>(), "{report}");
    reference_run(dir.path(), &[]);
    assert!(
        same_bits(dir.path(), "crash", "ref", 8),
        "the run across a coordinator restart ends on other weights than the uninterrupted one"
    );
}

/// Growing back (rule 4 of docs/FAULT_TOLERANCE.md): rank 2 is SIGKILLed in step 2 and the
/// survivors go on with its data rank and are held at step 3 (heartbeats go on). A
/// replacement started then waits to join; released, the survivors commit checkpoint step 3,
/// which grows the world: they void step 4 and roll back, the replacement loads step 3's
/// checkpoint and takes data rank 2 back. The
/// run ends with three workers, every snippet once per epoch in the reference's order, and
/// the replacement computed its data rank's steps from there.
#[test]
fn a_replacement_worker_grows_the_world_back_at_the_next_checkpoint() {
    use std::os::unix::process::ExitStatusExt;
    let dir = tempfile::tempdir().unwrap();
    synth(dir.path(), 14);
    // 4 epochs of 4 steps: steps after the grow in three epochs.
    let long = ["--set", "optim.epochs=4"];
    let port = free_port();
    let go = dir.path().join("go");
    let hold = format!("step:3:{}", go.display());
    let (mut ws, mut c) = start_three_with(dir.path(), "grow", port, &long, &|rank, _, cmd| {
        if rank == 2 {
            cmd.env(scipad_dist::fault::FAULT_KILL_ENV, "step:2");
        } else {
            cmd.env(scipad_dist::fault::FAULT_HOLD_ENV, &hold);
        }
    });
    let log = CoordinatorLog::follow(&mut c);
    let survivors: Vec<CoordinatorLog> = ws[..2].iter_mut().map(CoordinatorLog::follow).collect();
    log.wait_for("world re-formed");
    for s in &survivors {
        s.wait_for("holding at step of step 3");
    }
    let replacement = worker_three(dir.path(), port, None, &|_, _, _| {});
    log.wait_for("a replacement worker waits to join");
    std::fs::write(&go, b"").unwrap();
    let joined = finish(replacement, "the replacement worker", LIMIT);
    let outs: Vec<Output> = ws.into_iter().map(|w| finish(w, "worker", LIMIT)).collect();
    let oc = finish(c, "coordinator", LIMIT);
    assert_eq!(outs[2].status.signal(), Some(9), "{}", text(&outs[2]));
    for o in &outs[..2] {
        assert!(o.status.success(), "survivor:\n{}", text(o));
    }
    assert!(joined.status.success(), "replacement:\n{}", text(&joined));
    assert!(
        text(&joined).contains("resuming from the coordinator's checkpoint"),
        "{}",
        text(&joined)
    );
    assert!(oc.status.success(), "coordinator:\n{}", text(&oc));
    let report = run_report(dir.path(), "grow");
    assert_eq!(report["committed_steps"], 16, "{report}");
    assert_eq!(generations(&report), 2, "{report}");
    let (shrink, grow) = (&report["reforms"][0], &report["reforms"][1]);
    assert_eq!(shrink["committed_step"], 1, "{shrink}");
    assert_eq!(shrink["workers"], 2, "{shrink}");
    assert_eq!(grow["committed_step"], 3, "{grow}");
    assert_eq!(grow["workers"], 3, "{grow}");
    assert_eq!(grow["joined"].as_array().unwrap().len(), 1, "{grow}");
    assert_eq!(
        grow["data_ranks"],
        serde_json::json!([[0], [1], [2]]),
        "{grow}"
    );
    assert_exactly_once(&report);
    // The replacement trained from step 4 on (the grow's committed step + 1), with data
    // rank 2.
    let coord_log = log.text();
    assert!(
        coord_log.contains("replacement worker joined"),
        "{coord_log}"
    );
    let reference = reference_run(dir.path(), &long);
    assert_eq!(report["ledger"], reference["ledger"]);
    // Before the loss the same bits; after it the same steps summed in another order until
    // the grow, then the reference's own order again: a float32 rounding apart.
    let (steps, ref_steps) = (
        report["steps"].as_array().unwrap(),
        reference["steps"].as_array().unwrap(),
    );
    assert_eq!(steps[0]["loss"], ref_steps[0]["loss"]);
    let loss = |s: &serde_json::Value| s["loss"].as_f64().unwrap();
    for (a, b) in steps.iter().zip(ref_steps) {
        eprintln!(
            "step {}: loss {} vs reference {}",
            a["step"],
            loss(a),
            loss(b)
        );
    }
    // Step 4, redone by three workers from the rolled-back state: the reference's loss but
    // for the rounding of the shrunk steps 2 and 3.
    assert!(
        (loss(&steps[3]) - loss(&ref_steps[3])).abs() <= 1e-4 * loss(&ref_steps[3]),
        "step 4 after the grow: loss {} vs {}",
        loss(&steps[3]),
        loss(&ref_steps[3])
    );
}

/// A standby: a worker that joins while the world is whole (a restarted pod asking before
/// its predecessor's loss is declared, or a spare) waits. Rank 2 is held in step 2 until
/// the standby queues, then SIGKILLed; the survivors shrink, commit step 2, and that
/// checkpoint step lets the standby in with data rank 2. The run ends with three workers
/// and the reference's ledger, every snippet once per epoch.
#[test]
fn a_standby_worker_takes_over_the_first_loss() {
    use std::os::unix::process::ExitStatusExt;
    let dir = tempfile::tempdir().unwrap();
    synth(dir.path(), 14);
    let port = free_port();
    let go = dir.path().join("go");
    let hold = format!("step:2:{}", go.display());
    let (mut ws, mut c) = start_three(dir.path(), "standby", port, &|rank, _, cmd| {
        if rank == 2 {
            cmd.env(scipad_dist::fault::FAULT_HOLD_ENV, &hold);
            cmd.env(scipad_dist::fault::FAULT_KILL_ENV, "step:2");
        }
    });
    let log = CoordinatorLog::follow(&mut c);
    let doomed = CoordinatorLog::follow(&mut ws[2]);
    doomed.wait_for("holding at step of step 2");
    let standby = worker_three(dir.path(), port, None, &|_, _, _| {});
    log.wait_for("a standby worker waits for a loss");
    std::fs::write(&go, b"").unwrap();
    let joined = finish(standby, "the standby worker", LIMIT);
    let outs: Vec<Output> = ws.into_iter().map(|w| finish(w, "worker", LIMIT)).collect();
    let oc = finish(c, "coordinator", LIMIT);
    assert_eq!(outs[2].status.signal(), Some(9), "{}", text(&outs[2]));
    for o in outs[..2].iter().chain([&joined, &oc]) {
        assert!(o.status.success(), "{}", text(o));
    }
    let report = run_report(dir.path(), "standby");
    assert_eq!(generations(&report), 2, "{report}");
    let (shrink, grow) = (&report["reforms"][0], &report["reforms"][1]);
    assert_eq!(shrink["workers"], 2, "{shrink}");
    assert_eq!(grow["committed_step"], 2, "{grow}");
    assert_eq!(grow["workers"], 3, "{grow}");
    assert_eq!(grow["joined"].as_array().unwrap().len(), 1, "{grow}");
    assert_eq!(
        grow["data_ranks"],
        serde_json::json!([[0], [1], [2]]),
        "{grow}"
    );
    assert_exactly_once(&report);
    assert_eq!(report["ledger"], reference_run(dir.path(), &[])["ledger"]);
}

/// Synchronised BatchNorm cannot run a lost worker's data rank beside a survivor's own (they
/// are computed one after another), so after a loss the run stops with a message that says
/// what to do, instead of training on other statistics or hanging in a collective.
#[test]
fn synchronised_batch_norm_stops_the_run_with_a_clear_error_when_a_worker_is_lost() {
    use std::os::unix::process::ExitStatusExt;
    let dir = tempfile::tempdir().unwrap();
    synth(dir.path(), 14);
    let (outs, oc) = run_three_with(
        dir.path(),
        "sync-lost",
        &["--set", "model.batch_norm=\"sync\""],
        Some((2, "step:3")),
    );
    assert_eq!(outs[2].status.signal(), Some(9), "{}", text(&outs[2]));
    let said = outs[..2]
        .iter()
        .any(|o| !o.status.success() && text(o).contains("needs one data rank per worker"));
    assert!(
        said,
        "no survivor named the reason:\n{}\n{}",
        text(&outs[0]),
        text(&outs[1])
    );
    assert!(
        !oc.status.success(),
        "the coordinator reported success:\n{}",
        text(&oc)
    );
}

/// A world's first all-reduce waits for its slowest member's first step (on a GPU it tunes
/// and compiles every kernel, for minutes), later ones only `--allreduce-timeout`: with that
/// at 2 s, rank 1 held 4 s in step 1 changes nothing, rank 2 held 4 s in step 3 voids the
/// step, the world re-forms whole and redoes it, and every snippet is still used once.
#[test]
fn a_slow_first_step_is_waited_for_and_a_slow_later_step_is_redone() {
    let dir = tempfile::tempdir().unwrap();
    synth(dir.path(), 14);
    let (first, later) = (dir.path().join("first"), dir.path().join("later"));
    let holds = [
        format!("step:1:{}", first.display()),
        format!("step:3:{}", later.display()),
    ];
    let (mut ws, c) = start_three(dir.path(), "slow", free_port(), &|rank, a, cmd| {
        a.extend(["--allreduce-timeout".into(), "2".into()]);
        if rank > 0 {
            cmd.env(scipad_dist::fault::FAULT_HOLD_ENV, &holds[rank - 1]);
        }
    });
    let logs: Vec<CoordinatorLog> = ws.iter_mut().map(CoordinatorLog::follow).collect();
    for (rank, step, go) in [(1, 1, &first), (2, 3, &later)] {
        logs[rank].wait_for(&format!("holding at step of step {step}"));
        std::thread::sleep(Duration::from_secs(4));
        std::fs::write(go, b"").unwrap();
    }
    let outs: Vec<Output> = ws.into_iter().map(|w| finish(w, "worker", LIMIT)).collect();
    let oc = finish(c, "coordinator", LIMIT);
    let all_logs: String = logs.iter().map(CoordinatorLog::text).collect();
    for o in outs.iter().chain([&oc]) {
        assert!(o.status.success(), "{}\n{all_logs}", text(o));
    }
    let report = run_report(dir.path(), "slow");
    assert_eq!(generations(&report), 1, "{report}");
    let reform = &report["reforms"][0];
    assert_eq!(reform["committed_step"], 2, "{reform}");
    assert_eq!(reform["workers"], 3, "{reform}");
    assert!(
        all_logs.contains("for 2 s (step 3") && all_logs.contains("--allreduce-timeout"),
        "{all_logs}"
    );
    assert!(
        !all_logs.contains("--first-allreduce-timeout)"),
        "{all_logs}"
    );
    assert_exactly_once(&report);
}

/// A worker whose coordinator's host vanishes while it waits in Join (the proxy swallows
/// every byte: no FIN, no RST, as when a node is lost) notices through HTTP/2 keep-alive
/// pings (10 s interval, 20 s timeout) and exits with an error, instead of waiting on the
/// dead connection for the kernel's TCP timeout (hours). A standby waits in Join this way
/// for as long as the world is whole.
#[test]
fn a_worker_waiting_on_a_vanished_coordinator_gives_up_through_keepalive() {
    let dir = tempfile::tempdir().unwrap();
    synth(dir.path(), 6);
    let port = free_port();
    let mut c = coord_two_one_step(port, dir.path());
    let log = CoordinatorLog::follow(&mut c);
    let link = FaultProxy::start(format!("127.0.0.1:{port}"));
    let w = worker(
        &["--data", "synth", "--connect-timeout", "1"],
        link.port,
        dir.path(),
    );
    // Its Join waits for a second worker that never comes; then the link goes silent.
    log.wait_for("worker joined");
    link.hold();
    let silent = Instant::now();
    let o = finish(
        w,
        "the worker behind the silent link",
        Duration::from_secs(120),
    );
    let waited = silent.elapsed();
    let _ = c.kill();
    let _ = c.wait();
    assert!(
        !o.status.success()
            && text(&o).contains(&format!("cannot reach 127.0.0.1:{}", link.port))
            && text(&o).contains("keep-alive"),
        "{}",
        text(&o)
    );
    assert!(
        waited >= scipad_dist::ring::KEEPALIVE_INTERVAL && waited < Duration::from_secs(60),
        "gave up after {waited:?}:\n{}",
        text(&o)
    );
    eprintln!(
        "gave up {waited:?} after the link went silent:\n{}",
        text(&o)
    );
}
