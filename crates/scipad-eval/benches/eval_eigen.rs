//! The whole Eigen protocol (resize + masks + median scaling + metrics) on a synthetic
//! 697-image test split: 375×1242 ground truth with ~5% valid pixels (KITTI's Velodyne
//! density), 192×640 predicted disparities.
//!
//! `cargo bench -p scipad-eval --bench eval_eigen` (RAYON_NUM_THREADS picks the threads).

use std::time::Instant;

use scipad_eval::depth::DepthImage;
use scipad_eval::protocol::{evaluate_depth_predictions, Protocol};

struct XorShift(u64);
impl XorShift {
    fn next_f32(&mut self) -> f32 {
        self.0 ^= self.0 << 13;
        self.0 ^= self.0 >> 7;
        self.0 ^= self.0 << 17;
        (self.0 >> 40) as f32 / (1u64 << 24) as f32
    }
}

fn main() {
    let (n, gh, gw, ph, pw) = (697, 375, 1242, 192, 640);
    let mut rng = XorShift(0x9e37_79b9_7f4a_7c15);
    let gt: Vec<DepthImage> = (0..n)
        .map(|_| {
            let data = (0..gh * gw)
                .map(|_| {
                    if rng.next_f32() < 0.05 {
                        1.0 + 85.0 * rng.next_f32()
                    } else {
                        0.0
                    }
                })
                .collect();
            DepthImage::new(gh, gw, data)
        })
        .collect();
    let pred: Vec<DepthImage> = (0..n)
        .map(|_| {
            let data = (0..ph * pw).map(|_| 0.01 + rng.next_f32()).collect();
            DepthImage::new(ph, pw, data)
        })
        .collect();
    let threads = rayon::current_num_threads();
    for protocol in [Protocol::Eigen, Protocol::Benchmark] {
        let mut best = f64::INFINITY;
        let mut report = None;
        for _ in 0..3 {
            let t = Instant::now();
            report = Some(evaluate_depth_predictions(&pred, &gt, protocol, true).unwrap());
            best = best.min(t.elapsed().as_secs_f64() * 1e3);
        }
        let r = report.unwrap();
        println!(
            "{protocol}: {n} images {gh}x{gw} (pred {ph}x{pw}), {threads} threads: \
             {best:.1} ms total, {:.3} ms/image (best of 3); abs_rel {:.4}",
            best / n as f64,
            r.mean.abs_rel
        );
    }
}
