//! Does the photometric objective pin depth down on the synthetic set?
//!
//! Everything goes through the trainer's own path: the synthetic set is read back by
//! `open_training_data` (K from the calibration, scaled to the training size), the frames are
//! warped with `scipad_geometry::warp::reproject` and compared with
//! `scipad_objective::photometric::reprojection_error` (SSIM 0.85 + L1 0.15, per-pixel minimum
//! over the two sources), and the true motion is `T_src←tgt = inv(T_w_src) · T_w_tgt` from
//! `poses_cam2.txt`. Three questions, each printed and asserted:
//! 1. Conventions: the true depth and motion must explain the frames far better than the
//!    identity, a constant depth, or the depth ×2 / ×0.5, and better than the depth scaled
//!    by 0.8-1.25 or K with its principal point moved by 1 px; a horizontally flipped sample
//!    (frames, K as the loader flips it, mirrored motion) must be explained as well as the
//!    plain one.
//! 2. Information: a plane sweep (the per-pixel minimum of the photometric error over 64 depth
//!    planes) must land near the true depth, i.e. the frames constrain depth per pixel.
//! 3. Identifiability: a free depth map optimised under the true motion (Adam on log-depth,
//!    coarse to fine at 1/8, 1/4, 1/2, 1 of the size, the objective's own smoothness) reaches
//!    a *lower* photometric error than the truth, both from a flat start (far from the
//!    truth) and from the truth (staying near it). So the per-pixel objective alone does not
//!    single the truth out, and a free map's depth error is no evidence about the data: the
//!    depth network's own prior has to do that part.

use burn::tensor::{Device, Tensor, TensorData};
use scipad_data::depth_png::read_depth_png;
use scipad_data::snippet::{scaled_k, Sample};
use scipad_eval::depth::evaluate_depth_map;
use scipad_geometry::warp::{reproject, MONODEPTH2_ALIGN_CORNERS};
use scipad_objective::loss::LossInputs;
use scipad_objective::photometric::{reprojection_error, PhotometricWeights};
use scipad_synth::output::poses_cam2_path;
use scipad_synth::{generate, SynthOptions, Texture};
use scipad_train::backend::open_device;
use scipad_train::batch::{invert_4x4, HostBatch};
use scipad_train::config::BackendKind;
use scipad_train::probe::ground_truth_path;
use scipad_train::step::TrainStep;
use scipad_train::trainer::open_training_data;
use scipad_train::TrainConfig;

type M4 = [[f32; 4]; 4];
const H: usize = 64;
const W: usize = 192;

fn mul(a: &M4, b: &M4) -> M4 {
    let mut c = [[0f32; 4]; 4];
    for r in 0..4 {
        for k in 0..4 {
            c[r][k] = (0..4).map(|i| a[r][i] * b[i][k]).sum();
        }
    }
    c
}

fn read_poses(path: &std::path::Path) -> Vec<M4> {
    std::fs::read_to_string(path)
        .unwrap()
        .lines()
        .map(|l| {
            let v: Vec<f32> = l.split_whitespace().map(|x| x.parse().unwrap()).collect();
            let mut m = [[0f32; 4]; 4];
            for r in 0..3 {
                m[r].copy_from_slice(&v[4 * r..4 * r + 4]);
            }
            m[3][3] = 1.0;
            m
        })
        .collect()
}

/// The x-mirror `F = diag(-1, 1, 1, 1)`: a flipped image sees the motion `F · T · F`.
fn mirrored(m: &M4) -> M4 {
    let f: M4 = [
        [-1.0, 0.0, 0.0, 0.0],
        [0.0, 1.0, 0.0, 0.0],
        [0.0, 0.0, 1.0, 0.0],
        [0.0, 0.0, 0.0, 1.0],
    ];
    mul(&f, &mul(m, &f))
}

/// One analysed set: samples as the trainer loads them, with their ground truth.
struct Set {
    _dir: tempfile::TempDir,
    samples: Vec<Sample>,
    /// Per sample, the true `T_src←tgt` for offsets -1 and +1.
    motion: Vec<[M4; 2]>,
    /// GT depth, `[B·H·W]`, 0 = invalid (sky).
    gt: Vec<f32>,
    /// Normalised intrinsics of the snippets (for the flip check).
    intrinsics: scipad_data::dataset::NormalisedIntrinsics,
}

fn make_set(texture: Texture, samples: usize) -> Set {
    let dir = tempfile::tempdir().unwrap();
    let mut synth = SynthOptions::new(dir.path());
    synth.drives = 1;
    synth.frames_per_drive = samples + 2;
    synth.size = Some((W, H));
    synth.texture = texture;
    generate(&synth, &|_, _| {}).unwrap();
    let config = TrainConfig::load(
        None,
        &[
            format!("data.path={:?}", dir.path().display().to_string()),
            "data.intrinsics=calibration".into(),
            "data.augment=false".into(),
            format!("data.height={H}"),
            format!("data.width={W}"),
        ],
    )
    .unwrap();
    let loader = open_training_data(&config).unwrap();
    let loaded: Vec<Sample> = (0..samples).map(|i| loader.load(i).unwrap()).collect();
    let intrinsics = loader.dataset().snippet(0).unwrap().intrinsics;
    let poses = read_poses(&poses_cam2_path(dir.path(), 0));
    let mut motion = Vec::new();
    let mut gt = Vec::new();
    for s in &loaded {
        assert_eq!(s.offsets, vec![0, -1, 1], "{}", s.id);
        let t: usize = s.id.split_whitespace().nth(1).unwrap().parse().unwrap();
        let rel = |src: usize| mul(&invert_4x4(&poses[src]).unwrap(), &poses[t]);
        motion.push([rel(t - 1), rel(t + 1)]);
        gt.extend(
            read_depth_png(ground_truth_path(dir.path(), &s.id).unwrap())
                .unwrap()
                .data,
        );
    }
    Set {
        _dir: dir,
        samples: loaded,
        motion,
        gt,
        intrinsics,
    }
}

/// `[B, 4, 4]` per source offset from per-sample matrices.
fn transforms(motion: &[[M4; 2]], device: &Device) -> Vec<Tensor<3>> {
    (0..2)
        .map(|o| {
            let flat: Vec<f32> = motion.iter().flat_map(|m| m[o].concat()).collect();
            Tensor::from_data(TensorData::new(flat, [motion.len(), 4, 4]), device)
        })
        .collect()
}

fn identity_motion(n: usize) -> Vec<[M4; 2]> {
    let mut i = [[0f32; 4]; 4];
    for (r, row) in i.iter_mut().enumerate() {
        row[r] = 1.0;
    }
    vec![[i, i]; n]
}

/// Per-pixel photometric error of `depth` under `motion`: the minimum over the two sources of
/// the trainer's reprojection error, `[B·H·W]` on the host.
fn error_map(batch: &HostBatch, depth: &[f32], motion: &[[M4; 2]], device: &Device) -> Vec<f32> {
    let b = batch.to_device(device);
    let n = batch.shape[0];
    let depth = Tensor::<4>::from_data(TensorData::new(depth.to_vec(), [n, 1, H, W]), device);
    let errors: Vec<Tensor<4>> = b.frames[1..]
        .iter()
        .zip(transforms(motion, device))
        .map(|(source, t)| {
            let warped = reproject(
                source.clone(),
                depth.clone(),
                b.inv_k.clone(),
                b.k.clone(),
                t,
                MONODEPTH2_ALIGN_CORNERS,
            )
            .unwrap();
            reprojection_error(warped, b.frames[0].clone(), PhotometricWeights::default()).unwrap()
        })
        .collect();
    let min = errors[0].clone().min_pair(errors[1].clone());
    min.into_data().iter::<f32>().collect()
}

fn mean(v: &[f32]) -> f64 {
    v.iter().map(|&x| x as f64).sum::<f64>() / v.len() as f64
}

/// Mean photometric error over the pixels with ground truth (sky is not judged).
fn photometric(
    batch: &HostBatch,
    depth: &[f32],
    motion: &[[M4; 2]],
    set: &Set,
    device: &Device,
) -> f64 {
    let e = error_map(batch, depth, motion, device);
    let judged: Vec<f32> = e
        .iter()
        .zip(&set.gt)
        .filter(|(_, &g)| g > 0.0)
        .map(|(&e, _)| e)
        .collect();
    mean(&judged)
}

/// The ground truth as the depth a warp needs: sky (0) at 100 m.
fn gt_depth(set: &Set) -> Vec<f32> {
    set.gt
        .iter()
        .map(|&d| if d > 0.0 { d } else { 100.0 })
        .collect()
}

/// Abs Rel per image, averaged, without and with median scaling.
fn abs_rel(set: &Set, pred: &[f32]) -> (f64, f64) {
    let n = set.samples.len();
    let (mut raw, mut scaled) = (0.0, 0.0);
    for i in 0..n {
        let r = i * H * W..(i + 1) * H * W;
        raw += evaluate_depth_map(&pred[r.clone()], &set.gt[r.clone()], None, false)
            .unwrap()
            .0
            .abs_rel;
        scaled += evaluate_depth_map(&pred[r.clone()], &set.gt[r], None, true)
            .unwrap()
            .0
            .abs_rel;
    }
    (raw / n as f64, scaled / n as f64)
}

/// Box-filters a `[B·H·W]` map over `(2r+1)²` pixels (clamped at the borders).
fn box_filter(v: &[f32], r: usize) -> Vec<f32> {
    let mut out = vec![0f32; v.len()];
    for (img, o) in v.chunks(H * W).zip(out.chunks_mut(H * W)) {
        for y in 0..H {
            for x in 0..W {
                let (mut s, mut c) = (0f32, 0f32);
                for yy in y.saturating_sub(r)..(y + r + 1).min(H) {
                    for xx in x.saturating_sub(r)..(x + r + 1).min(W) {
                        s += img[yy * W + xx];
                        c += 1.0;
                    }
                }
                o[y * W + x] = s / c;
            }
        }
    }
    out
}

/// Plane sweep: per pixel, the depth (of 64 planes, log-spaced 1-100 m) with the least
/// photometric error, raw and with the error box-filtered over 5×5 pixels.
fn plane_sweep(batch: &HostBatch, set: &Set, device: &Device) -> (Vec<f32>, Vec<f32>) {
    let n = set.gt.len();
    let planes: Vec<f32> = (0..64).map(|i| 100f32.powf(i as f32 / 63.0)).collect();
    let mut best = vec![(f32::MAX, 0f32); n];
    let mut best_box = vec![(f32::MAX, 0f32); n];
    for &d in &planes {
        let e = error_map(batch, &vec![d; n], &set.motion, device);
        let eb = box_filter(&e, 2);
        for i in 0..n {
            if e[i] < best[i].0 {
                best[i] = (e[i], d);
            }
            if eb[i] < best_box[i].0 {
                best_box[i] = (eb[i], d);
            }
        }
    }
    (
        best.iter().map(|b| b.1).collect(),
        best_box.iter().map(|b| b.1).collect(),
    )
}

/// A free depth map optimised under the true motion with the trainer's objective (one
/// scale, no auto-masking, its smoothness weight), coarse to fine: Adam on log-depth at 1/8
/// of the size, the result upsampled (nearest) to 1/4, and so on to full size. The
/// objective upsamples the coarse disparity bilinearly itself, as it does for the networks'
/// coarse scales. Starts flat at 10 m. Returns the full-size depth and its photometric loss.
fn optimise_free_depth(
    batch: &HostBatch,
    set: &Set,
    config: &TrainConfig,
    device: &Device,
    steps_per_level: usize,
    init: Option<&[f32]>,
) -> (Vec<f32>, f32) {
    let ad = device.clone().autodiff();
    let b_ad = batch.to_device(&ad);
    let tf = transforms(&set.motion, &ad);
    let step = TrainStep::from_config(config);
    let (min_d, max_d) = (config.model.min_depth, config.model.max_depth);
    let n = batch.shape[0];
    let (mut log_depth, top) = match init {
        Some(d) => (d.iter().map(|x| x.ln()).collect::<Vec<f32>>(), 0),
        None => (vec![10f32.ln(); n * (H / 8) * (W / 8)], 3),
    };
    let mut last = 0f32;
    for level in (0..=top).rev() {
        let (h, w) = (H >> level, W >> level);
        if level < top {
            // Nearest upsampling ×2 of the previous level.
            let (ph, pw) = (h / 2, w / 2);
            let prev = log_depth;
            log_depth = vec![0f32; n * h * w];
            for b in 0..n {
                for y in 0..h {
                    for x in 0..w {
                        log_depth[(b * h + y) * w + x] = prev[(b * ph + y / 2) * pw + x / 2];
                    }
                }
            }
        }
        let (mut m, mut v) = (vec![0f32; log_depth.len()], vec![0f32; log_depth.len()]);
        let (lr, b1, b2) = (0.05f32, 0.9f32, 0.999f32);
        for t in 1..=steps_per_level {
            let p = Tensor::<4>::from_data(TensorData::new(log_depth.clone(), [n, 1, h, w]), &ad)
                .require_grad();
            // Sigmoid disparity of depth e^p, as the objective expects.
            let disp = p
                .clone()
                .neg()
                .exp()
                .sub_scalar(1.0 / max_d)
                .div_scalar(1.0 / min_d - 1.0 / max_d);
            let out = step
                .loss
                .clone()
                .with_num_scales(1)
                .with_automask(false)
                .compute(LossInputs {
                    target: b_ad.frames[0].clone(),
                    target_pyramid: None,
                    sources: vec![b_ad.frames[1].clone(), b_ad.frames[2].clone()],
                    disparities: vec![disp],
                    k: b_ad.k.clone(),
                    inv_k: b_ad.inv_k.clone(),
                    transforms: tf.clone(),
                })
                .unwrap();
            last = out.photometric.clone().into_scalar();
            let grads = out.total.backward();
            let g: Vec<f32> = p.grad(&grads).unwrap().into_data().iter::<f32>().collect();
            let (c1, c2) = (1.0 - b1.powi(t as i32), 1.0 - b2.powi(t as i32));
            for i in 0..log_depth.len() {
                m[i] = b1 * m[i] + (1.0 - b1) * g[i];
                v[i] = b2 * v[i] + (1.0 - b2) * g[i] * g[i];
                let upd = lr * (m[i] / c1) / ((v[i] / c2).sqrt() + 1e-8);
                log_depth[i] = (log_depth[i] - upd).clamp((0.5f32).ln(), (100f32).ln());
            }
        }
    }
    (log_depth.iter().map(|x| x.exp()).collect(), last)
}

/// `batch` with the principal point of every K moved by `(dcx, dcy)` pixels (K and K⁻¹).
fn with_k_offset(batch: &HostBatch, dcx: f32, dcy: f32) -> HostBatch {
    let mut b = batch.clone();
    for i in 0..b.shape[0] {
        let k = &mut b.k[16 * i..16 * (i + 1)];
        k[2] += dcx;
        k[6] += dcy;
        let mut m = [[0f32; 4]; 4];
        for r in 0..4 {
            m[r].copy_from_slice(&k[4 * r..4 * r + 4]);
        }
        b.inv_k[16 * i..16 * (i + 1)].copy_from_slice(&invert_4x4(&m).unwrap().concat());
    }
    b
}

struct Report {
    truth: f64,
    identity: f64,
    constant: f64,
    doubled: f64,
    halved: f64,
    /// Photometric of the depth scaled by 0.8 .. 1.25 (truth at index 3).
    scale_scan: Vec<(f32, f64)>,
    /// Photometric with the principal point moved by ±0.5 / ±1 px (truth: 0).
    k_scan: Vec<((f32, f32), f64)>,
    flipped_loader: f64,
    flipped_old: f64,
    sweep: (f64, f64),
    sweep_photometric: f64,
    sweep_box: (f64, f64),
    free: (f64, f64),
    free_photometric: f64,
    from_truth: (f64, f64),
    from_truth_photometric: f64,
    flat: (f64, f64),
}

fn analyse(texture: Texture, label: &str, samples: usize) -> Report {
    let set = make_set(texture, samples);
    let device = open_device(BackendKind::Flex).unwrap();
    let batch = HostBatch::from_samples(&set.samples).unwrap();
    let gt = gt_depth(&set);
    let n = set.samples.len();
    let judged = |b: &HostBatch, d: &[f32]| photometric(b, d, &set.motion, &set, &device);

    // 1. Conventions.
    let truth = judged(&batch, &gt);
    let identity = photometric(&batch, &gt, &identity_motion(n), &set, &device);
    let mut valid: Vec<f32> = set.gt.iter().copied().filter(|&d| d > 0.0).collect();
    valid.sort_by(f32::total_cmp);
    let median = valid[valid.len() / 2];
    let constant = judged(&batch, &vec![median; gt.len()]);
    let scaled = |f: f32| -> Vec<f32> { gt.iter().map(|d| d * f).collect() };
    let doubled = judged(&batch, &scaled(2.0));
    let halved = judged(&batch, &scaled(0.5));
    let scale_scan: Vec<(f32, f64)> = [0.8f32, 0.9, 0.95, 1.0, 1.05, 1.1, 1.25]
        .iter()
        .map(|&f| (f, judged(&batch, &scaled(f))))
        .collect();
    let k_scan: Vec<((f32, f32), f64)> = [
        (0.0f32, 0.0f32),
        (-1.0, 0.0),
        (-0.5, 0.0),
        (0.5, 0.0),
        (1.0, 0.0),
        (0.0, -1.0),
        (0.0, -0.5),
        (0.0, 0.5),
        (0.0, 1.0),
    ]
    .iter()
    .map(|&o| (o, judged(&with_k_offset(&batch, o.0, o.1), &gt)))
    .collect();

    // The flip: frames mirrored, K as the loader gives it for a flipped sample, motion
    // mirrored (F·T·F), GT mirrored; and the same with the old `cx' = W - cx`.
    let flip_map = |v: &[f32]| -> Vec<f32> {
        let mut out = vec![0f32; v.len()];
        for (src, dst) in v.chunks(W).zip(out.chunks_mut(W)) {
            for x in 0..W {
                dst[x] = src[W - 1 - x];
            }
        }
        out
    };
    let flipped_samples = |k: M4| -> Vec<Sample> {
        set.samples
            .iter()
            .map(|s| Sample {
                frames: s.frames.iter().map(|f| f.flipped_horizontally()).collect(),
                frames_aug: s
                    .frames_aug
                    .iter()
                    .map(|f| f.flipped_horizontally())
                    .collect(),
                k,
                flipped: true,
                ..s.clone()
            })
            .collect()
    };
    let flipped_set = Set {
        _dir: tempfile::tempdir().unwrap(),
        samples: Vec::new(),
        motion: set
            .motion
            .iter()
            .map(|m| [mirrored(&m[0]), mirrored(&m[1])])
            .collect(),
        gt: flip_map(&set.gt),
        intrinsics: set.intrinsics,
    };
    let gt_flipped = flip_map(&gt);
    let flipped_with = |k: M4| {
        photometric(
            &HostBatch::from_samples(&flipped_samples(k)).unwrap(),
            &gt_flipped,
            &flipped_set.motion,
            &flipped_set,
            &device,
        )
    };
    let flipped_loader = flipped_with(scaled_k(&set.intrinsics, W as u32, H as u32, true));
    let mut old_k = scaled_k(&set.intrinsics, W as u32, H as u32, false);
    old_k[0][2] = W as f32 - old_k[0][2];
    let flipped_old = flipped_with(old_k);

    // 2. Plane sweep.
    let (sweep_depth, sweep_box_depth) = plane_sweep(&batch, &set, &device);
    let sweep = abs_rel(&set, &sweep_depth);
    let sweep_photometric = judged(&batch, &sweep_depth);
    let sweep_box = abs_rel(&set, &sweep_box_depth);

    // 3. Free depth: coarse to fine from a flat 10 m, and from the truth.
    let config = TrainConfig::load(None, &[]).unwrap();
    let (free_depth, _) = optimise_free_depth(&batch, &set, &config, &device, 30, None);
    let free = abs_rel(&set, &free_depth);
    let free_photometric = judged(&batch, &free_depth);
    let (near_truth, _) = optimise_free_depth(&batch, &set, &config, &device, 30, Some(&gt));
    let from_truth = abs_rel(&set, &near_truth);
    let from_truth_photometric = judged(&batch, &near_truth);
    let flat = abs_rel(&set, &vec![10.0; gt.len()]);

    let r = Report {
        truth,
        identity,
        constant,
        doubled,
        halved,
        scale_scan,
        k_scan,
        flipped_loader,
        flipped_old,
        sweep,
        sweep_photometric,
        sweep_box,
        free,
        free_photometric,
        from_truth,
        from_truth_photometric,
        flat,
    };
    eprintln!(
        "[{label}] photometric on GT pixels: truth {:.4}, identity motion {:.4}, constant {median:.1} m {:.4}, \
         depth x2 {:.4}, x0.5 {:.4}",
        r.truth, r.identity, r.constant, r.doubled, r.halved
    );
    eprintln!("[{label}] depth scale scan: {:?}", r.scale_scan);
    eprintln!(
        "[{label}] principal point offset scan (dcx, dcy): {:?}",
        r.k_scan
    );
    eprintln!(
        "[{label}] flipped snippet: loader's K {:.4}, old cx' = W - cx {:.4} (unflipped {:.4})",
        r.flipped_loader, r.flipped_old, r.truth
    );
    eprintln!(
        "[{label}] abs rel raw / median-scaled (photometric on GT pixels): plane sweep {:.3} / {:.3} ({:.4}), \
         5x5-aggregated sweep {:.3} / {:.3}, free depth coarse-to-fine {:.3} / {:.3} ({:.4}), \
         free depth started at the truth {:.3} / {:.3} ({:.4}), flat 10 m {:.3} / {:.3}",
        r.sweep.0,
        r.sweep.1,
        r.sweep_photometric,
        r.sweep_box.0,
        r.sweep_box.1,
        r.free.0,
        r.free.1,
        r.free_photometric,
        r.from_truth.0,
        r.from_truth.1,
        r.from_truth_photometric,
        r.flat.0,
        r.flat.1
    );
    r
}

/// Measured (2 snippets, 64x192, flex): rich textures: truth 0.0157, identity 0.133,
/// constant 0.075, x2 0.076, x0.5 0.127; the scans are minimal at scale 1 and offset 0;
/// flipped 0.0157 (old K 0.0162); plane sweep 0.243 (5x5: 0.185); free depth from flat
/// 0.435 at photometric 0.0100, from the truth 0.137 at 0.0058. Smooth textures: sweep
/// 0.301 (5x5: 0.251), free depth 0.490.
#[test]
fn the_true_depth_is_the_photometric_optimum_but_not_the_only_one() {
    let r = analyse(Texture::Rich, "rich", 2);
    // 1. The conventions: the truth explains the frames far better than anything wrong,
    // and every small change of depth scale or principal point makes it worse.
    for (what, e) in [
        ("the identity motion", r.identity),
        ("a constant depth", r.constant),
        ("the depth x2", r.doubled),
        ("the depth x0.5", r.halved),
    ] {
        assert!(r.truth < 0.5 * e, "truth {:.4} vs {what} {e:.4}", r.truth);
    }
    let best_scale = r
        .scale_scan
        .iter()
        .min_by(|a, b| a.1.total_cmp(&b.1))
        .unwrap();
    assert_eq!(best_scale.0, 1.0, "depth scale scan {:?}", r.scale_scan);
    for &((dcx, dcy), e) in &r.k_scan {
        if dcx.abs() == 1.0 || dcy.abs() == 1.0 {
            assert!(
                e > 1.01 * r.truth,
                "principal point moved by ({dcx}, {dcy}) px: {e:.5} vs {:.5}",
                r.truth
            );
        }
    }
    // A flipped snippet with the loader's K is explained exactly as well as the plain one;
    // the old `cx' = W - cx` was 1 px off.
    assert!(
        (r.flipped_loader - r.truth).abs() < 0.005 * r.truth,
        "flipped {:.5} vs {:.5}",
        r.flipped_loader,
        r.truth
    );
    assert!(
        r.flipped_old > 1.02 * r.truth,
        "old flip K {:.5} vs {:.5}",
        r.flipped_old,
        r.truth
    );
    // 2. The frames constrain depth per pixel: the plane sweep's winners sit near the truth.
    assert!(
        r.sweep.0 < 0.3 && r.sweep_box.0 < 0.22,
        "plane sweep {:?}, 5x5 {:?}",
        r.sweep,
        r.sweep_box
    );
    assert!(
        r.sweep.0 < 0.6 * r.flat.0,
        "plane sweep {:?} vs flat {:?}",
        r.sweep,
        r.flat
    );
    // 3. But a free per-pixel map finds lower photometric errors than the truth's, away from
    // it from a flat start and right next to it from the truth: without a prior (the
    // networks' smoothness) the per-pixel objective does not single the truth out, so a
    // free map's depth error says nothing about the data.
    assert!(r.free_photometric < r.truth && r.from_truth_photometric < 0.6 * r.truth);
    assert!(r.from_truth.0 < 0.2, "from the truth: {:?}", r.from_truth);
    assert!(
        r.free.0 < r.flat.0,
        "free {:?} vs flat {:?}",
        r.free,
        r.flat
    );
}

#[test]
#[ignore = "the smooth-texture comparison (prints): cargo test --test depth_signal -- --ignored"]
fn smooth_textures() {
    let r = analyse(Texture::Smooth, "smooth", 2);
    assert!(r.truth < 0.5 * r.identity && r.truth < 0.5 * r.constant);
}
