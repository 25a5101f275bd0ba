//! Split files: the real KITTI files, and malformed lines reported with file:line.

use std::path::PathBuf;

use scipad_data::split::{
    parse_odom_split, parse_raw_split, parse_split, read_odom_split, read_raw_split, read_split,
    Side, Split,
};
use scipad_data::DataError;

fn splits_dir() -> Option<PathBuf> {
    let d = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../../shared/data/kitti/splits");
    if d.is_dir() {
        Some(d)
    } else {
        println!(
            "SKIPPED: reference splits not found at {} (../shared/data is absent)",
            d.display()
        );
        None
    }
}

#[test]
fn real_raw_splits_have_their_published_sizes() {
    let Some(d) = splits_dir() else { return };
    let eigen = read_raw_split(d.join("eigen/test_files.txt")).unwrap();
    assert_eq!(eigen.len(), 697);
    assert_eq!(eigen[0].folder, "2011_09_26/2011_09_26_drive_0002_sync");
    assert_eq!(eigen[0].frame, 69);
    assert_eq!(eigen[0].side, Side::Left);
    assert_eq!(eigen[0].date(), "2011_09_26");
    assert_eq!(
        eigen[0].to_line(),
        "2011_09_26/2011_09_26_drive_0002_sync 0000000069 l"
    );
    assert_eq!(
        read_raw_split(d.join("eigen_zhou/train_files.txt"))
            .unwrap()
            .len(),
        39_810
    );
    assert_eq!(
        read_raw_split(d.join("eigen_zhou/val_files.txt"))
            .unwrap()
            .len(),
        4_424
    );
    let bench = read_raw_split(d.join("eigen_benchmark/test_files.txt")).unwrap();
    assert_eq!(bench.len(), 652);
    assert_eq!(bench[0].frame, 69, "unpadded frame numbers parse too");
    let zhou = read_raw_split(d.join("eigen_zhou/train_files.txt")).unwrap();
    assert!(
        zhou.iter().any(|l| l.side == Side::Right) && zhou.iter().any(|l| l.side == Side::Left)
    );
}

#[test]
fn real_odometry_splits_parse() {
    let Some(d) = splits_dir() else { return };
    let train = read_odom_split(d.join("odom/train_files.txt")).unwrap();
    assert_eq!(train.len(), 36_671);
    assert_eq!(
        (train[0].sequence, train[0].frame, train[0].side),
        (8, 4056, Side::Right)
    );
    assert_eq!(
        read_odom_split(d.join("odom/test_files_09.txt"))
            .unwrap()
            .len(),
        1_590
    );
    assert_eq!(
        read_odom_split(d.join("odom/test_files_10.txt"))
            .unwrap()
            .len(),
        1_200
    );
    assert!(
        matches!(read_split(d.join("odom/val_files.txt")).unwrap(), Split::Odometry(v) if v.len() == 4_075)
    );
    assert!(
        matches!(read_split(d.join("eigen/test_files.txt")).unwrap(), Split::Raw(v) if v.len() == 697)
    );
}

#[test]
fn malformed_split_line_names_file_and_line() {
    let text = "2011_09_26/2011_09_26_drive_0002_sync 0000000069 l\n2011_09_26/2011_09_26_drive_0002_sync 0000000054\n";
    let err = parse_raw_split("splits/eigen/test_files.txt", text).unwrap_err();
    assert!(matches!(err, DataError::Parse { line: 2, .. }), "{err:?}");
    assert!(
        err.to_string()
            .starts_with("splits/eigen/test_files.txt:2:"),
        "{err}"
    );

    let bad_side = "2011_09_26/2011_09_26_drive_0002_sync 69 x\n";
    let err = parse_raw_split("s.txt", bad_side).unwrap_err();
    assert!(
        err.to_string().contains("s.txt:1:") && err.to_string().contains("side `x`"),
        "{err}"
    );

    let bad_frame = "\n2011_09_26/2011_09_26_drive_0002_sync -3 l\n";
    let err = parse_raw_split("s.txt", bad_frame).unwrap_err();
    assert!(matches!(err, DataError::Parse { line: 2, .. }), "{err:?}");

    let bad_folder = "../etc 3 l\n";
    assert!(parse_raw_split("s.txt", bad_folder).is_err());

    let err = parse_odom_split("odom.txt", "8 4056 r\n8 4o57 r\n").unwrap_err();
    assert!(matches!(err, DataError::Parse { line: 2, .. }), "{err:?}");
    let err = parse_split("odom.txt", "8 4056 r\nx 1 l\n").unwrap_err();
    assert!(err.to_string().contains("odom.txt:2:"), "{err}");
}
