//! KITTI Odometry: pose files (real trajectories) and the dataset kind.

mod readers_common;

use std::path::PathBuf;

use scipad_data::dataset::{
    open_dataset, DatasetKind, DatasetOptions, IntrinsicsChoice, NormalisedIntrinsics, Side,
};
use scipad_data::odometry::{parse_poses, read_poses};
use scipad_data::DataError;

#[test]
fn real_trajectories_parse() {
    let d = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../../shared/data/kitti/poses");
    if !d.is_dir() {
        println!("SKIPPED: reference poses not found at {}", d.display());
        return;
    }
    let p09 = read_poses(d.join("09.txt")).unwrap();
    let p10 = read_poses(d.join("10.txt")).unwrap();
    assert_eq!((p09.len(), p10.len()), (1591, 1201));
    let p00 = read_poses(d.join("00.txt")).unwrap();
    assert_eq!(p00.len(), 4541);
    // First pose: identity (up to KITTI's printed precision); second: 0.8587 m forward.
    assert_eq!(p00[0][0][0], 1.0);
    assert_eq!(p00[0][3], [0.0, 0.0, 0.0, 1.0]);
    assert_eq!(p00[1][2][3], 8.586941e-01);
    assert_eq!(p00[1][0][1], 5.272628e-04);
    for p in p09.iter().chain(&p10) {
        // Rotation rows are unit length.
        for r in 0..3 {
            let n = (p[r][0] * p[r][0] + p[r][1] * p[r][1] + p[r][2] * p[r][2]).sqrt();
            assert!((n - 1.0).abs() < 1e-5, "{n}");
        }
    }
}

#[test]
fn malformed_pose_line_names_file_and_line() {
    let good = "1 0 0 0 0 1 0 0 0 0 1 0\n";
    let err = parse_poses(
        "poses/04.txt",
        &format!("{good}{good}1 0 0 0 0 1 0 0 0 0 1\n"),
    )
    .unwrap_err();
    assert!(matches!(err, DataError::Parse { line: 3, .. }), "{err:?}");
    assert!(
        err.to_string().starts_with("poses/04.txt:3:") && err.to_string().contains("found 11"),
        "{err}"
    );
    let err = parse_poses("poses/04.txt", "1 0 0 0 0 1 0 0 0 0 1 zero\n").unwrap_err();
    assert!(
        err.to_string().contains("poses/04.txt:1:") && err.to_string().contains("`zero`"),
        "{err}"
    );
    let p = parse_poses("p.txt", "1 2 3 4 5 6 7 8 9 10 11 12\n").unwrap();
    assert_eq!(
        p[0],
        [
            [1.0, 2.0, 3.0, 4.0],
            [5.0, 6.0, 7.0, 8.0],
            [9.0, 10.0, 11.0, 12.0],
            [0.0, 0.0, 0.0, 1.0]
        ]
    );
}

#[test]
fn odometry_dataset_with_split_and_calibration_intrinsics() {
    let dir = tempfile::tempdir().unwrap();
    readers_common::odometry_tree(dir.path(), 5);
    let split = dir.path().join("split.txt");
    std::fs::write(&split, "3 1 l\n3 3 r\n").unwrap();
    let opts = DatasetOptions {
        split: Some(split),
        intrinsics: IntrinsicsChoice::Calibration,
        ..Default::default()
    };
    let ds = open_dataset(dir.path().to_str().unwrap(), &opts).unwrap();
    assert_eq!(ds.kind(), DatasetKind::KittiOdometry);
    assert_eq!(ds.len(), 2);
    let s = ds.snippet(1).unwrap();
    assert_eq!(s.id, "3 3 r");
    assert_eq!(s.side, Side::Right);
    let keys: Vec<&str> = s.frames.iter().map(|f| f.key.as_str()).collect();
    assert_eq!(
        keys,
        [
            "sequences/03/image_3/000003.png",
            "sequences/03/image_3/000002.png",
            "sequences/03/image_3/000004.png"
        ]
    );
    // P3 = [6 0 6; 0 8 2] on the 12x4 frames read from the first frame's header.
    assert_eq!(
        s.intrinsics,
        NormalisedIntrinsics {
            fx: 0.5,
            fy: 2.0,
            cx: 0.5,
            cy: 0.5
        }
    );
    assert!(!ds.read(&s.frames[0].key).unwrap().is_empty());

    // Without a split: every left frame with both neighbours (1, 2, 3).
    let all = open_dataset(dir.path().to_str().unwrap(), &DatasetOptions::default()).unwrap();
    assert_eq!(all.len(), 3);
    assert_eq!(all.snippet(0).unwrap().id, "3 1 l");
    assert_eq!(
        all.snippet(0).unwrap().intrinsics,
        NormalisedIntrinsics::MONODEPTH2
    );
}
