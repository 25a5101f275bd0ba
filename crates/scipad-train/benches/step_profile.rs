//! Where the time of a training step goes: each phase timed on its own, with a device sync
//! after every repetition, plus isolated ops at the step's real shapes.
//!
//! ```text
//! cargo bench -p scipad-train --bench step_profile -- \
//!     [--backend flex|ndarray|wgpu|cuda] [--pose scipad|baseline] [--size full|tiny] \
//!     [--height 192] [--width 640] [--batch 8] [--warmup 1] [--reps 5] \
//!     [--precision f32|bf16|f16] [--only a,b,..] [--json FILE]
//! ```
//! Phases (median ms over `--reps`, after `--warmup` untimed runs; the first run's time is
//! reported too, since it holds JIT compilation and autotuning):
//! - `upload`: the host batch copied to the device (what `Trainer::gradients` does each step,
//!   plus a host copy of the batch); `upload_frames_f32`: its six frame tensors alone, moved
//!   as the training loop moves them (no host copy timed); `upload_frames_u8`: the same
//!   frames as u8, converted on the device (`x / 255`, the loaders' arithmetic): a 4x smaller
//!   copy, the candidate if the upload shows in the step;
//! - `depth_fwd`, `depth_fwd_bwd`: DepthNet on frame 0 (backward of the sum of the 4 means);
//! - `pose_scipad_fwd`, `pose_baseline_fwd` (and `_fwd_bwd`): both sources, as the step does;
//!   `pose_scipad_frozen_r50_fwd` (one frame through the frozen ResNet-50 branch) and
//!   `pose_scipad_caffe_l1_fwd` (CAFFE, window 9 at H/4, on its features), its affinity
//!   volume alone (`pose_scipad_caffe_l1_affinity_fwd`) and the same volume as `d` batched
//!   row matmuls (`pose_scipad_caffe_l1_affinity_matmul_fwd`, the candidate formulation below,
//!   with its largest difference from the library's, in millionths);
//! - `objective_fwd`, `objective_fwd_bwd`: the Monodepth2 objective from fixed disparities
//!   and poses (leaves that require gradients);
//! - `step`: `Trainer::train_step` (forward, backward, Adam);
//! - ops: `conv3x3_l1_*` (64→64 at H/4×W/4, ResNet-18 layer1), `grid_sample_*` (3 channels at
//!   H×W), `ssim_*` (3 channels at H×W), `upsample_*` (the disparities of scales 1–3 resized
//!   to H×W), `reflect_pad_*` (64 channels at H/2), `matmul_4096` (f32, no autodiff; TFLOP/s).
//!
//! One JSON line at the end (and in `--json FILE`, rewritten after every phase so that a
//! run cut short still leaves what it measured).

use std::collections::BTreeMap;
use std::time::Instant;

#[path = "common/flags.rs"]
mod flags;
use flags::Flags;

use burn::nn::conv::Conv2dConfig;
use burn::nn::PaddingConfig2d;
use burn::tensor::ops::{GridSampleOptions, GridSamplePaddingMode, InterpolateMode, PadMode};
use burn::tensor::{DType, Device, Distribution, Int, Tensor, TensorCreationOptions, TensorData};
use scipad_geometry::pose::transformation_from_parameters;
use scipad_geometry::resize::resize_bilinear;
use scipad_model::pose_baseline::BaselinePoseNetConfig;
use scipad_model::pose_scipad::caffe::window_affinity;
use scipad_model::pose_scipad::{caffe, ScipadPoseInput, ScipadPoseNetConfig, SourceFrame};
use scipad_model::precision;
use scipad_objective::loss::LossInputs;
use scipad_objective::ssim::ssim_loss;
use scipad_train::backend::open_device;
use scipad_train::batch::synthetic_batch;
use scipad_train::config::BackendKind;
use scipad_train::step::TrainStep;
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
    reps: usize,
    precision: String,
    only: Option<Vec<String>>,
    json: Option<String>,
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
        warmup: f.get("warmup", 1),
        reps: f.get("reps", 5),
        precision: f.get("precision", "f32".into()),
        only: f
            .take("only")
            .map(|v| v.split(',').map(str::to_string).collect()),
        json: f.take("json"),
    };
    f.finish();
    assert!(a.reps > 0, "--reps must be at least 1");
    a
}

/// The measurements so far, written out after each phase.
struct Report {
    header: String,
    json: Option<String>,
    only: Option<Vec<String>>,
    warmup: usize,
    reps: usize,
    /// name -> (median ms, first-run ms)
    phases: BTreeMap<String, (f64, f64)>,
    extra: BTreeMap<String, f64>,
}

impl Report {
    fn wanted(&self, name: &str) -> bool {
        self.only
            .as_ref()
            .is_none_or(|o| o.iter().any(|p| name.starts_with(p.as_str())))
    }

    /// Runs `f` warmup + reps times with a device sync after each, records the median.
    fn time(&mut self, name: &str, device: &Device, mut f: impl FnMut()) -> Option<f64> {
        if !self.wanted(name) {
            return None;
        }
        let mut first = f64::NAN;
        let mut times = Vec::with_capacity(self.reps);
        for i in 0..self.warmup + self.reps {
            let t0 = Instant::now();
            f();
            device.sync().expect("device sync");
            let ms = t0.elapsed().as_secs_f64() * 1e3;
            if i == 0 {
                first = ms;
            }
            if i >= self.warmup {
                times.push(ms);
            }
        }
        times.sort_by(f64::total_cmp);
        let median = times[times.len() / 2];
        eprintln!("{name:>24}: median {median:10.2} ms  (first {first:.1} ms)");
        self.phases.insert(name.to_string(), (median, first));
        self.write();
        Some(median)
    }

    fn line(&self) -> String {
        let phases: Vec<String> = self
            .phases
            .iter()
            .map(|(k, (m, f))| format!("\"{k}\":{m:.3},\"{k}_first\":{f:.1}"))
            .collect();
        let extra: Vec<String> = self
            .extra
            .iter()
            .map(|(k, v)| format!("\"{k}\":{v:.3}"))
            .collect();
        let mut fields = vec![self.header.clone()];
        fields.push(format!("\"warmup\":{},\"reps\":{}", self.warmup, self.reps));
        fields.extend(phases);
        fields.extend(extra);
        format!("{{{}}}", fields.join(","))
    }

    fn write(&self) {
        if let Some(path) = &self.json {
            std::fs::write(path, format!("{}\n", self.line()))
                .unwrap_or_else(|e| panic!("{path}: {e}"));
        }
    }
}

/// CAFFE's affinity volume (the library's `window_affinity`: `d^2` shifted multiply-and-sum
/// passes) as `d` batched matmuls instead: every target row `[W, C]` times the zero-padded
/// reference row `[C, W + 2r]` of each window row, whose `d` diagonals `x' = x .. x + 2r` are
/// the affinities (taken by pad-and-reshape). It does `(W + 2r) / d` times the necessary
/// multiplications (19x at H/4 of 640 columns), which tensor cores may absorb: on flex the
/// volume alone is 1.6x slower (BENCHMARKS.md, session 14), on a GPU it is not measured yet.
/// Timed here beside the library's to decide.
///
/// # Shapes
/// `target`, `reference`: `[B, C, H, W]` -> `[B, d*d, H, W]`, window index `ky * d + kx`
fn affinity_by_row_matmul(target: Tensor<4>, reference: Tensor<4>, window: usize) -> Tensor<4> {
    let [b, c, h, w] = target.dims();
    let r = window / 2;
    let wp = w + 2 * r;
    let padded = reference.pad([(r, r), (r, r)], PadMode::Constant(0.0)); // [B, C, H+2r, W+2r]
    let target_rows = target.permute([0, 2, 3, 1]).reshape([b * h, w, c]); // [B*H, W, C]
    let rows: Vec<Tensor<4>> = (0..window)
        .map(|ky| {
            let reference_rows = padded
                .clone()
                .slice([0..b, 0..c, ky..ky + h, 0..wp])
                .permute([0, 2, 1, 3])
                .reshape([b * h, c, wp]); // [B*H, C, W+2r]
            target_rows
                .clone()
                .matmul(reference_rows) // [B*H, W, W+2r]
                .reshape([b * h, w * wp])
                .pad([(0, w)], PadMode::Constant(0.0)) // rows of W+2r+1: diagonals first
                .reshape([b * h, w, wp + 1])
                .slice([0..b * h, 0..w, 0..window]) // [B*H, W, d]
                .reshape([b, h, w, window])
        })
        .collect();
    Tensor::cat(rows, 3).permute([0, 3, 1, 2]) // [B, d*d, H, W]
}

/// An identity sampling grid with a small horizontal shift, `[B, H, W, 2]`, corner-aligned.
fn shifted_grid(b: usize, h: usize, w: usize, device: &Device) -> Tensor<4> {
    let mut v = Vec::with_capacity(b * h * w * 2);
    for _ in 0..b {
        for y in 0..h {
            for x in 0..w {
                v.push(((x as f32 + 1.5) / (w as f32 - 1.0) - 0.5) * 2.0);
                v.push((y as f32 / (h as f32 - 1.0) - 0.5) * 2.0);
            }
        }
    }
    Tensor::from_data(TensorData::new(v, [b, h, w, 2]), device)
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
    let plain = open_device(backend).unwrap_or_else(|e| panic!("{e}"));
    let (b, h, w) = (a.batch, a.height, a.width);
    let mut report = Report {
        header: format!(
            "\"bench\":\"step_profile\",\"backend\":\"{}\",\"precision\":\"{}\",\"pose\":\"{}\",\"size\":\"{}\",\"height\":{h},\"width\":{w},\"batch\":{b}",
            a.backend, a.precision, a.pose, a.size
        ),
        json: a.json.clone(),
        only: a.only.clone(),
        warmup: a.warmup,
        reps: a.reps,
        phases: BTreeMap::new(),
        extra: BTreeMap::new(),
    };
    let t_start = Instant::now();

    // TFLOP/s sanity of the backend's matmul (f32, no autodiff).
    {
        let n = 4096;
        let x = Tensor::<2>::random([n, n], Distribution::Uniform(-1.0, 1.0), &plain);
        let y = Tensor::<2>::random([n, n], Distribution::Uniform(-1.0, 1.0), &plain);
        if let Some(ms) = report.time("matmul_4096", &plain, || {
            let _ = x.clone().matmul(y.clone());
        }) {
            let tflops = 2.0 * (n as f64).powi(3) / (ms * 1e-3) / 1e12;
            eprintln!("{:>24}: {tflops:.2} TFLOP/s", "matmul_4096");
            report.extra.insert("matmul_4096_tflops".into(), tflops);
        }
    }

    let (mut trainer, _) = Trainer::new(config.clone(), &plain).unwrap_or_else(|e| panic!("{e}"));
    let ad = trainer.device().clone();
    let _precision = precision::scope(config.run.precision);

    // The full step first: on a GPU its first run holds the JIT compilation (and
    // autotuning) of nearly every kernel the phases below use, and it is the number that
    // matters most if a run is cut short.
    let host = synthetic_batch(b, h, w);
    let mut last_loss = f64::NAN;
    report.time("step", &ad, || {
        let m = trainer
            .train_step(&host, 1e-4)
            .unwrap_or_else(|e| panic!("{e}"));
        last_loss = m.loss as f64;
    });
    report.extra.insert("last_loss".into(), last_loss);
    report.time("upload", &ad, || {
        let _ = host.to_device(&ad);
    });
    {
        // One prepared set of host buffers per run, so that no host copy is timed.
        let planes: Vec<&Vec<f32>> = host.frames.iter().chain(&host.frames_aug).collect();
        let shape = host.shape;
        let runs = a.warmup + a.reps;
        let mut as_f32: Vec<Vec<TensorData>> = (0..runs)
            .map(|_| {
                let data = |p: &&Vec<f32>| TensorData::new(p.to_vec(), shape);
                planes.iter().map(data).collect()
            })
            .collect();
        report.time("upload_frames_f32", &ad, || {
            for d in as_f32.pop().expect("a set per run") {
                let _ = Tensor::<4>::from_data(d, &ad);
            }
        });
        drop(as_f32);
        let bytes: Vec<Vec<u8>> = planes
            .iter()
            .map(|p| p.iter().map(|&x| (x * 255.0).round() as u8).collect())
            .collect();
        let mut as_u8: Vec<Vec<TensorData>> = (0..runs)
            .map(|_| {
                let data = |q: &Vec<u8>| TensorData::new(q.clone(), shape);
                bytes.iter().map(data).collect()
            })
            .collect();
        let u8_options = TensorCreationOptions::new(ad.clone()).with_dtype(DType::U8);
        report.time("upload_frames_u8", &ad, || {
            for d in as_u8.pop().expect("a set per run") {
                let _ = Tensor::<4, Int>::from_data(d, u8_options.clone()).float() / 255.0;
            }
        });
    }

    // Isolated ops at the step's shapes.
    {
        let conv = Conv2dConfig::new([64, 64], [3, 3])
            .with_padding(PaddingConfig2d::Explicit(1, 1, 1, 1))
            .init(&ad);
        let x = Tensor::<4>::random([b, 64, h / 4, w / 4], Distribution::Default, &ad);
        report.time("conv3x3_l1_fwd", &ad, || {
            let _ = precision::conv2d(&conv, x.clone().detach());
        });
        report.time("conv3x3_l1_fwd_bwd", &ad, || {
            let _ = precision::conv2d(&conv, x.clone().require_grad())
                .sum()
                .backward();
        });
    }
    {
        let src = Tensor::<4>::random([b, 3, h, w], Distribution::Default, &ad);
        let grid = shifted_grid(b, h, w, &ad);
        let options = || {
            GridSampleOptions::new(InterpolateMode::Bilinear)
                .with_padding_mode(GridSamplePaddingMode::Border)
                .with_align_corners(true)
        };
        report.time("grid_sample_fwd", &ad, || {
            let _ = src.clone().detach().grid_sample_2d(grid.clone(), options());
        });
        report.time("grid_sample_fwd_bwd", &ad, || {
            let _ = src
                .clone()
                .require_grad()
                .grid_sample_2d(grid.clone().require_grad(), options())
                .sum()
                .backward();
        });
        let y = Tensor::<4>::random([b, 3, h, w], Distribution::Default, &ad);
        report.time("ssim_fwd", &ad, || {
            let _ = ssim_loss(src.clone().detach(), y.clone()).expect("ssim");
        });
        report.time("ssim_fwd_bwd", &ad, || {
            let _ = ssim_loss(src.clone().require_grad(), y.clone())
                .expect("ssim")
                .mean()
                .backward();
        });
        let disps: Vec<Tensor<4>> = (1..4)
            .map(|s| Tensor::<4>::random([b, 1, h >> s, w >> s], Distribution::Default, &ad))
            .collect();
        report.time("upsample_fwd", &ad, || {
            for d in &disps {
                let _ = resize_bilinear(d.clone().detach(), [h, w], false).expect("resize");
            }
        });
        report.time("upsample_fwd_bwd", &ad, || {
            let total = disps
                .iter()
                .map(|d| {
                    resize_bilinear(d.clone().require_grad(), [h, w], false)
                        .expect("resize")
                        .mean()
                })
                .reduce(|x, y| x + y)
                .expect("three scales");
            let _ = total.backward();
        });
        let f = Tensor::<4>::random([b, 64, h / 2, w / 2], Distribution::Default, &ad);
        report.time("reflect_pad_fwd_bwd", &ad, || {
            let _ = f
                .clone()
                .require_grad()
                .pad([(1, 1), (1, 1)], PadMode::Reflect)
                .sum()
                .backward();
        });
    }

    let batch = host.to_device(&ad);
    let model = trainer.model();
    let frame0 = batch.frames_aug[0].clone();
    report.time("depth_fwd", &ad, || {
        let _ = model.depth.forward(frame0.clone()).expect("depth");
    });
    report.time("depth_fwd_bwd", &ad, || {
        let out = model.depth.forward(frame0.clone()).expect("depth");
        let [d0, d1, d2, d3] = out.disp;
        let _ = (d0.mean() + d1.mean() + d2.mean() + d3.mean()).backward();
    });

    // Both PoseNets on both sources, as the step runs them.
    let depth0 = {
        let out = model.depth.forward(frame0.clone().detach()).expect("depth");
        model.depth.depth(out.disp[0].clone()).depth.detach()
    };
    let scipad = ScipadPoseNetConfig::new()
        .with_size(config.model.model_size())
        .init(&ad)
        .expect("scipad posenet");
    let baseline = BaselinePoseNetConfig::new()
        .with_size(config.model.model_size())
        .init(&ad);
    let sources = [(1usize, SourceFrame::Previous), (2usize, SourceFrame::Next)];
    let scipad_pose = |with_backward: bool| {
        let mut total: Option<Tensor<1>> = None;
        for (i, which) in sources {
            let out = scipad
                .forward(ScipadPoseInput {
                    frame0: frame0.clone(),
                    source: batch.frames_aug[i].clone(),
                    source_frame: which,
                    depth0: depth0.clone(),
                    inv_k: batch.inv_k.clone(),
                })
                .expect("scipad pose");
            let s = out.pose.axisangle.sum() + out.pose.translation.sum();
            total = Some(match total {
                Some(t) => t + s,
                None => s,
            });
        }
        if with_backward {
            let _ = total.expect("two sources").backward();
        }
    };
    if let Some(frozen) = scipad.frozen.as_ref() {
        // One frame through the frozen ResNet-50 (the step runs it 4 times: query and
        // reference per source), then CAFFE's largest level (window 9 at H/4) on its features.
        report.time("pose_scipad_frozen_r50_fwd", &ad, || {
            let _ = frozen.forward(frame0.clone()).expect("frozen branch");
        });
        let fq = frozen.forward(frame0.clone()).expect("frozen branch");
        let fr = frozen
            .forward(batch.frames_aug[2].clone())
            .expect("frozen branch");
        let window = ScipadPoseNetConfig::new().windows[0];
        report.time("pose_scipad_caffe_l1_fwd", &ad, || {
            let _ = caffe(fq[0].clone().inner(), fr[0].clone().inner(), window).expect("caffe");
        });
        let (q, r) = (fq[0].clone().inner(), fr[0].clone().inner());
        let plain_device = q.device();
        report.time("pose_scipad_caffe_l1_affinity_fwd", &plain_device, || {
            let _ = window_affinity(q.clone(), r.clone(), window).expect("affinity");
        });
        if report
            .time(
                "pose_scipad_caffe_l1_affinity_matmul_fwd",
                &plain_device,
                || {
                    let _ = affinity_by_row_matmul(q.clone(), r.clone(), window);
                },
            )
            .is_some()
        {
            let sliced = window_affinity(q.clone(), r.clone(), window).expect("affinity");
            let diff: f32 = (affinity_by_row_matmul(q.clone(), r.clone(), window) - sliced)
                .abs()
                .max()
                .into_scalar();
            eprintln!("{:>24}: {diff:e}", "matmul affinity max |diff|");
            report.extra.insert(
                "caffe_l1_affinity_matmul_max_abs_diff_1e6".into(),
                diff as f64 * 1e6,
            );
        }
    }
    report.time("pose_scipad_fwd", &ad, || scipad_pose(false));
    report.time("pose_scipad_fwd_bwd", &ad, || scipad_pose(true));
    let baseline_pose = |with_backward: bool| {
        let p = baseline
            .forward_pair(batch.frames_aug[1].clone(), frame0.clone())
            .expect("baseline pose");
        let n = baseline
            .forward_pair(frame0.clone(), batch.frames_aug[2].clone())
            .expect("baseline pose");
        let total =
            p.axisangle.sum() + p.translation.sum() + n.axisangle.sum() + n.translation.sum();
        if with_backward {
            let _ = total.backward();
        }
    };
    report.time("pose_baseline_fwd", &ad, || baseline_pose(false));
    report.time("pose_baseline_fwd_bwd", &ad, || baseline_pose(true));

    // The objective from fixed network outputs.
    let step_fn = TrainStep::from_config(&config);
    let scales = step_fn.loss.num_scales;
    let disparities: Vec<Tensor<4>> = (0..scales)
        .map(|s| {
            Tensor::<4>::random(
                [b, 1, h >> s, w >> s],
                Distribution::Uniform(0.05, 0.5),
                &ad,
            )
        })
        .collect();
    let axisangle = Tensor::<2>::random([b, 3], Distribution::Uniform(-0.01, 0.01), &ad);
    let translation = Tensor::<2>::random([b, 3], Distribution::Uniform(-0.05, 0.05), &ad);
    let objective = |with_backward: bool| {
        let disparities = disparities
            .iter()
            .map(|d| d.clone().require_grad())
            .collect();
        let (aa, tr) = (
            axisangle.clone().require_grad(),
            translation.clone().require_grad(),
        );
        let transforms = vec![
            transformation_from_parameters(aa.clone(), tr.clone(), true),
            transformation_from_parameters(aa, tr, false),
        ];
        let out = step_fn
            .loss
            .compute(LossInputs {
                target: batch.frames[0].clone(),
                target_pyramid: None,
                sources: vec![batch.frames[1].clone(), batch.frames[2].clone()],
                disparities,
                k: batch.k.clone(),
                inv_k: batch.inv_k.clone(),
                transforms,
            })
            .expect("objective");
        if with_backward {
            let _ = out.total.backward();
        }
    };
    report.time("objective_fwd", &ad, || objective(false));
    report.time("objective_fwd_bwd", &ad, || objective(true));

    if let Some(u) = ad.memory_pool_usage() {
        report.extra.insert(
            "device_pool_reserved_mib".into(),
            u.bytes_reserved as f64 / 1048576.0,
        );
    }
    report
        .extra
        .insert("total_s".into(), t_start.elapsed().as_secs_f64());
    report.write();
    println!("{}", report.line());
}
