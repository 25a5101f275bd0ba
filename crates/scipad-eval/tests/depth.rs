use scipad_eval::depth::*;

#[test]
fn errors_match_hand_computed_values() {
    let gt = [2.0f32, 4.0, 10.0];
    let pred = [2.0f32, 5.0, 8.0];
    let e = compute_errors(&gt, &pred);
    // |d|/g: 0, 0.25, 0.2 -> 0.15; d²/g: 0, 0.25, 0.4 -> 0.216667
    assert!((e.abs_rel - 0.15).abs() < 1e-12);
    assert!((e.sq_rel - 0.65 / 3.0).abs() < 1e-12);
    assert!((e.rmse - (5.0f64 / 3.0).sqrt()).abs() < 1e-12);
    let l = ((4f64 / 5.0).ln().powi(2) + (10f64 / 8.0).ln().powi(2)) / 3.0;
    assert!((e.rmse_log - l.sqrt()).abs() < 1e-12);
    // thresholds 1, 1.25, 1.25: strict "<" puts both 1.25s outside a1.
    assert!((e.a1 - 1.0 / 3.0).abs() < 1e-12);
    assert_eq!(e.a2, 1.0);
}

#[test]
fn median_scaling_removes_a_global_scale_and_masks_the_range() {
    let gt = vec![0.0f32, 5.0, 10.0, 20.0, 90.0];
    let pred: Vec<f32> = gt
        .iter()
        .map(|g| g / 7.0 + 0.01 * (*g == 0.0) as u8 as f32)
        .collect();
    let (e, ratio) = evaluate_depth_map(&pred, &gt, None, true).unwrap();
    assert!((ratio - 7.0).abs() < 1e-5, "{ratio}");
    assert!(e.abs_rel < 1e-6 && e.a1 == 1.0, "{e:?}");
    let err = evaluate_depth_map(&pred, &[0.0; 5], None, true).unwrap_err();
    assert!(matches!(err, DepthEvalError::NoValidPixels { .. }));
    assert!(matches!(
        evaluate_depth_map(&pred[..3], &gt, None, true),
        Err(DepthEvalError::SizeMismatch { .. })
    ));
}

#[test]
fn median_is_numpys() {
    assert_eq!(median(&mut [3.0, 1.0, 2.0]), 2.0);
    assert_eq!(median(&mut [4.0, 1.0, 2.0, 3.0]), 2.5);
}
