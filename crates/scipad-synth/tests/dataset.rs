//! The files themselves: deterministic, counted by the summary, in the layouts and formats
//! the real readers accept; bad options and inputs give errors that name the file.

mod common;

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use common::*;
use scipad_data::calib::{CamToCam, OdometryCalib, VeloToCam};
use scipad_data::dataset::{open_dataset, DatasetKind, DatasetOptions};
use scipad_data::odometry::read_poses;
use scipad_data::split::{read_odom_split, read_raw_split, Side};
use scipad_data::velodyne::read_velodyne;
use scipad_synth::output::*;
use scipad_synth::{generate, Kind, Preset, SynthError, SynthOptions, Trajectory};

fn walk(dir: &Path, out: &mut Vec<PathBuf>) {
    for e in std::fs::read_dir(dir).unwrap() {
        let p = e.unwrap().path();
        if p.is_dir() {
            walk(&p, out);
        } else {
            out.push(p);
        }
    }
}

/// Every file under `root`, relative path -> bytes.
fn snapshot(root: &Path) -> BTreeMap<PathBuf, Vec<u8>> {
    let mut files = Vec::new();
    walk(root, &mut files);
    files
        .into_iter()
        .map(|p| {
            (
                p.strip_prefix(root).unwrap().to_path_buf(),
                std::fs::read(&p).unwrap(),
            )
        })
        .collect()
}

#[test]
fn same_seed_gives_identical_files_whatever_the_thread_count() {
    let run = |threads: usize, seed: u64| {
        let dir = tempfile::tempdir().unwrap();
        let mut o = SynthOptions::new(dir.path());
        o.seed = seed;
        o.drives = 2;
        o.frames_per_drive = 2;
        o.threads = Some(threads);
        generate(&o, &|_, _| {}).unwrap();
        let snap = snapshot(dir.path());
        (dir, snap)
    };
    let (_a, one) = run(1, 3);
    let (_b, two) = run(2, 3);
    assert_eq!(
        one.keys().collect::<Vec<_>>(),
        two.keys().collect::<Vec<_>>()
    );
    for (k, v) in &one {
        assert!(v == &two[k], "{} differs between runs", k.display());
    }
    // And a different seed gives different images.
    let (_c, other) = run(1, 4);
    let key = raw_image_path(Path::new(""), 0, 2, 1);
    assert_ne!(
        one[&key], other[&key],
        "seeds 3 and 4 rendered the same image"
    );
}

#[test]
fn summary_counts_what_is_on_disk_and_progress_reaches_the_total() {
    let dir = tempfile::tempdir().unwrap();
    let mut o = SynthOptions::new(dir.path());
    o.drives = 2;
    o.frames_per_drive = 4;
    let calls = std::sync::Mutex::new(Vec::new());
    let s = generate(&o, &|done, total| calls.lock().unwrap().push((done, total))).unwrap();
    let mut calls = calls.into_inner().unwrap();
    calls.sort();
    assert_eq!(calls, (1..=8).map(|d| (d, 8)).collect::<Vec<_>>());

    let root = dir.path();
    let mut files = Vec::new();
    walk(root, &mut files);
    let bytes: u64 = files
        .iter()
        .map(|p| std::fs::metadata(p).unwrap().len())
        .sum();
    assert_eq!(s.files.0.iter().map(|e| e.0).sum::<usize>(), files.len());
    assert_eq!(s.files.total_bytes(), bytes);
    assert_eq!(s.files.get(Kind::Image).0, 2 * 4 * 2);
    assert_eq!(s.files.get(Kind::Velodyne).0, 8);
    assert_eq!(s.files.get(Kind::DepthGt).0, 16);
    assert_eq!(s.files.get(Kind::OdometryImage).0, 16);
    assert_eq!(s.files.get(Kind::Split).0, 6);
    assert_eq!((s.width, s.height, s.frames()), (160, 48, 8));
    // Velodyne sizes: the readers accept every scan and the count matches the summary.
    let pts: usize = (0..2)
        .flat_map(|d| (0..4).map(move |f| (d, f)))
        .map(|(d, f)| read_velodyne(velodyne_path(root, d, f)).unwrap().len())
        .sum();
    assert_eq!(pts as u64, s.lidar_points);
    let text = s.to_string();
    for needle in [
        "2 drives x 4 frames = 8 frames",
        "160x48",
        "split synth: train",
        "velodyne scans",
        "time",
    ] {
        assert!(text.contains(needle), "summary lacks `{needle}`:\n{text}");
    }
}

#[test]
fn calibration_and_poses_read_back_through_the_real_readers() {
    let (dir, s) = make(Preset::Tiny, 1, 1, 3, Trajectory::Generated);
    let root = dir.path();
    let c = CamToCam::read(root.join(DATE).join("calib_cam_to_cam.txt")).unwrap();
    assert_eq!(c.cameras[2].s_rect, [s.width as f64, s.height as f64]);
    let (fx, cx) = (c.cameras[2].p_rect[0][0], c.cameras[2].p_rect[0][2]);
    // KITTI's ratios: fx/W = 721.5377/1242, cx/W = 609.5593/1242.
    assert!(
        (fx / 160.0 - 721.5377 / 1242.0).abs() < 1e-6
            && (cx / 160.0 - 609.5593 / 1242.0).abs() < 1e-6
    );
    // Stereo baseline between image_02 and image_03: 0.54 m.
    let base = (c.cameras[2].p_rect[0][3] - c.cameras[3].p_rect[0][3]) / fx;
    assert!((base - 0.54).abs() < 1e-6, "baseline {base}");
    let v = VeloToCam::read(root.join(DATE).join("calib_velo_to_cam.txt")).unwrap();
    assert_eq!(v.t, [0.0, -0.08, -0.27]);
    let o = OdometryCalib::read(odometry_sequence_dir(root, 0).join("calib.txt")).unwrap();
    assert_eq!(o.p[2], c.cameras[2].p_rect);
    assert!(o.tr.is_some());
    // Camera-2 poses = camera-0 poses moved by -P_rect_02[0,3]/fx along their x axis.
    let p0 = read_poses(odometry_poses_path(root, 0)).unwrap();
    let p2 = read_poses(poses_cam2_path(root, 0)).unwrap();
    assert_eq!(p0.len(), 3);
    let b2 = -c.cameras[2].p_rect[0][3] / fx;
    for (a, b) in p0.iter().zip(&p2) {
        for r in 0..3 {
            let want = a[r][3] + a[r][0] * b2;
            assert!(
                (b[r][3] - want).abs() < 2e-5,
                "camera-2 position off: {} vs {want}",
                b[r][3]
            );
        }
    }
}

#[test]
fn splits_read_back_and_open_as_datasets() {
    let (dir, s) = make(Preset::Tiny, 2, 3, 7, Trajectory::Generated);
    let root = dir.path();
    let sp = root.join("splits/synth");
    let (train, val, test) = (
        read_raw_split(sp.join("train_files.txt")).unwrap(),
        read_raw_split(sp.join("val_files.txt")).unwrap(),
        read_raw_split(sp.join("test_files.txt")).unwrap(),
    );
    assert_eq!(
        s.splits[0],
        ("synth".to_string(), train.len(), val.len(), test.len())
    );
    // Drives 1-2 give frames 1..=5 (neighbours inside), frame 5 is val; drive 3 is test.
    assert_eq!((train.len(), val.len(), test.len()), (8, 2, 7));
    for l in train.iter().chain(&val) {
        assert!(
            l.frame >= 1 && l.frame <= 5 && !l.folder.ends_with("drive_0003_sync"),
            "{}",
            l.to_line()
        );
    }
    assert!(test
        .iter()
        .all(|l| l.folder.ends_with("drive_0003_sync") && l.side == Side::Left));
    assert!(
        train.iter().any(|l| l.side == Side::Right) && train.iter().any(|l| l.side == Side::Left)
    );
    let odo = read_odom_split(root.join("splits/synth_odom/train_files.txt")).unwrap();
    assert_eq!(odo.len(), train.len());
    assert_eq!(
        (odo[0].sequence, odo[0].frame, odo[0].side),
        (0, train[0].frame, train[0].side)
    );

    // The readers' datasets accept the layout and every snippet resolves.
    let opts = DatasetOptions {
        split: Some(sp.join("train_files.txt")),
        ..Default::default()
    };
    let ds = open_dataset(root.to_str().unwrap(), &opts).unwrap();
    assert_eq!(ds.kind(), DatasetKind::KittiRaw);
    assert_eq!(ds.len(), train.len());
    for i in 0..ds.len() {
        let sn = ds.snippet(i).unwrap();
        assert_eq!(sn.frames.len(), 3);
        for f in &sn.frames {
            assert!(!ds.read(&f.key).unwrap().is_empty());
        }
    }
    let opts = DatasetOptions {
        split: Some(root.join("splits/synth_odom/val_files.txt")),
        ..Default::default()
    };
    let ds = open_dataset(root.join("odometry").to_str().unwrap(), &opts).unwrap();
    assert_eq!(ds.kind(), DatasetKind::KittiOdometry);
    assert_eq!(ds.len(), 2);
    ds.snippet(0).unwrap();
}

#[test]
fn single_drive_keeps_test_frames_out_of_training_snippets() {
    let (dir, s) = make(Preset::Tiny, 2, 1, 5, Trajectory::Generated);
    // Last fifth (frame 4) is test; train/val frames need +1 below 4.
    assert_eq!(s.splits[0].3, 1);
    let train = read_raw_split(dir.path().join("splits/synth/train_files.txt")).unwrap();
    assert_eq!(
        train.iter().map(|l| l.frame).collect::<Vec<_>>(),
        vec![1, 2]
    );
}

#[test]
fn presets_parse_from_their_names() {
    for name in Preset::NAMES {
        let p: Preset = name.parse().unwrap();
        assert_eq!(p.name(), name);
    }
    assert_eq!("KITTI".parse::<Preset>().unwrap().size(), (1242, 375));
    let e = "huge".parse::<Preset>().unwrap_err().to_string();
    assert!(e.contains("huge") && e.contains("tiny"), "{e}");
}

#[test]
fn bad_options_and_inputs_name_the_problem() {
    let dir = tempfile::tempdir().unwrap();
    let mut o = SynthOptions::new(dir.path().join("out"));
    o.frames_per_drive = 0;
    assert!(matches!(
        generate(&o, &|_, _| {}),
        Err(SynthError::Invalid(_))
    ));

    // Missing poses file.
    let poses = dir.path().join("poses");
    std::fs::create_dir_all(&poses).unwrap();
    o.frames_per_drive = 2;
    o.trajectory = Trajectory::Kitti {
        poses_dir: poses.clone(),
        sequence: 7,
        start: 0,
        step: 1,
    };
    let e = generate(&o, &|_, _| {}).unwrap_err().to_string();
    assert!(e.contains("07.txt"), "{e}");

    // Malformed line: file and line named.
    std::fs::write(
        poses.join("07.txt"),
        "1 0 0 0 0 1 0 0 0 0 1 0\n1 0 0 0 0 1 0 0 0 0 1\n",
    )
    .unwrap();
    let e = generate(&o, &|_, _| {}).unwrap_err().to_string();
    assert!(e.contains("07.txt") && e.contains(":2"), "{e}");

    // Too few poses for the drives asked for.
    std::fs::write(poses.join("07.txt"), "1 0 0 0 0 1 0 0 0 0 1 0\n").unwrap();
    let e = generate(&o, &|_, _| {}).unwrap_err().to_string();
    assert!(e.contains("07.txt") && e.contains("1 poses"), "{e}");

    // An output path that is a file.
    let file = dir.path().join("plain_file");
    std::fs::write(&file, "x").unwrap();
    let o = SynthOptions::new(&file);
    let e = generate(&o, &|_, _| {}).unwrap_err().to_string();
    assert!(e.contains("plain_file"), "{e}");
}
