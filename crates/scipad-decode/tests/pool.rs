//! Decode workers with real processes and real shared memory: every snippet once and
//! bit-identical to in-process loading, a SIGKILLed decoder replaced mid-epoch, a corrupt
//! frame reported with its path, stale shared memory of a killed pool reclaimed, sidecars.
//!
//! Each test uses its own pool name, so they run in parallel.

use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::sync::OnceLock;
use std::time::{Duration, Instant};

use scipad_data::resize::resize_lanczos3;
use scipad_data::snippet::SnippetLoader;
use scipad_decode::wire::{decoder_node_name, find_nodes, pool_node_name};
use scipad_decode::{
    DecodeConfig, DecodeError, DecodePool, Element, IntrinsicsConfig, PoolOptions, SharedSample,
};
use scipad_synth::{generate, SynthOptions};

const SNIPPETS: usize = 24;
const H: u32 = 32;
const W: u32 = 64;

fn program() -> PathBuf {
    PathBuf::from(env!("CARGO_BIN_EXE_scipad-decode"))
}

fn make_set(dir: &Path) {
    let mut synth = SynthOptions::new(dir);
    synth.drives = 1;
    synth.frames_per_drive = SNIPPETS + 2;
    synth.size = Some((96, 48));
    synth.threads = Some(1);
    generate(&synth, &|_, _| {}).expect("synthetic set");
}

/// One synthetic set shared by the read-only tests.
fn shared_set() -> &'static Path {
    static DIR: OnceLock<tempfile::TempDir> = OnceLock::new();
    DIR.get_or_init(|| {
        let dir = tempfile::tempdir().unwrap();
        make_set(dir.path());
        dir
    })
    .path()
}

fn config(dir: &Path) -> DecodeConfig {
    let mut c = DecodeConfig::new(dir.display().to_string(), H, W);
    c.intrinsics = IntrinsicsConfig::Calibration;
    c.seed = 1234; // augmentation on: flips and jitter differ per snippet
    c.checksum = true;
    c
}

fn unique(tag: &str) -> String {
    format!("scipad-test-{}-{tag}", std::process::id())
}

fn options(tag: &str) -> PoolOptions {
    PoolOptions {
        name: Some(unique(tag)),
        program: Some(program()),
        stall_timeout: Duration::from_secs(60),
        ..PoolOptions::default()
    }
}

fn bits(v: &[f32]) -> Vec<u32> {
    v.iter().map(|x| x.to_bits()).collect()
}

/// The shared sample equals `SnippetLoader::load` in this process, bit for bit, and the
/// pyramid equals what `HostBatch::from_samples` computes.
fn assert_same_as_in_process(loader: &SnippetLoader, s: &SharedSample) {
    let want = loader.load(s.index()).expect("in-process load");
    assert_eq!(s.offsets(), &want.offsets[..]);
    assert_eq!(s.k(), want.k, "snippet {}: K", s.index());
    assert_eq!(s.flipped(), want.flipped);
    assert_eq!(s.header().has_jitter != 0, want.jitter.is_some());
    for f in 0..want.frames.len() {
        assert!(
            bits(&s.frame(f).to_f32_vec()) == bits(&want.frames[f].to_chw_f32()),
            "snippet {} frame {f}",
            s.index()
        );
        assert!(
            bits(&s.frame_aug(f).to_f32_vec()) == bits(&want.frames_aug[f].to_chw_f32()),
            "snippet {} aug frame {f}",
            s.index()
        );
    }
    let target = want.offsets.iter().position(|&o| o == 0).unwrap();
    let mut level = want.frames[target].clone();
    for sc in 1..=3 {
        level = resize_lanczos3(&level, W >> sc, H >> sc).unwrap();
        assert!(
            bits(&s.pyramid_level(sc).unwrap().to_f32_vec()) == bits(&level.to_chw_f32()),
            "snippet {} scale {sc}",
            s.index()
        );
    }
}

/// A fixed permutation of 0..n (request order differs from index order).
fn shuffled(n: usize) -> Vec<usize> {
    let mut v: Vec<usize> = (0..n).collect();
    let mut state = 0x9E37_79B9u64;
    for i in (1..n).rev() {
        state ^= state << 13;
        state ^= state >> 7;
        state ^= state << 17;
        v.swap(i, (state % (i as u64 + 1)) as usize);
    }
    v
}

/// Yields everything requested, with a deadline that names what is missing.
fn collect_all(
    pool: &mut DecodePool,
    deadline: Duration,
    mut each: impl FnMut(SharedSample),
) -> Vec<usize> {
    let start = Instant::now();
    let mut got = Vec::new();
    loop {
        assert!(
            start.elapsed() < deadline,
            "epoch not done after {deadline:?}: got {got:?}"
        );
        match pool.next_sample() {
            Ok(Some(s)) => {
                got.push(s.index());
                each(s);
            }
            Ok(None) => return got,
            Err(e) => panic!("next_sample failed after {got:?}: {e}"),
        }
    }
}

#[test]
fn two_decoders_deliver_every_snippet_once_bit_identical() {
    let dir = shared_set();
    let cfg = config(dir);
    let loader = cfg.open_loader().unwrap();
    assert_eq!(loader.len(), SNIPPETS);
    let mut pool = DecodePool::spawn(2, cfg, options("exact")).expect("pool");
    assert_eq!(pool.dataset_len(), SNIPPETS);
    let order = shuffled(SNIPPETS);
    pool.request(&order).unwrap();
    let mut flips = 0;
    let got = collect_all(&mut pool, Duration::from_secs(60), |s| {
        flips += s.flipped() as usize;
        assert_same_as_in_process(&loader, &s);
    });
    assert_eq!(got, order, "request order, each snippet exactly once");
    assert!(
        flips > 0 && flips < SNIPPETS,
        "augmentation was drawn ({flips} flips)"
    );
    assert_eq!(pool.stats().delivered, SNIPPETS as u64);

    // Samples held together (a batch) stay valid; each names its snippet.
    pool.request(&[3, 1, 4]).unwrap();
    let batch: Vec<SharedSample> = (0..3)
        .map(|_| pool.next_sample().unwrap().unwrap())
        .collect();
    assert_eq!(
        batch.iter().map(|s| s.index()).collect::<Vec<_>>(),
        vec![3, 1, 4]
    );
    for s in &batch {
        assert_same_as_in_process(&loader, s);
    }
    drop(batch);
    assert!(pool.next_sample().unwrap().is_none());
    drop(pool);

    // The u8 payload: a quarter of the bytes, and the same f32 bits after the conversion.
    let mut cfg = config(dir);
    cfg.payload = Element::U8;
    assert_eq!(4 * cfg.layout().bytes(), config(dir).layout().bytes());
    let mut pool = DecodePool::spawn(2, cfg, options("exact-u8")).expect("u8 pool");
    pool.request(&order[..8]).unwrap();
    let got = collect_all(&mut pool, Duration::from_secs(60), |s| {
        assert!(matches!(s.frame(0), scipad_decode::Plane::U8(_)));
        assert_same_as_in_process(&loader, &s);
    });
    assert_eq!(got, order[..8].to_vec());
}

#[test]
fn a_killed_decoder_is_replaced_and_the_epoch_completes() {
    let dir = shared_set();
    let cfg = config(dir);
    let loader = cfg.open_loader().unwrap();
    let mut opts = options("kill");
    opts.decoder_args = vec!["--throttle-ms".into(), "40".into()];
    let mut pool = DecodePool::spawn(2, cfg, opts).expect("pool");
    let victim = pool.decoder_pids()[0];
    assert!(victim > 0);
    pool.request(&(0..SNIPPETS).collect::<Vec<_>>()).unwrap();
    let mut n = 0;
    let got = collect_all(&mut pool, Duration::from_secs(90), |s| {
        n += 1;
        if n == 5 {
            let status = Command::new("kill")
                .args(["-9", &victim.to_string()])
                .status()
                .unwrap();
            assert!(status.success(), "kill -9 {victim}");
        }
        if n % 4 == 0 {
            assert_same_as_in_process(&loader, &s);
        }
    });
    assert_eq!(
        got,
        (0..SNIPPETS).collect::<Vec<_>>(),
        "every snippet exactly once, in order"
    );
    let stats = pool.stats().clone();
    assert!(
        stats.restarts >= 1,
        "the killed decoder was restarted: {stats:?}"
    );
    let pids = pool.decoder_pids();
    assert!(
        !pids.contains(&victim),
        "slot 0 runs a new process: {pids:?}"
    );
    // The restarted decoder works: a second epoch through both.
    pool.request(&(0..6).collect::<Vec<_>>()).unwrap();
    let again = collect_all(&mut pool, Duration::from_secs(30), |s| {
        assert_same_as_in_process(&loader, &s)
    });
    assert_eq!(again, (0..6).collect::<Vec<_>>());
}

#[test]
fn a_corrupt_frame_is_reported_with_its_path() {
    let dir = tempfile::tempdir().unwrap();
    make_set(dir.path());
    let frame = scipad_synth::output::raw_image_path(dir.path(), 0, 2, 10);
    assert!(frame.is_file(), "{} exists", frame.display());
    std::fs::write(&frame, b"\x89PNG\r\n\x1a\n this is not a PNG any more").unwrap();
    let cfg = config(dir.path());
    let loader = cfg.open_loader().unwrap();
    let failing: Vec<usize> = (0..SNIPPETS).filter(|&i| loader.load(i).is_err()).collect();
    assert!(
        !failing.is_empty() && failing.len() <= 3,
        "snippets using frame 10: {failing:?}"
    );
    let name = frame.file_name().unwrap().to_string_lossy().into_owned();

    // Budget 0: the first failure is an error carrying the decoder's message with the path.
    let mut pool = DecodePool::spawn(2, cfg.clone(), options("corrupt0")).expect("pool");
    pool.request(&(0..SNIPPETS).collect::<Vec<_>>()).unwrap();
    let mut got = Vec::new();
    let err = loop {
        match pool.next_sample() {
            Ok(Some(s)) => got.push(s.index()),
            Ok(None) => panic!("no error reported; got {got:?}"),
            Err(e) => break e,
        }
    };
    match &err {
        DecodeError::Snippet { index, message, .. } => {
            assert_eq!(*index, failing[0]);
            assert!(
                message.contains(&name),
                "message names the frame: {message}"
            );
        }
        other => panic!("expected a snippet error, got {other}"),
    }
    assert_eq!(got, (0..failing[0]).collect::<Vec<_>>());
    drop(pool);

    // With a budget: skipped, listed, everything else delivered.
    let mut opts = options("corrupt3");
    opts.error_budget = 3;
    let mut pool = DecodePool::spawn(2, cfg, opts).expect("pool");
    pool.request(&(0..SNIPPETS).collect::<Vec<_>>()).unwrap();
    let got = collect_all(&mut pool, Duration::from_secs(60), |_| {});
    let want: Vec<usize> = (0..SNIPPETS).filter(|i| !failing.contains(i)).collect();
    assert_eq!(got, want);
    let skipped: Vec<usize> = pool.skipped().iter().map(|s| s.index).collect();
    assert_eq!(skipped, failing);
    assert!(pool.skipped().iter().all(|s| s.message.contains(&name)));
}

/// Runs a pool in a child process (this test binary, re-run) that the next test kills.
#[test]
#[ignore = "helper process of stale_shared_memory_of_a_killed_pool_is_cleaned"]
fn helper_pool_process() {
    let Ok(name) = std::env::var("SCIPAD_DECODE_HELPER_POOL") else {
        return;
    };
    let dir = PathBuf::from(std::env::var("SCIPAD_DECODE_HELPER_DATA").unwrap());
    let mut opts = options("unused");
    opts.name = Some(name);
    let mut pool = DecodePool::spawn(2, config(&dir), opts).expect("helper pool");
    pool.request(&(0..SNIPPETS).collect::<Vec<_>>()).unwrap();
    let held: Vec<SharedSample> = (0..2)
        .map(|_| pool.next_sample().unwrap().unwrap())
        .collect();
    let marker = std::env::var("SCIPAD_DECODE_HELPER_MARKER").unwrap();
    std::fs::write(marker, format!("{}", held.len())).unwrap();
    std::thread::sleep(Duration::from_secs(120));
}

#[test]
fn stale_shared_memory_of_a_killed_pool_is_cleaned() {
    let dir = shared_set();
    let name = unique("stale");
    let marker_dir = tempfile::tempdir().unwrap();
    let marker = marker_dir.path().join("ready");
    let mut helper = std::os::unix::process::CommandExt::process_group(
        Command::new(std::env::current_exe().unwrap())
            .args([
                "--exact",
                "helper_pool_process",
                "--ignored",
                "--nocapture",
                "--test-threads",
                "1",
            ])
            .env("SCIPAD_DECODE_HELPER_POOL", &name)
            .env("SCIPAD_DECODE_HELPER_DATA", dir)
            .env("SCIPAD_DECODE_HELPER_MARKER", &marker)
            .stdout(Stdio::null())
            .stderr(Stdio::inherit()),
        0,
    )
    .spawn()
    .unwrap();
    let pgid = helper.id();
    let start = Instant::now();
    while !marker.exists() {
        assert!(
            helper.try_wait().unwrap().is_none(),
            "the helper pool process failed"
        );
        assert!(
            start.elapsed() < Duration::from_secs(60),
            "the helper pool did not start within 60 s"
        );
        std::thread::sleep(Duration::from_millis(20));
    }
    // The whole pool dies at once: trainer and both decoders, nothing cleaned up.
    let status = Command::new("kill")
        .args(["-9", "--", &format!("-{pgid}")])
        .status()
        .unwrap();
    assert!(status.success());
    let _ = helper.wait();
    let deadline = Instant::now() + Duration::from_secs(10);
    loop {
        let (alive, dead) = find_nodes(&pool_node_name(&name));
        if alive.is_empty() && dead >= 1 {
            break;
        }
        assert!(
            Instant::now() < deadline,
            "the killed pool's node is dead: {} alive, {dead} dead",
            alive.len()
        );
        std::thread::sleep(Duration::from_millis(50));
    }
    let dead_decoders: usize = (0..2)
        .map(|s| find_nodes(&decoder_node_name(&name, s)).1)
        .sum();
    // The second decoder may not have registered its node yet when the kill lands (seen on
    // a loaded 2-core CI machine): one stale decoder is enough to test the cleanup.
    assert!(dead_decoders >= 1, "the killed decoders left stale nodes");

    // A new pool under the same name starts, reclaims the stale resources and works.
    let mut opts = options("unused");
    opts.name = Some(name.clone());
    let loader = config(dir).open_loader().unwrap();
    let mut pool =
        DecodePool::spawn(2, config(dir), opts).expect("a pool over stale shared memory");
    assert_eq!(
        find_nodes(&pool_node_name(&name)).1,
        0,
        "dead pool node removed"
    );
    for s in 0..2 {
        assert_eq!(
            find_nodes(&decoder_node_name(&name, s)).1,
            0,
            "dead decoder {s} removed"
        );
    }
    pool.request(&(0..SNIPPETS).collect::<Vec<_>>()).unwrap();
    let got = collect_all(&mut pool, Duration::from_secs(60), |s| {
        assert_same_as_in_process(&loader, &s)
    });
    assert_eq!(got, (0..SNIPPETS).collect::<Vec<_>>());
}

#[test]
fn sidecar_decoders_are_connected_and_checked() {
    let dir = shared_set();
    let name = unique("sidecar");
    let cfg = config(dir);
    let cfg_file = tempfile::NamedTempFile::new().unwrap();
    std::fs::write(cfg_file.path(), serde_json::to_string(&cfg).unwrap()).unwrap();
    // Started before the pool: it waits for the pool's services.
    let mut sidecar = Command::new(program())
        .args([
            "--pool",
            &name,
            "--slot",
            "0",
            "--wait-pool-s",
            "30",
            "--config",
        ])
        .arg(cfg_file.path())
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .unwrap();
    std::thread::sleep(Duration::from_millis(200));
    let mut opts = options("unused");
    opts.name = Some(name.clone());
    let loader = cfg.open_loader().unwrap();
    {
        let mut pool = DecodePool::connect(1, cfg.clone(), opts.clone()).expect("connect");
        pool.request(&[5, 0, 7]).unwrap();
        let got = collect_all(&mut pool, Duration::from_secs(30), |s| {
            assert_same_as_in_process(&loader, &s)
        });
        assert_eq!(got, vec![5, 0, 7]);
    }
    // The pool is gone (dropped, which asks its decoders to stop): the sidecar exits.
    let start = Instant::now();
    while sidecar.try_wait().unwrap().is_none() {
        assert!(
            start.elapsed() < Duration::from_secs(10),
            "sidecar did not exit"
        );
        std::thread::sleep(Duration::from_millis(20));
    }

    // A sidecar with other options is refused with a clear message.
    let mut other = cfg.clone();
    other.seed = 99;
    std::fs::write(cfg_file.path(), serde_json::to_string(&other).unwrap()).unwrap();
    let mut sidecar = Command::new(program())
        .args([
            "--pool",
            &name,
            "--slot",
            "0",
            "--wait-pool-s",
            "30",
            "--config",
        ])
        .arg(cfg_file.path())
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .unwrap();
    let err = DecodePool::connect(1, cfg, opts)
        .err()
        .expect("a mismatching sidecar is refused");
    assert!(matches!(err, DecodeError::Mismatch { .. }), "{err}");
    let start = Instant::now();
    while sidecar.try_wait().unwrap().is_none() {
        assert!(
            start.elapsed() < Duration::from_secs(10),
            "refused sidecar did not exit"
        );
        std::thread::sleep(Duration::from_millis(20));
    }
}
