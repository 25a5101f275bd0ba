//! Benchmark of one full training step (forward, backward, Adam) of DepthNet + PoseNet with
//! the Monodepth2 objective, on any backend.
//!
//! ```text
//! cargo bench -p scipad-train --bench train_step -- \
//!     [--backend flex|ndarray|wgpu|cuda] [--pose scipad|baseline] [--size full|tiny] \
//!     [--height 192] [--width 640] [--batch 8] [--warmup 3] [--steps 10] \
//!     [--precision f32|bf16|f16] [--json FILE]
//! ```
//! Input: a fixed pseudo-random batch of 3-frame snippets with Monodepth2's KITTI K (the
//! step's cost does not depend on the pixel values). Reports ms/step (median and mean over
//! the timed steps, each ending in a device sync), images/s (one image = one snippet), the
//! peak resident memory of the process (CPU) and the device pool's peak reservation (GPU).

use std::time::Instant;

#[path = "common/flags.rs"]
mod flags;
use flags::Flags;

use scipad_train::backend::open_device;
use scipad_train::batch::synthetic_batch;
use scipad_train::config::BackendKind;
use scipad_train::trainer::Trainer;
use scipad_train::TrainConfig;

struct Args {
    backend: String,
    pose: String,
    size: String,
    height: usize,
    width: usize,
    batch: usize,
    warmup: usize,
    steps: usize,
    json: Option<String>,
    precision: String,
}

fn parse_args() -> Args {
    let mut f = Flags::from_env();
    let a = Args {
        backend: f.get("backend", "flex".into()),
        pose: f.get("pose", "scipad".into()),
        size: f.get("size", "full".into()),
        height: f.get("height", 192),
        width: f.get("width", 640),
        batch: f.get("batch", 8),
        warmup: f.get("warmup", 3),
        steps: f.get("steps", 10),
        json: f.take("json"),
        precision: f.get("precision", "f32".into()),
    };
    f.finish();
    a
}

/// Peak resident set of this process (Linux `VmHWM`), in MiB.
fn peak_rss_mib() -> Option<f64> {
    let status = std::fs::read_to_string("/proc/self/status").ok()?;
    let line = status.lines().find(|l| l.starts_with("VmHWM:"))?;
    let kib: f64 = line.split_whitespace().nth(1)?.parse().ok()?;
    Some(kib / 1024.0)
}

fn main() {
    let a = parse_args();
    let backend = BackendKind::parse(&a.backend).unwrap_or_else(|e| panic!("{e}"));
    let overrides = vec![
        format!("run.backend={:?}", a.backend),
        format!("model.pose_net={:?}", a.pose),
        format!("model.size={:?}", a.size),
        format!("data.height={}", a.height),
        format!("data.width={}", a.width),
        format!("optim.batch_size={}", a.batch),
        format!("run.precision={:?}", a.precision),
    ];
    let config = TrainConfig::load(None, &overrides).unwrap_or_else(|e| panic!("{e}"));
    let device = open_device(backend).unwrap_or_else(|e| panic!("{e}"));
    let (mut trainer, _) = Trainer::new(config, &device).unwrap_or_else(|e| panic!("{e}"));
    let batch = synthetic_batch(a.batch, a.height, a.width);

    let mut peak_pool = 0u64;
    let mut times = Vec::new();
    let mut last_loss = 0.0;
    for i in 0..a.warmup + a.steps {
        let t0 = Instant::now();
        let m = trainer
            .train_step(&batch, 1e-4)
            .unwrap_or_else(|e| panic!("{e}"));
        trainer.device().sync().expect("device sync");
        let dt = t0.elapsed().as_secs_f64();
        if let Some(u) = trainer.device().memory_pool_usage() {
            peak_pool = peak_pool.max(u.bytes_reserved);
        }
        last_loss = m.loss;
        eprintln!(
            "step {i}: {:.1} ms, loss {:.5}{}",
            dt * 1e3,
            m.loss,
            if i < a.warmup { " (warm-up)" } else { "" }
        );
        if i >= a.warmup {
            times.push(dt);
        }
    }
    times.sort_by(f64::total_cmp);
    let median = times[times.len() / 2];
    let mean = times.iter().sum::<f64>() / times.len() as f64;
    let rss = peak_rss_mib().unwrap_or(f64::NAN);
    let pool_mib = peak_pool as f64 / (1024.0 * 1024.0);
    let summary = format!(
        "{{\"backend\":\"{}\",\"precision\":\"{}\",\"pose\":\"{}\",\"size\":\"{}\",\"height\":{},\"width\":{},\"batch\":{},\"steps\":{},\
         \"median_ms\":{:.2},\"mean_ms\":{:.2},\"images_per_s\":{:.3},\"peak_rss_mib\":{:.0},\"peak_device_pool_mib\":{:.0},\"last_loss\":{:.6}}}",
        a.backend, a.precision, a.pose, a.size, a.height, a.width, a.batch, a.steps,
        median * 1e3, mean * 1e3, a.batch as f64 / median, rss, pool_mib, last_loss
    );
    println!("{summary}");
    if let Some(path) = a.json {
        std::fs::write(&path, format!("{summary}\n")).unwrap_or_else(|e| panic!("{path}: {e}"));
    }
}
