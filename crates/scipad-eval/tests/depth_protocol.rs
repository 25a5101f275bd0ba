//! Hand-computed checks of the depth protocols, the resize, the crops and the file readers.

use scipad_eval::depth::{DepthEvalError, DepthImage};
use scipad_eval::make3d;
use scipad_eval::npy::{self, NpyError};
use scipad_eval::protocol::*;
use scipad_eval::resize::{resize_linear, resize_nearest};

#[test]
fn eigen_crop_of_kitti_sizes() {
    // 0.40810811*375 = 153.04, 0.99189189*375 = 371.96, 0.03594771*1242 = 44.65,
    // 0.96405229*1242 = 1197.35, truncated.
    assert_eq!(eigen_crop(375, 1242), [153, 371, 44, 1197]);
    assert_eq!(eigen_crop(370, 1224), [151, 366, 43, 1180]);
}

#[test]
fn resize_small_arrays_by_hand() {
    // 1x2 -> 1x4: centres at -0.25 (clamped), 0.25, 0.75, 1.25 (clamped).
    assert_eq!(
        resize_linear(&[0.0, 1.0], 1, 2, 1, 4),
        vec![0.0, 0.25, 0.75, 1.0]
    );
    assert_eq!(
        resize_linear(&[0.0, 1.0], 2, 1, 4, 1),
        vec![0.0, 0.25, 0.75, 1.0]
    );
    assert_eq!(resize_linear(&[0.0, 1.0], 1, 2, 1, 3), vec![0.0, 0.5, 1.0]);
    // 1x4 -> 1x2: centres 0.5 and 2.5.
    assert_eq!(
        resize_linear(&[0.0, 1.0, 2.0, 3.0], 1, 4, 1, 2),
        vec![0.5, 2.5]
    );
    // 2x2 -> 4x4 corner and centre values.
    let r = resize_linear(&[0.0, 1.0, 2.0, 3.0], 2, 2, 4, 4);
    assert_eq!(r[0], 0.0);
    assert_eq!(r[15], 3.0);
    assert_eq!(r[5], 0.25 * 0.75 + 2.0 * 0.25 * 0.75 + 3.0 * 0.25 * 0.25);
    let same = [1.0, 2.0, 3.0, 4.0, 5.0, 6.0];
    assert_eq!(resize_linear(&same, 2, 3, 2, 3), same.to_vec());
    assert_eq!(
        resize_nearest(&[0.0, 1.0, 2.0, 3.0], 1, 4, 1, 2),
        vec![0.0, 2.0]
    );
    assert_eq!(
        resize_nearest(&[0.0, 1.0], 1, 2, 1, 4),
        vec![0.0, 0.0, 1.0, 1.0]
    );
}

#[test]
fn metrics_by_hand() {
    let m = compute_metrics(&[2.0, 4.0, 10.0], &[2.0, 5.0, 8.0]);
    assert!((m.abs_rel - 0.15).abs() < 1e-12);
    assert!((m.sq_rel - 0.65 / 3.0).abs() < 1e-12);
    assert!((m.rmse - (5.0f64 / 3.0).sqrt()).abs() < 1e-12);
    let l = ((4f64 / 5.0).ln().powi(2) + (10f64 / 8.0).ln().powi(2)) / 3.0;
    assert!((m.rmse_log - l.sqrt()).abs() < 1e-12);
    assert!((m.a1 - 1.0 / 3.0).abs() < 1e-12);
    assert_eq!((m.a2, m.a3), (1.0, 1.0));
    let l10 = ((0.8f64).log10().abs() + 1.25f64.log10().abs()) / 3.0;
    assert!((m.log10 - l10).abs() < 1e-12);
    let r10 = ((0.8f64.log10().powi(2) + 1.25f64.log10().powi(2)) / 3.0).sqrt();
    assert!((m.rmse_log10 - r10).abs() < 1e-12);
}

fn constant(h: usize, w: usize, v: f32) -> DepthImage {
    DepthImage::new(h, w, vec![v; h * w])
}

#[test]
fn median_scaling_and_masks_on_a_whole_split() {
    // gt 10 m everywhere except a 0 (invalid) and a 90 m pixel; prediction disparity 0.5
    // (depth 2 m) at half resolution: median scaling gives ratio 5 and exact depths.
    let mut gt = constant(8, 12, 10.0);
    gt.data[7 * 12 + 6] = 0.0;
    gt.data[6 * 12 + 6] = 90.0;
    let pred = constant(4, 6, 0.5);
    let r = evaluate_depth_predictions(
        std::slice::from_ref(&pred),
        std::slice::from_ref(&gt),
        Protocol::Eigen,
        true,
    )
    .unwrap();
    // Eigen crop of 8x12: rows 3..7, columns 0..11; pixel (6,6) = 90 m is out of range.
    assert_eq!(r.per_image[0].valid_pixels, 4 * 11 - 1);
    assert_eq!(r.per_image[0].ratio, Some(5.0));
    assert_eq!(r.mean.abs_rel, 0.0);
    assert_eq!(
        r.ratios,
        Some(RatioStats {
            median: 5.0,
            std: 0.0
        })
    );
    // Benchmark: every gt > 0 counts, 90 m included (the prediction is clamped to 80).
    let b = evaluate_depth_predictions(
        std::slice::from_ref(&pred),
        std::slice::from_ref(&gt),
        Protocol::Benchmark,
        true,
    )
    .unwrap();
    assert_eq!(b.per_image[0].valid_pixels, 95);
    // Without median scaling: depth 2 vs 10 -> abs_rel 0.8 on the Eigen crop.
    let n = evaluate_depth_predictions(&[pred], &[gt], Protocol::Eigen, false).unwrap();
    assert!((n.mean.abs_rel - 0.8).abs() < 1e-12);
    assert!(n.ratios.is_none());
    // Averaged over images, not pixels.
    let g2 = constant(8, 12, 4.0);
    let p = constant(8, 12, 0.5); // 2 m
    let two = evaluate_depth_predictions(
        &[p.clone(), p],
        &[constant(8, 12, 2.0), g2],
        Protocol::Benchmark,
        false,
    )
    .unwrap();
    assert!((two.mean.abs_rel - 0.25).abs() < 1e-12); // (0 + 0.5) / 2
}

#[test]
fn make3d_clamps_at_70_and_masks() {
    let mut gt = constant(21, 305, 20.0);
    gt.data[0] = 75.0; // masked out (>= 70)
    gt.data[1] = 0.0; // masked out
    let pred = constant(10, 40, 0.01); // 100 m
    let r = evaluate_depth_predictions(&[pred], &[gt], Protocol::Make3d, false).unwrap();
    assert_eq!(r.per_image[0].valid_pixels, 21 * 305 - 2);
    // pred clamped to 70: abs_rel = 50/20, log10 = log10(3.5).
    assert!((r.mean.abs_rel - 2.5).abs() < 1e-12);
    assert!((r.mean.log10 - 3.5f64.log10()).abs() < 1e-12);
    assert_eq!(make3d::depth_crop_rows(55), (17, 38));
    assert_eq!(make3d::image_crop_rows(2272, 1704), (710, 1562));
    let grid = DepthImage::new(55, 2, (0..110).map(|v| v as f32).collect());
    let c = make3d::crop_depth(&grid);
    assert_eq!((c.height, c.width, c.data[0]), (21, 2, 34.0));
}

#[test]
fn invalid_input_names_the_problem() {
    let gt = constant(8, 12, 10.0);
    let p = constant(4, 6, 0.5);
    let e = evaluate_depth_predictions(std::slice::from_ref(&p), &[], Protocol::Eigen, true)
        .unwrap_err();
    assert_eq!(e, DepthEvalError::CountMismatch { pred: 1, gt: 0 });
    let mut nan = p.clone();
    nan.data[7] = f32::NAN;
    let e = evaluate_depth_predictions(
        &[p.clone(), nan],
        &[gt.clone(), gt.clone()],
        Protocol::Eigen,
        true,
    )
    .unwrap_err();
    assert!(
        matches!(
            e,
            DepthEvalError::NonFinitePrediction {
                index: 1,
                row: 1,
                col: 1,
                ..
            }
        ),
        "{e}"
    );
    let e = evaluate_depth_predictions(
        &[p.clone(), p.clone()],
        &[gt.clone(), constant(8, 12, 0.0)],
        Protocol::Eigen,
        true,
    )
    .unwrap_err();
    assert_eq!(
        e.to_string(),
        "image 1: no ground-truth pixel is valid under the eigen protocol"
    );
    let bad = DepthImage {
        height: 0,
        width: 6,
        data: vec![],
    };
    let e = evaluate_depth_predictions(&[bad], &[gt], Protocol::Eigen, true).unwrap_err();
    assert!(
        matches!(e, DepthEvalError::BadImage { index: 0, .. }),
        "{e}"
    );
}

#[test]
fn report_table_and_json() {
    let r = evaluate_depth_predictions(
        &[constant(4, 6, 0.5)],
        &[constant(8, 12, 10.0)],
        Protocol::Eigen,
        true,
    )
    .unwrap();
    let t = r.format_table();
    assert!(
        t.starts_with(" Scaling ratios | med: 5.000 | std: 0.000\n"),
        "{t}"
    );
    assert!(t.contains(
        "   abs_rel |   sq_rel |     rmse | rmse_log |       a1 |       a2 |       a3 | "
    ));
    assert!(
        t.contains(
            "&   0.000  &   0.000  &   0.000  &   0.000  &   1.000  &   1.000  &   1.000  \\\\"
        ),
        "{t}"
    );
    let back: DepthReport = serde_json::from_str(&r.to_json()).unwrap();
    assert_eq!(back, r);
    assert_eq!(
        "eigen_benchmark".parse::<Protocol>(),
        Ok(Protocol::Benchmark)
    );
    assert!("kitti".parse::<Protocol>().is_err());
}

#[test]
fn npy_round_trip_and_malformed_files() {
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("disp.npy");
    let imgs = vec![constant(2, 3, 1.5), constant(2, 3, 2.5)];
    npy::write_npy_images(&p, &imgs).unwrap();
    assert_eq!(npy::read_npy_images(&p).unwrap(), imgs);
    let z = dir.path().join("gt.npz");
    let maps = vec![constant(2, 3, 1.0), constant(4, 1, 2.0)];
    npy::write_gt_depths_npz(&z, &maps).unwrap();
    assert_eq!(npy::read_gt_depths_npz(&z).unwrap(), maps);

    let junk = dir.path().join("junk.npy");
    std::fs::write(&junk, b"hello, not a numpy file").unwrap();
    let e = npy::read_npy(&junk).unwrap_err();
    assert!(matches!(e, NpyError::Malformed { .. }));
    assert!(
        e.to_string().contains("junk.npy") && e.to_string().contains("magic"),
        "{e}"
    );
    let mut trunc = std::fs::read(&p).unwrap();
    trunc.truncate(trunc.len() - 4);
    std::fs::write(&junk, &trunc).unwrap();
    let e = npy::read_npy(&junk).unwrap_err().to_string();
    assert!(e.contains("truncated data"), "{e}");
    let e = npy::read_gt_depths_npz(&p).unwrap_err().to_string();
    assert!(e.contains("disp.npy") && e.contains("not a zip"), "{e}");
    let reg = dir.path().join("reg.npz");
    npy::write_npz_array(&reg, "other", &[1], &[1.0]).unwrap();
    let e = npy::read_gt_depths_npz(&reg).unwrap_err().to_string();
    assert!(e.contains("no array \"data.npy\""), "{e}");
    let e = make3d::read_make3d_depth(&p).unwrap_err().to_string();
    assert!(
        e.contains("disp.npy") && e.contains("not a MATLAB level-5 file"),
        "{e}"
    );
}

#[test]
fn mat_reader_takes_depth_channel_3() {
    let dir = tempfile::tempdir().unwrap();
    let (h, w) = (55usize, 305usize);
    // Column-major 55x305x4: value = 1000*k + row + col/1000.
    let mut data = vec![0f64; h * w * 4];
    for k in 0..4 {
        for c in 0..w {
            for r in 0..h {
                data[r + h * (c + w * k)] = 1000.0 * k as f64 + r as f64 + c as f64 / 1000.0;
            }
        }
    }
    let p = dir.path().join("depth.mat");
    std::fs::write(
        &p,
        make3d::write_mat_v5("Position3DGrid", &[55, 305, 4], &data),
    )
    .unwrap();
    let d = make3d::read_make3d_depth(&p).unwrap();
    assert_eq!((d.height, d.width), (55, 305));
    assert_eq!(d.get(2, 7), (3002.0 + 0.007) as f32);
    std::fs::write(&p, make3d::write_mat_v5("Other", &[2, 2], &[1.0; 4])).unwrap();
    let e = make3d::read_make3d_depth(&p).unwrap_err().to_string();
    assert!(e.contains("no numeric variable \"Position3DGrid\""), "{e}");
    let mut bytes = make3d::write_mat_v5("Position3DGrid", &[55, 305, 4], &data);
    bytes.truncate(5000);
    std::fs::write(&p, bytes).unwrap();
    let e = make3d::read_make3d_depth(&p).unwrap_err().to_string();
    assert!(e.contains("depth.mat") && e.contains("truncated"), "{e}");
}
