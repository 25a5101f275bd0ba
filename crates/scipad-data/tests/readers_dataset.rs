//! KITTI Raw and own-frames datasets: kind detection, snippets, intrinsics, missing frames.

mod readers_common;

use scipad_data::dataset::{
    open_dataset, DatasetKind, DatasetOptions, IntrinsicsChoice, MissingNeighbour,
    NormalisedIntrinsics, Side,
};
use scipad_data::own_frames::parse_intrinsics;
use scipad_data::DataError;

const DRIVE: &str = "2011_09_26/2011_09_26_drive_0001_sync";

fn split(dir: &std::path::Path, text: &str) -> std::path::PathBuf {
    let p = dir.join("split.txt");
    std::fs::write(&p, text).unwrap();
    p
}

#[test]
fn raw_dataset_resolves_frames_of_either_extension() {
    let dir = tempfile::tempdir().unwrap();
    readers_common::raw_tree(dir.path(), 4, "jpg");
    // Frame 2 of image_02 exists as PNG as well: PNG wins.
    readers_common::write_frame(
        &dir.path()
            .join(format!("{DRIVE}/image_02/data/0000000002.png")),
        2,
    );
    let opts = DatasetOptions {
        split: Some(split(
            dir.path(),
            &format!("{DRIVE} 0000000001 l\n{DRIVE} 2 r\n"),
        )),
        ..Default::default()
    };
    let ds = open_dataset(dir.path().to_str().unwrap(), &opts).unwrap();
    assert_eq!(ds.kind(), DatasetKind::KittiRaw);
    assert_eq!(ds.len(), 2);
    let s = ds.snippet(0).unwrap();
    assert_eq!(s.id, format!("{DRIVE} 0000000001 l"));
    assert_eq!(s.side, Side::Left);
    assert_eq!(s.intrinsics, NormalisedIntrinsics::MONODEPTH2);
    let keys: Vec<String> = s
        .frames
        .iter()
        .map(|f| format!("{} {}", f.offset, f.key))
        .collect();
    assert_eq!(
        keys,
        [
            format!("0 {DRIVE}/image_02/data/0000000001.jpg"),
            format!("-1 {DRIVE}/image_02/data/0000000000.jpg"),
            format!("1 {DRIVE}/image_02/data/0000000002.png"),
        ]
    );
    let r = ds.snippet(1).unwrap();
    assert_eq!(r.side, Side::Right);
    assert_eq!(
        r.frames[0].key,
        format!("{DRIVE}/image_03/data/0000000002.jpg")
    );
    let bytes = ds.read(&r.frames[0].key).unwrap();
    assert_eq!(&bytes[..2], &[0xff, 0xd8], "JPEG bytes");
    assert!(ds.describe().contains("KITTI Raw"), "{}", ds.describe());
}

#[test]
fn raw_intrinsics_from_calibration_and_custom_offsets() {
    let dir = tempfile::tempdir().unwrap();
    readers_common::raw_tree(dir.path(), 6, "png");
    let opts = DatasetOptions {
        split: Some(split(dir.path(), &format!("{DRIVE} 3 l\n"))),
        offsets: vec![0, -2, 2],
        intrinsics: IntrinsicsChoice::Calibration,
        ..Default::default()
    };
    let ds = open_dataset(dir.path().to_str().unwrap(), &opts).unwrap();
    let s = ds.snippet(0).unwrap();
    // P_rect_02 = [6 0 6; 0 8 2] on S_rect_02 = 12 x 4.
    assert_eq!(
        s.intrinsics,
        NormalisedIntrinsics {
            fx: 0.5,
            fy: 2.0,
            cx: 0.5,
            cy: 0.5
        }
    );
    assert_eq!(
        s.frames.iter().map(|f| f.offset).collect::<Vec<_>>(),
        [0, -2, 2]
    );
    assert!(s.frames[2].key.ends_with("0000000005.png"));
    // No split: every image_02 frame whose neighbours exist (1..=4 of 0..=5).
    let all = open_dataset(dir.path().to_str().unwrap(), &DatasetOptions::default()).unwrap();
    assert_eq!(all.len(), 4);
    assert_eq!(all.snippet(0).unwrap().id, format!("{DRIVE} 0000000001 l"));
}

#[test]
fn missing_neighbour_is_an_error_naming_the_file_or_is_skipped() {
    let dir = tempfile::tempdir().unwrap();
    readers_common::raw_tree(dir.path(), 3, "png");
    let lines = format!("{DRIVE} 1 l\n{DRIVE} 2 l\n{DRIVE} 0 r\n");
    let opts = DatasetOptions {
        split: Some(split(dir.path(), &lines)),
        ..Default::default()
    };
    let ds = open_dataset(dir.path().to_str().unwrap(), &opts).unwrap();
    assert_eq!(ds.len(), 3);
    assert!(ds.snippet(0).is_ok());
    let err = ds.snippet(1).unwrap_err();
    match &err {
        DataError::MissingFrame {
            path,
            offset,
            snippet,
        } => {
            assert!(
                path.ends_with(format!("{DRIVE}/image_02/data/0000000003.png")),
                "{}",
                path.display()
            );
            assert_eq!(*offset, 1);
            assert_eq!(snippet, &format!("{DRIVE} 0000000002 l"));
        }
        other => panic!("expected MissingFrame, got {other:?}"),
    }
    assert!(err.to_string().contains("0000000003.png"), "{err}");
    assert!(
        ds.snippet(3).is_err(),
        "out of range is an error, not a panic"
    );

    let skip = DatasetOptions {
        missing: MissingNeighbour::Skip,
        ..opts
    };
    let ds = open_dataset(dir.path().to_str().unwrap(), &skip).unwrap();
    assert_eq!((ds.len(), ds.skipped()), (1, 2));
    assert!(ds.describe().contains("2 skipped"), "{}", ds.describe());
}

#[test]
fn split_of_the_wrong_kind_and_missing_calibration_are_errors() {
    let dir = tempfile::tempdir().unwrap();
    readers_common::raw_tree(dir.path(), 3, "png");
    let opts = DatasetOptions {
        split: Some(split(dir.path(), "8 1 l\n")),
        ..Default::default()
    };
    let err = open_dataset(dir.path().to_str().unwrap(), &opts)
        .err()
        .unwrap();
    assert!(err.to_string().contains("split.txt:1:"), "{err}");

    std::fs::remove_file(dir.path().join("2011_09_26/calib_cam_to_cam.txt")).unwrap();
    let opts = DatasetOptions {
        split: Some(split(dir.path(), &format!("{DRIVE} 1 l\n"))),
        intrinsics: IntrinsicsChoice::Calibration,
        ..Default::default()
    };
    let err = open_dataset(dir.path().to_str().unwrap(), &opts)
        .err()
        .unwrap();
    assert!(err.to_string().contains("calib_cam_to_cam.txt"), "{err}");
}

#[test]
fn own_frames_sequences_and_intrinsics() {
    let dir = tempfile::tempdir().unwrap();
    let root = dir.path();
    for (seq, n) in [("drive_a", 4u32), ("drive_b", 2)] {
        for f in 0..n {
            readers_common::write_frame(&root.join(format!("{seq}/frame_{f:03}.jpg")), f);
        }
    }
    std::fs::write(
        root.join("intrinsics.json"),
        "[[0.58, 0, 0.5], [0, 1.92, 0.5], [0, 0, 1.0]]",
    )
    .unwrap();
    std::fs::write(
        root.join("drive_b/intrinsics.json"),
        r#"{"fx": 6, "fy": 8, "cx": 6, "cy": 2, "width": 12, "height": 4}"#,
    )
    .unwrap();
    std::fs::write(root.join("drive_b/notes.txt"), "not a frame").unwrap();
    for f in 2..5u32 {
        readers_common::write_frame(&root.join(format!("drive_b/frame_{f:03}.png")), f);
    }
    let ds = open_dataset(root.to_str().unwrap(), &DatasetOptions::default()).unwrap();
    assert_eq!(ds.kind(), DatasetKind::OwnFrames);
    // drive_a: frames 1, 2 have both neighbours; drive_b (5 frames): 1, 2, 3.
    assert_eq!(ds.len(), 5);
    let a = ds.snippet(0).unwrap();
    assert_eq!(a.id, "drive_a/frame_001.jpg");
    assert_eq!(a.frames[1].key, "drive_a/frame_000.jpg");
    assert_eq!(a.frames[2].key, "drive_a/frame_002.jpg");
    assert_eq!(
        a.intrinsics,
        NormalisedIntrinsics {
            fx: 0.58,
            fy: 1.92,
            cx: 0.5,
            cy: 0.5
        }
    );
    let b = ds.snippet(4).unwrap();
    assert_eq!(b.id, "drive_b/frame_003.png");
    assert_eq!(
        b.intrinsics,
        NormalisedIntrinsics {
            fx: 0.5,
            fy: 2.0,
            cx: 0.5,
            cy: 0.5
        }
    );

    // The Manydepth intrinsics file in the reference data parses as fractions.
    let real = std::path::PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("../../../shared/data/images/manydepth_test_sequence_intrinsics.json");
    if real.is_file() {
        let k = scipad_data::own_frames::read_intrinsics(&real).unwrap();
        assert_eq!(k, NormalisedIntrinsics::MONODEPTH2);
    } else {
        println!("SKIPPED: {} absent", real.display());
    }
}

#[test]
fn intrinsics_file_errors_name_the_file() {
    let err = parse_intrinsics(
        "seq/intrinsics.json",
        r#"{"fx": 0.5, "fy": 1.9, "cx": 0.5, "cy": 0.5, "f_x": 1}"#,
    )
    .unwrap_err();
    assert!(
        err.to_string().contains("seq/intrinsics.json") && err.to_string().contains("f_x"),
        "{err}"
    );
    let err =
        parse_intrinsics("k.json", r#"{"fx": 721, "fy": 721, "cx": 609, "cy": 172}"#).unwrap_err();
    assert!(err.to_string().contains("look like pixels"), "{err}");
    let err = parse_intrinsics(
        "k.json",
        r#"{"fx": 721, "fy": 721, "cx": 609, "cy": 172, "width": 1242}"#,
    )
    .unwrap_err();
    assert!(err.to_string().contains("both"), "{err}");
    assert!(parse_intrinsics("k.json", "[[0.5, 0, 0.5], [0, 1.9, 0.5]]").is_err());
    assert!(parse_intrinsics("k.json", "{").is_err());

    // A folder of frames without any intrinsics file.
    let dir = tempfile::tempdir().unwrap();
    for f in 0..3 {
        readers_common::write_frame(&dir.path().join(format!("{f:04}.png")), f);
    }
    let err = open_dataset(dir.path().to_str().unwrap(), &DatasetOptions::default())
        .err()
        .unwrap();
    assert!(err.to_string().contains("intrinsics.json"), "{err}");
}
