//! Cross-check of the odometry metrics against an independent Python implementation
//! (`tests/python/odometry_crosscheck.py`: evo's Umeyama alignment, APE and RPE, and a numpy
//! port of the KITTI devkit's segment errors and of Monodepth2's snippet ATE), on perturbed
//! synthetic trajectories and, when present, KITTI 09 and 10. Agreement to 1e-6 relative.
//!
//! Needs `python3` with `numpy` and `evo` (`pip install evo numpy`). Without them the test
//! prints "skipped: ..." and passes, unless `SCIPAD_REQUIRE_PY` is set, when it fails.

#![allow(clippy::needless_range_loop)] // index loops over 3x3 matrices read clearest

use std::path::{Path, PathBuf};
use std::process::Command;

use scipad_eval::odometry::{
    axis_angle, evaluate_odometry, read_kitti_poses, snippet, svd3, write_kitti_poses, Alignment,
    Pose, Similarity,
};
use serde_json::Value;

const POSES_DIR: &str = concat!(
    env!("CARGO_MANIFEST_DIR"),
    "/../../../shared/data/kitti/poses"
);
const SCRIPT: &str = concat!(
    env!("CARGO_MANIFEST_DIR"),
    "/tests/python/odometry_crosscheck.py"
);
const REL_TOL: f64 = 1e-6;

struct Rng(u64);
impl Rng {
    fn next_f64(&mut self) -> f64 {
        self.0 = self.0.wrapping_add(0x9e37_79b9_7f4a_7c15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
        z ^= z >> 31;
        (z >> 11) as f64 / (1u64 << 53) as f64 * 2.0 - 1.0
    }
}

fn rot(a: [[f64; 3]; 3], b: [[f64; 3]; 3]) -> [[f64; 3]; 3] {
    Pose::new(a, [0.0; 3])
        .compose(&Pose::new(b, [0.0; 3]))
        .rotation
}

/// The nearest rotation (`U Vᵀ`), so that long chains stay in SO(3) for evo's checks
/// (KITTI's own rotations are orthonormal only to ~1e-7, which chaining would amplify).
fn orthonormal(r: [[f64; 3]; 3]) -> [[f64; 3]; 3] {
    let (u, _, v) = svd3(&r);
    std::array::from_fn(|i| std::array::from_fn(|j| (0..3).map(|k| u[i][k] * v[j][k]).sum()))
}

/// A random drive: forward 0.5–1.5 m a frame, random yaw/pitch/roll rates.
fn random_drive(n: usize, seed: u64) -> Vec<Pose> {
    let mut rng = Rng(seed);
    let mut poses = vec![Pose::IDENTITY];
    for k in 1..n {
        let yaw = axis_angle([0.0, 1.0, 0.0], 0.05 * rng.next_f64());
        let pitch = axis_angle([1.0, 0.0, 0.0], 0.01 * rng.next_f64());
        let roll = axis_angle([0.0, 0.0, 1.0], 0.01 * rng.next_f64());
        let step = Pose::new(
            rot(rot(yaw, pitch), roll),
            [
                0.05 * rng.next_f64(),
                0.02 * rng.next_f64(),
                1.0 + 0.5 * rng.next_f64(),
            ],
        );
        let next = poses[k - 1].compose(&step);
        poses.push(next);
    }
    poses
}

/// Re-chains the frame-to-frame motions with rotation noise, translation scale noise and
/// offsets (every step gets a rotation error of 1–3 mrad), then moves the whole result by a
/// similarity.
fn perturb(poses: &[Pose], seed: u64, sim: &Similarity) -> Vec<Pose> {
    let mut rng = Rng(seed);
    let mut out = vec![poses[0]];
    for k in 1..poses.len() {
        let rel = poses[k - 1].relative_to(&poses[k]);
        let axis = [rng.next_f64(), rng.next_f64(), rng.next_f64()];
        let noise = axis_angle(axis, 2e-3 * (1.0 + 0.5 * rng.next_f64()));
        let s = 1.0 + 0.03 * rng.next_f64();
        let t = std::array::from_fn(|i| rel.translation[i] * s + 0.02 * rng.next_f64());
        let next = out[k - 1].compose(&Pose::new(orthonormal(rot(noise, rel.rotation)), t));
        out.push(next);
    }
    let rigid = Pose::new(sim.rotation, sim.translation);
    out.iter()
        .map(|p| rigid.compose(&Pose::new(p.rotation, p.translation.map(|v| v * sim.scale))))
        .collect()
}

/// Whether python3 with numpy and evo is there; the reason when it is not.
fn python_missing() -> Option<String> {
    let out = Command::new("python3")
        .args([
            "-c",
            "import numpy, evo.core.geometry, evo.core.metrics, evo.core.trajectory",
        ])
        .output();
    match out {
        Err(e) => Some(format!("cannot run python3 ({e})")),
        Ok(o) if !o.status.success() => Some(format!(
            "python3 lacks numpy or evo: {}",
            String::from_utf8_lossy(&o.stderr)
                .lines()
                .last()
                .unwrap_or("")
        )),
        Ok(_) => None,
    }
}

#[derive(Default)]
struct Worst {
    rel: f64,
    what: String,
    compared: usize,
}

impl Worst {
    /// Checks `|ours − theirs| ≤ REL_TOL · max(|ours|, |theirs|, floor)`.
    fn check(&mut self, what: &str, ours: f64, theirs: f64, floor: f64) {
        let denom = ours.abs().max(theirs.abs()).max(floor);
        let rel = (ours - theirs).abs() / denom;
        assert!(
            rel <= REL_TOL,
            "{what}: rust {ours} vs python {theirs} (relative {rel:.3e})"
        );
        self.compared += 1;
        if rel > self.rel {
            self.rel = rel;
            self.what = what.to_string();
        }
    }
}

fn num(v: &Value, key: &str) -> f64 {
    v[key]
        .as_f64()
        .unwrap_or_else(|| panic!("python output lacks {key}: {v}"))
}

fn run_python(gt_path: &Path, pred_path: &Path, align: Alignment) -> Value {
    let out = Command::new("python3")
        .arg(SCRIPT)
        .arg(gt_path)
        .arg(pred_path)
        .arg(align.as_str())
        .output()
        .expect("python3 runs");
    assert!(
        out.status.success(),
        "{SCRIPT} {} {} {align} failed:\n{}",
        gt_path.display(),
        pred_path.display(),
        String::from_utf8_lossy(&out.stderr)
    );
    serde_json::from_slice(&out.stdout).expect("python prints JSON")
}

/// `exact_rotations`: whether every rotation is orthonormal to rounding; only then is evo's
/// RPE angle (scipy's log, which projects onto SO(3)) expected to equal the devkit's acos.
fn cross_check(
    name: &str,
    gt: &[Pose],
    pred: &[Pose],
    exact_rotations: bool,
    dir: &Path,
    worst: &mut Worst,
) {
    let gt_path = dir.join(format!("{name}_gt.txt"));
    let pred_path = dir.join(format!("{name}_pred.txt"));
    write_kitti_poses(&gt_path, gt).unwrap();
    write_kitti_poses(&pred_path, pred).unwrap();
    // What python reads is exactly what we evaluate.
    let (gt, pred) = (
        read_kitti_poses(&gt_path).unwrap(),
        read_kitti_poses(&pred_path).unwrap(),
    );
    for align in [
        Alignment::None,
        Alignment::Scale,
        Alignment::SixDof,
        Alignment::SevenDof,
    ] {
        let py = run_python(&gt_path, &pred_path, align);
        let r = evaluate_odometry(&gt, &pred, align).unwrap();
        let tag = |q: &str| format!("{name}/{align}/{q}");

        worst.check(&tag("scale"), r.scale, num(&py, "scale"), 1e-12);
        let t_norm = r
            .similarity
            .translation
            .iter()
            .map(|v| v * v)
            .sum::<f64>()
            .sqrt();
        for i in 0..3 {
            for j in 0..3 {
                let theirs = py["rotation"][i][j].as_f64().unwrap();
                worst.check(
                    &tag(&format!("R[{i}][{j}]")),
                    r.similarity.rotation[i][j],
                    theirs,
                    1.0,
                );
            }
            let theirs = py["translation"][i].as_f64().unwrap();
            worst.check(
                &tag(&format!("t[{i}]")),
                r.similarity.translation[i],
                theirs,
                t_norm.max(1e-9),
            );
        }
        worst.check(&tag("ate_m"), r.ate_m, num(&py, "ate_m"), 1e-12);
        worst.check(
            &tag("rpe_trans_m"),
            r.rpe_trans_m,
            num(&py, "rpe_trans_m"),
            1e-12,
        );
        let devkit = num(&py, "rpe_rot_deg_devkit");
        worst.check(&tag("rpe_rot_deg (numpy)"), r.rpe_rot_deg, devkit, 1e-12);
        let evo = num(&py, "rpe_rot_deg");
        if exact_rotations {
            worst.check(&tag("rpe_rot_deg (evo)"), r.rpe_rot_deg, evo, 1e-12);
        } else {
            println!(
                "{}: evo {evo} vs devkit-style {} (relative {:.2e}; KITTI's rotations are \
                 orthonormal only to ~1e-7)",
                tag("rpe_rot_deg"),
                r.rpe_rot_deg,
                (evo - r.rpe_rot_deg).abs() / evo.abs()
            );
        }
        assert_eq!(
            r.num_segments as u64,
            py["num_segments"].as_u64().unwrap(),
            "{}",
            tag("num_segments")
        );
        match r.e_t_percent {
            Some(e_t) => {
                worst.check(&tag("e_t_percent"), e_t, num(&py, "e_t_percent"), 1e-12);
                let e_r = r.e_r_deg_per_100m.unwrap();
                worst.check(
                    &tag("e_r_deg_per_100m"),
                    e_r,
                    num(&py, "e_r_deg_per_100m"),
                    1e-12,
                );
            }
            None => assert!(py["e_t_percent"].is_null(), "{}", tag("e_t")),
        }
        for (ours, theirs) in r
            .segments_by_length
            .iter()
            .zip(py["per_length"].as_array().unwrap())
        {
            let len = ours.length_m;
            assert_eq!(
                ours.num_segments as u64,
                theirs["num_segments"].as_u64().unwrap()
            );
            if let (Some(t), Some(rr)) = (ours.e_t_percent, ours.e_r_deg_per_100m) {
                worst.check(
                    &tag(&format!("e_t@{len}")),
                    t,
                    num(theirs, "e_t_percent"),
                    1e-12,
                );
                worst.check(
                    &tag(&format!("e_r@{len}")),
                    rr,
                    num(theirs, "e_r_deg_per_100m"),
                    1e-12,
                );
            }
        }
        let snip = &py["snippet_ate"];
        worst.check(
            &tag("snippet_mean"),
            r.snippet_ate.mean,
            num(snip, "mean"),
            1e-12,
        );
        worst.check(
            &tag("snippet_std"),
            r.snippet_ate.std,
            num(snip, "std"),
            1e-12,
        );
        assert_eq!(
            r.snippet_ate.num_snippets as u64,
            snip["num_snippets"].as_u64().unwrap()
        );
        let chained = snippet::snippet_ate_chained(
            &snippet::monodepth2_local_poses(&gt),
            &snippet::monodepth2_local_poses(&pred),
            5,
        )
        .unwrap();
        let py_chained = &py["snippet_ate_chained"];
        worst.check(
            &tag("chained_mean"),
            chained.mean,
            num(py_chained, "mean"),
            1e-12,
        );
        worst.check(
            &tag("chained_std"),
            chained.std,
            num(py_chained, "std"),
            1e-12,
        );
    }
}

#[test]
fn odometry_metrics_match_evo_and_a_numpy_devkit_port() {
    if let Some(why) = python_missing() {
        if std::env::var_os("SCIPAD_REQUIRE_PY").is_some() {
            panic!("SCIPAD_REQUIRE_PY is set but {why}; install with: pip install evo numpy");
        }
        println!("skipped: {why} (pip install evo numpy to run the odometry cross-check)");
        return;
    }
    let dir = tempfile::tempdir().unwrap();
    let mut worst = Worst::default();
    let sim = Similarity {
        rotation: axis_angle([0.3, 1.0, -0.2], 0.8),
        translation: [25.0, -3.0, 110.0],
        scale: 0.42,
    };

    let gt = random_drive(1100, 1);
    cross_check(
        "random_1100",
        &gt,
        &perturb(&gt, 2, &sim),
        true,
        dir.path(),
        &mut worst,
    );
    let gt = random_drive(300, 3);
    let unit = Similarity { scale: 1.0, ..sim };
    cross_check(
        "random_300",
        &gt,
        &perturb(&gt, 4, &unit),
        true,
        dir.path(),
        &mut worst,
    );
    let gt = random_drive(40, 5);
    cross_check(
        "short_40",
        &gt,
        &perturb(&gt, 6, &sim),
        true,
        dir.path(),
        &mut worst,
    );

    for seq in ["09", "10"] {
        let path = PathBuf::from(POSES_DIR).join(format!("{seq}.txt"));
        if !path.exists() {
            println!("skipped KITTI {seq}: {} is absent", path.display());
            continue;
        }
        let gt = read_kitti_poses(&path).unwrap();
        let pred = perturb(&gt, 7, &sim);
        cross_check(
            &format!("kitti_{seq}"),
            &gt,
            &pred,
            false,
            dir.path(),
            &mut worst,
        );
        // The same with the ground-truth rotations projected onto SO(3): evo agrees too.
        let exact: Vec<Pose> = gt
            .iter()
            .map(|p| Pose::new(orthonormal(p.rotation), p.translation))
            .collect();
        let pred = perturb(&exact, 8, &sim);
        cross_check(
            &format!("kitti_{seq}_so3"),
            &exact,
            &pred,
            true,
            dir.path(),
            &mut worst,
        );
    }
    println!(
        "odometry cross-check: {} values agree, max relative error {:.3e} ({})",
        worst.compared, worst.rel, worst.what
    );
}
