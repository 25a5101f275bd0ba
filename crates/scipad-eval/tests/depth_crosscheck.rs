//! Cross-checks against independent Python (tests/python/depth_reference.py): OpenCV's
//! resize, a port of Monodepth2's evaluate loop, Godard's Make3D loop, NumPy's .npz pickle
//! and SciPy's .mat, all on random inputs. Agreement: 1e-6 relative.
//!
//! Without python3 / numpy / cv2 / scipy the tests print "skipped: ..." and pass, unless
//! SCIPAD_REQUIRE_PY is set: then they fail saying what to install.

use std::path::{Path, PathBuf};
use std::process::Command;

use scipad_eval::depth::DepthImage;
use scipad_eval::make3d;
use scipad_eval::npy;
use scipad_eval::protocol::{evaluate_depth_predictions, DepthMetrics, Protocol};
use scipad_eval::resize::{resize_linear, resize_nearest};
use serde_json::Value;

const TOL: f64 = 1e-6;
const INSTALL: &str = "pip install numpy opencv-python-headless scipy";

fn script() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/python/depth_reference.py")
}

/// `true` if python3 with numpy, cv2 and scipy runs; otherwise skip (or fail when required).
fn python_available() -> bool {
    let out = Command::new("python3")
        .args(["-c", "import numpy, cv2, scipy.io"])
        .output();
    let why = match out {
        Ok(o) if o.status.success() => return true,
        Ok(o) => String::from_utf8_lossy(&o.stderr).trim().to_string(),
        Err(e) => format!("python3 not runnable: {e}"),
    };
    if std::env::var_os("SCIPAD_REQUIRE_PY").is_some() {
        panic!("SCIPAD_REQUIRE_PY is set but the Python reference cannot run ({why}); install: {INSTALL}");
    }
    println!("skipped: Python reference unavailable ({why}); install: {INSTALL}");
    false
}

fn run_py(cmd: &str, dir: &Path, seed: u32) -> String {
    let out = Command::new("python3")
        .arg(script())
        .arg(cmd)
        .arg(dir)
        .arg(seed.to_string())
        .output()
        .expect("run python3");
    assert!(
        out.status.success(),
        "depth_reference.py {cmd} failed:\n{}",
        String::from_utf8_lossy(&out.stderr)
    );
    String::from_utf8_lossy(&out.stdout).into_owned()
}

fn rel(a: f64, b: f64) -> f64 {
    if a == b {
        0.0
    } else {
        (a - b).abs() / a.abs().max(b.abs()).max(1e-300)
    }
}

fn json(path: &Path) -> Value {
    serde_json::from_str(&std::fs::read_to_string(path).unwrap()).unwrap()
}

fn floats(v: &Value) -> Vec<f64> {
    v.as_array()
        .unwrap()
        .iter()
        .map(|x| x.as_f64().unwrap())
        .collect()
}

fn kitti_vec(m: &DepthMetrics) -> [f64; 7] {
    [m.abs_rel, m.sq_rel, m.rmse, m.rmse_log, m.a1, m.a2, m.a3]
}

#[test]
fn resize_matches_opencv() {
    if !python_available() {
        return;
    }
    let dir = tempfile::tempdir().unwrap();
    run_py("resize", dir.path(), 1);
    let cases = json(&dir.path().join("cases.json"));
    let (mut worst, mut differ, mut total, mut worst_ipp) = (0f64, 0usize, 0usize, 0f64);
    for (i, c) in cases.as_array().unwrap().iter().enumerate() {
        let d: Vec<usize> = c
            .as_array()
            .unwrap()
            .iter()
            .map(|x| x.as_u64().unwrap() as usize)
            .collect();
        let (sh, sw, dh, dw) = (d[0], d[1], d[2], d[3]);
        let src = npy::read_npy(dir.path().join(format!("src_{i}.npy"))).unwrap();
        assert_eq!(src.shape, vec![sh, sw]);
        let lin = npy::read_npy(dir.path().join(format!("lin_{i}.npy"))).unwrap();
        let nn = npy::read_npy(dir.path().join(format!("nn_{i}.npy"))).unwrap();
        let ipp = npy::read_npy(dir.path().join(format!("lin_ipp_{i}.npy"))).unwrap();
        let ours = resize_linear(&src.data, sh, sw, dh, dw);
        assert_eq!(ours.len(), lin.data.len(), "case {i}");
        for (a, b) in ours.iter().zip(&ipp.data) {
            worst_ipp = worst_ipp.max(rel(*a as f64, *b as f64));
        }
        for (a, b) in ours.iter().zip(&lin.data) {
            worst = worst.max(rel(*a as f64, *b as f64));
            differ += (a.to_bits() != b.to_bits()) as usize;
            total += 1;
        }
        let ours_nn = resize_nearest(&src.data, sh, sw, dh, dw);
        assert_eq!(
            ours_nn, nn.data,
            "INTER_NEAREST case {i} ({sh}x{sw} -> {dh}x{dw})"
        );
    }
    println!(
        "resize INTER_LINEAR vs OpenCV (IPP off): max rel err {worst:.3e}, {differ} of {total} \
         values not bit-identical; vs the IPP path: max rel err {worst_ipp:.3e}"
    );
    assert!(worst <= TOL, "max relative error {worst}");
}

#[test]
fn kitti_protocols_match_monodepth2_loop() {
    if !python_available() {
        return;
    }
    let dir = tempfile::tempdir().unwrap();
    run_py("kitti", dir.path(), 2);
    // NumPy wrote the object array: this is the numpy -> Rust direction of the pickle.
    let gt = npy::read_gt_depths_npz(dir.path().join("gt_depths.npz")).unwrap();
    let pred = npy::read_npy_images(dir.path().join("disp.npy")).unwrap();
    assert_eq!(gt.len(), 8);
    assert_eq!((gt[1].height, gt[1].width), (370, 1224));
    assert_eq!((pred[0].height, pred[0].width), (192, 640));
    let want = json(&dir.path().join("kitti.json"));
    let mut worst = 0f64;
    for (key, protocol, ms) in [
        ("eigen_median", Protocol::Eigen, true),
        ("eigen_nomedian", Protocol::Eigen, false),
        ("eigen_benchmark_median", Protocol::Benchmark, true),
        ("eigen_benchmark_nomedian", Protocol::Benchmark, false),
    ] {
        let report = evaluate_depth_predictions(&pred, &gt, protocol, ms).unwrap();
        let w = &want[key];
        for (a, b) in kitti_vec(&report.mean).iter().zip(floats(&w["mean"])) {
            let e = rel(*a, b);
            assert!(e <= TOL, "{key}: mean {a} vs {b} (rel {e})");
            worst = worst.max(e);
        }
        for (img, row) in report
            .per_image
            .iter()
            .zip(w["per_image"].as_array().unwrap())
        {
            for (a, b) in kitti_vec(&img.metrics).iter().zip(floats(row)) {
                let e = rel(*a, b);
                assert!(e <= TOL, "{key}: image {} {a} vs {b} (rel {e})", img.index);
                worst = worst.max(e);
            }
        }
        if ms {
            let r = report.ratios.unwrap();
            for (a, b) in [
                (r.median, w["ratio_med"].as_f64().unwrap()),
                (r.std, w["ratio_std"].as_f64().unwrap()),
            ] {
                let e = rel(a, b);
                assert!(e <= 1e-5, "{key}: ratio stats {a} vs {b}");
            }
            for (img, b) in report.per_image.iter().zip(floats(&w["ratios"])) {
                // f32 ratios; compared as f32 (serde_json parses floats to within an ulp).
                assert_eq!(
                    img.ratio.unwrap() as f32,
                    b as f32,
                    "{key}: ratio of image {}",
                    img.index
                );
            }
        } else {
            assert!(report.ratios.is_none());
        }
    }
    // The same loop with OpenCV's IPP resize (the wheels' default): a looser, reported gap.
    let mut worst_ipp = 0f64;
    for (key, protocol, ms) in [
        ("eigen_median_ipp", Protocol::Eigen, true),
        ("eigen_benchmark_median_ipp", Protocol::Benchmark, true),
    ] {
        let report = evaluate_depth_predictions(&pred, &gt, protocol, ms).unwrap();
        for (a, b) in kitti_vec(&report.mean)
            .iter()
            .zip(floats(&want[key]["mean"]))
        {
            worst_ipp = worst_ipp.max(rel(*a, b));
        }
    }
    assert!(worst_ipp < 1e-4, "IPP gap {worst_ipp}");
    println!(
        "KITTI eigen / benchmark vs Monodepth2 loop: max rel err {worst:.3e} \
         (vs the loop on IPP's resize: {worst_ipp:.3e})"
    );
}

#[test]
fn make3d_matches_godards_loop() {
    if !python_available() {
        return;
    }
    let dir = tempfile::tempdir().unwrap();
    run_py("make3d", dir.path(), 3);
    let pairs = make3d::list_test134(dir.path()).unwrap();
    assert_eq!(pairs.len(), 5);
    assert_eq!(pairs[0].name, "a-1");
    let gt = make3d::load_ground_truth(&pairs).unwrap();
    assert_eq!((gt[0].height, gt[0].width), (21, 305));
    let want = json(&dir.path().join("make3d.json"));
    for (a, b) in gt[0].data[..305]
        .iter()
        .zip(floats(&want["gt_cropped_first_row"]))
    {
        assert_eq!(*a, b as f32, "cropped .mat depth");
    }
    let pred = npy::read_npy_images(dir.path().join("disp.npy")).unwrap();
    let mut worst = 0f64;
    for (key, ms) in [("median", true), ("nomedian", false)] {
        let m = evaluate_depth_predictions(&pred, &gt, Protocol::Make3d, ms)
            .unwrap()
            .mean;
        let ours = [m.abs_rel, m.sq_rel, m.rmse, m.log10, m.rmse_log10];
        for (a, b) in ours.iter().zip(floats(&want[key])) {
            let e = rel(*a, b);
            assert!(e <= TOL, "make3d {key}: {a} vs {b} (rel {e})");
            worst = worst.max(e);
        }
    }
    println!("Make3D vs Godard's loop: max rel err {worst:.3e}");
}

fn rust_value(i: usize, r: usize, c: usize) -> f32 {
    (i as f64 * 1000.0 + r as f64 * 0.5 + c as f64 * 0.25) as f32
}

#[test]
fn numpy_reads_what_rust_writes() {
    if !python_available() {
        return;
    }
    let dir = tempfile::tempdir().unwrap();
    let shapes = [(375usize, 1242usize), (370, 1224), (1, 1), (3, 700)];
    let maps: Vec<DepthImage> = shapes
        .iter()
        .enumerate()
        .map(|(i, &(h, w))| {
            let data = (0..h * w).map(|k| rust_value(i, k / w, k % w)).collect();
            DepthImage::new(h, w, data)
        })
        .collect();
    npy::write_gt_depths_npz(dir.path().join("rust_gt.npz"), &maps).unwrap();
    let reg: Vec<f32> = (0..24).map(|k| k as f32 * 0.5).collect();
    npy::write_npz_array(
        dir.path().join("rust_regular.npz"),
        "data",
        &[2, 3, 4],
        &reg,
    )
    .unwrap();
    let disp: Vec<f32> = (0..30).map(|k| k as f32 / 7.0).collect();
    npy::write_npy(dir.path().join("rust_disp.npy"), &[3, 2, 5], &disp).unwrap();
    let shapes_json: Vec<[usize; 2]> = shapes.iter().map(|&(h, w)| [h, w]).collect();
    std::fs::write(
        dir.path().join("shapes.json"),
        serde_json::to_string(&shapes_json).unwrap(),
    )
    .unwrap();
    let out = run_py("check_npz", dir.path(), 0);
    assert_eq!(out.trim(), "ok");
    // And back: Rust reads its own files.
    assert_eq!(
        npy::read_gt_depths_npz(dir.path().join("rust_gt.npz")).unwrap(),
        maps
    );
    let r = npy::read_npz_array(dir.path().join("rust_regular.npz"), "data").unwrap();
    assert_eq!((r.shape, r.data), (vec![2, 3, 4], reg));
}
