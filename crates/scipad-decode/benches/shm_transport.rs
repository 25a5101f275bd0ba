//! Decode workers' shared memory (issue 7), three measurements on this machine:
//!
//! 1. **Transport**: 3-frame snippets as the decoders send them (f32 planes: frames,
//!    augmented frames, target pyramid) published through an iceoryx2 service exactly as
//!    `scipad-decode` creates it (one memcpy into a loaned chunk, send, receive), against a
//!    plain memcpy of the same bytes: between two warm buffers, and into 10 buffers in turn
//!    (the pool's 10 chunks: the same bytes over the same memory, so the same cache misses).
//!    Also with the receiver's copy out of shared memory (what the trainer does once into
//!    its batch).
//! 2. **Decode per core**: `SnippetLoader::load` + writing the planes, one thread, on
//!    synthetic KITTI-size (1242x375) PNG frames.
//! 3. **End to end**: one `scipad-decode` process feeding a `DecodePool`.
//!
//! `cargo bench -p scipad-decode --bench shm_transport` (SHM_BENCH_SECONDS=2 per case).

use std::time::{Duration, Instant};

use iceoryx2::prelude::*;
use scipad_decode::wire::{self, SampleHeader, SamplesLimits};
use scipad_decode::{DecodeConfig, DecodePool, IntrinsicsConfig, Layout, PoolOptions};

fn seconds() -> f64 {
    std::env::var("SHM_BENCH_SECONDS")
        .ok()
        .and_then(|s| s.parse().ok())
        .unwrap_or(2.0)
}

/// The publisher's sample preallocation: chunks that one snippet after another is written to.
const CHUNKS: usize = 10;

/// Copies/s of `bytes` from one buffer into `targets` buffers in turn.
fn memcpy_rate(bytes: usize, targets: usize) -> f64 {
    let src: Vec<u8> = (0..bytes).map(|i| i as u8).collect();
    let mut dst: Vec<Vec<u8>> = (0..targets).map(|_| vec![0u8; bytes]).collect();
    for d in &mut dst {
        d.copy_from_slice(&src);
    }
    let start = Instant::now();
    let mut n = 0u64;
    while start.elapsed().as_secs_f64() < seconds() {
        let d = &mut dst[n as usize % targets];
        d.copy_from_slice(std::hint::black_box(&src));
        std::hint::black_box(d);
        n += 1;
    }
    n as f64 / start.elapsed().as_secs_f64()
}

/// Snippets/s through shared memory; `copy_out`: the receiver copies each payload out.
fn transport_rate(layout: Layout, copy_out: bool, tag: &str) -> f64 {
    let bytes = layout.bytes();
    let pool = format!("scipad-bench-{}-{tag}", std::process::id());
    let node = wire::create_node(&wire::pool_node_name(&pool)).unwrap();
    let service = wire::create_samples_service(
        &node,
        &pool,
        SamplesLimits {
            max_publishers: 2,
            buffer: 8,
        },
    )
    .unwrap();
    let subscriber = service
        .subscriber_builder()
        .buffer_size(8)
        .create()
        .unwrap();
    let duration = seconds();
    let pool_name = pool.clone();
    let publisher_thread = std::thread::spawn(move || {
        let node = wire::create_node(&wire::decoder_node_name(&pool_name, 0)).unwrap();
        let service = wire::open_samples_service(&node, &pool_name)
            .unwrap()
            .unwrap();
        let publisher = service
            .publisher_builder()
            .initial_max_slice_len(bytes)
            .max_loaned_samples(1)
            .backpressure_strategy(BackpressureStrategy::RetryUntilDelivered)
            .override_sample_preallocation(|_| CHUNKS)
            .create()
            .unwrap();
        let src: Vec<u8> = (0..bytes).map(|i| (i * 7) as u8).collect();
        let start = Instant::now();
        let mut seq = 0u64;
        while start.elapsed().as_secs_f64() < duration + 0.2 {
            let chunk = match publisher.loan_slice_uninit(bytes) {
                Ok(c) => c,
                Err(_) => {
                    std::thread::yield_now();
                    continue;
                }
            };
            let mut chunk = chunk.write_from_slice(&src);
            *chunk.user_header_mut() = SampleHeader {
                seq,
                payload_bytes: bytes as u64,
                ..SampleHeader::default()
            };
            chunk.send().unwrap();
            seq += 1;
        }
    });
    let mut dst = vec![0u8; bytes];
    // Warm up until the first sample, then count for `duration`.
    loop {
        if subscriber.receive().unwrap().is_some() {
            break;
        }
        std::thread::yield_now();
    }
    let start = Instant::now();
    let mut n = 0u64;
    while start.elapsed().as_secs_f64() < duration {
        match subscriber.receive().unwrap() {
            Some(s) => {
                if copy_out {
                    dst.copy_from_slice(&s.payload()[..bytes]);
                    std::hint::black_box(&mut dst);
                } else {
                    std::hint::black_box(s.user_header().seq);
                }
                n += 1;
            }
            None => std::thread::yield_now(),
        }
    }
    let rate = n as f64 / start.elapsed().as_secs_f64();
    // Drain so the publisher never blocks on a full buffer while it finishes.
    let until = Instant::now() + Duration::from_secs(2);
    while !publisher_thread.is_finished() && Instant::now() < until {
        let _ = subscriber.receive();
    }
    publisher_thread.join().unwrap();
    rate
}

fn kitti_set() -> tempfile::TempDir {
    let dir = tempfile::tempdir().unwrap();
    let mut synth = scipad_synth::SynthOptions::new(dir.path());
    synth.preset = scipad_synth::Preset::Kitti;
    synth.drives = 1;
    synth.frames_per_drive = 6;
    scipad_synth::generate(&synth, &|_, _| {}).unwrap();
    dir
}

fn main() {
    println!("## transport (3-frame snippets, f32 planes + pyramid, as decoders send them)");
    println!(
        "| size | MB/snippet | memcpy GB/s (2 warm buffers) | memcpy GB/s (into {CHUNKS} in turn) | \
         shm GB/s | shm / memcpy (warm, {CHUNKS}) | snippets/s | frames/s | shm + copy-out GB/s |"
    );
    println!("| --- | --- | --- | --- | --- | --- | --- | --- | --- |");
    for (h, w) in [(192usize, 640usize), (320, 1024)] {
        let layout = Layout::new(3, h, w, true);
        let bytes = layout.bytes() as f64;
        let warm = memcpy_rate(layout.bytes(), 1);
        let pooled = memcpy_rate(layout.bytes(), CHUNKS);
        let t = transport_rate(layout, false, &format!("{h}x{w}"));
        let c = transport_rate(layout, true, &format!("{h}x{w}-copy"));
        println!(
            "| {h}x{w} | {:.2} | {:.2} | {:.2} | {:.2} | {:.0} %, {:.0} % | {:.0} | {:.0} | {:.2} |",
            bytes / 1e6,
            warm * bytes / 1e9,
            pooled * bytes / 1e9,
            t * bytes / 1e9,
            100.0 * t / warm,
            100.0 * t / pooled,
            t,
            3.0 * t,
            c * bytes / 1e9
        );
    }

    let dir = kitti_set();
    println!("\n## decode per core (1242x375 PNG frames -> planes, one thread)");
    println!("| training size | ms/snippet | snippets/s | frames/s |");
    println!("| --- | --- | --- | --- |");
    for (h, w) in [(192u32, 640u32), (320, 1024)] {
        let mut cfg = DecodeConfig::new(dir.path().display().to_string(), h, w);
        cfg.intrinsics = IntrinsicsConfig::Calibration;
        let loader = cfg.open_loader().unwrap();
        let layout = cfg.layout();
        let mut out = vec![0f32; layout.len()];
        let start = Instant::now();
        let mut n = 0usize;
        while start.elapsed().as_secs_f64() < seconds() * 2.0 {
            let s = loader.load(n % loader.len()).unwrap();
            layout.write(&s, &mut out).unwrap();
            n += 1;
        }
        let per = start.elapsed().as_secs_f64() / n as f64;
        println!(
            "| {h}x{w} | {:.1} | {:.1} | {:.1} |",
            per * 1e3,
            1.0 / per,
            3.0 / per
        );
    }

    println!("\n## end to end: one scipad-decode process -> DecodePool (192x640)");
    let mut cfg = DecodeConfig::new(dir.path().display().to_string(), 192, 640);
    cfg.intrinsics = IntrinsicsConfig::Calibration;
    let options = PoolOptions {
        // SCIPAD_DECODE_BIN: the binary copied to another machine (the GPU machine has no toolchain).
        program: Some(
            std::env::var_os("SCIPAD_DECODE_BIN")
                .map(Into::into)
                .unwrap_or_else(|| env!("CARGO_BIN_EXE_scipad-decode").into()),
        ),
        ..PoolOptions::default()
    };
    let mut pool = DecodePool::spawn(1, cfg, options).unwrap();
    let n = pool.dataset_len();
    let rounds = 10;
    let start = Instant::now();
    for r in 0..rounds {
        pool.set_epoch(r);
        pool.request(&(0..n).collect::<Vec<_>>()).unwrap();
        while let Some(s) = pool.next_sample().unwrap() {
            std::hint::black_box(s.frame(0).len());
        }
    }
    let total = (rounds as usize * n) as f64;
    let secs = start.elapsed().as_secs_f64();
    println!(
        "{total} snippets in {secs:.2} s: {:.1} snippets/s; consumer waited {:.2} s",
        total / secs,
        pool.stats().wait.as_secs_f64()
    );
}
