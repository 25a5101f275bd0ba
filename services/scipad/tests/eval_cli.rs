//! `scipad-eval` as users run it: real processes, real files, numbers checked against the
//! library (and by hand).

use std::path::{Path, PathBuf};
use std::process::{Command, Output};

use scipad_eval::depth::DepthImage;
use scipad_eval::make3d;
use scipad_eval::npy::{
    read_gt_depths_npz, read_npy_images, write_gt_depths_npz, write_npy_images,
};
use scipad_eval::odometry::{format_kitti_poses, read_kitti_poses, Pose};
use scipad_eval::protocol::{evaluate_depth_predictions, Protocol};
use scipad_synth::{generate, SynthOptions};
use scipad_testkit::process::{ok, text};
use serde_json::Value;

fn eval(args: &[&str], cwd: &Path) -> Output {
    Command::new(env!("CARGO_BIN_EXE_scipad-eval"))
        .args(args)
        .current_dir(cwd)
        .output()
        .expect("scipad-eval starts")
}

/// A clean failure: exit status 1, the needle in stderr, no panic.
fn fails_naming(o: &Output, needle: &str) {
    let err = String::from_utf8_lossy(&o.stderr);
    assert_eq!(o.status.code(), Some(1), "{}", text(o));
    assert!(
        err.contains("scipad-eval: error:") && err.contains(needle),
        "stderr does not name {needle}:\n{err}"
    );
    assert!(!err.contains("panicked"), "{err}");
}

fn json(path: &Path) -> Value {
    serde_json::from_str(&std::fs::read_to_string(path).unwrap()).unwrap()
}

fn map(h: usize, w: usize, f: impl Fn(usize, usize) -> f32) -> DepthImage {
    DepthImage::new(h, w, (0..h * w).map(|i| f(i / w, i % w)).collect())
}

const METRICS: [&str; 7] = ["abs_rel", "sq_rel", "rmse", "rmse_log", "a1", "a2", "a3"];

#[test]
fn depth_matches_the_library_and_a_consistent_prediction_scores_zero() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    // Ground truth of two sizes (an object array), predictions of a third.
    let gt = vec![
        map(30, 90, |r, c| {
            if (r + c) % 3 == 0 {
                0.0
            } else {
                2.0 + (r * 90 + c) as f32 * 0.02
            }
        }),
        map(36, 100, |r, c| {
            if (r * c) % 5 == 1 {
                0.0
            } else {
                5.0 + ((r * 7 + c * 3) % 70) as f32
            }
        }),
        map(30, 90, |r, c| {
            1.0 + (r as f32 * 0.5 + c as f32 * 0.3) % 60.0
        }),
    ];
    let pred: Vec<DepthImage> = (0..3)
        .map(|k| {
            map(16, 48, |r, c| {
                0.01 + ((r * 13 + c * 7 + k * 5) % 17) as f32 * 0.01
            })
        })
        .collect();
    write_gt_depths_npz(d.join("gt_depths.npz"), &gt).unwrap();
    write_npy_images(d.join("disp.npy"), &pred).unwrap();

    for (protocol, median, args) in [
        (Protocol::Eigen, true, vec![]),
        (
            Protocol::Benchmark,
            false,
            vec!["--protocol", "benchmark", "--no-median"],
        ),
    ] {
        let mut a = vec![
            "depth",
            "--pred",
            "disp.npy",
            "--gt",
            "gt_depths.npz",
            "--json",
            "r.json",
        ];
        a.extend(args);
        let t = ok(&eval(&a, d));
        assert!(t.contains("abs_rel") && t.contains("3 images"), "{t}");
        let report = json(&d.join("r.json"));
        let expected = evaluate_depth_predictions(&pred, &gt, protocol, median).unwrap();
        let e = serde_json::to_value(expected.mean).unwrap();
        for m in METRICS {
            let (got, want) = (report["mean"][m].as_f64().unwrap(), e[m].as_f64().unwrap());
            assert!(
                (got - want).abs() <= 1e-12 * want.abs().max(1.0),
                "{protocol} {m}: {got} vs {want}"
            );
        }
        assert_eq!(report["images"], 3);
        assert_eq!(report["ratios"].is_null(), !median);
    }

    // Hand-checkable: disparity = 1 / gt at the ground truth's size → no error at all.
    let gt = vec![map(40, 120, |r, c| {
        if c % 4 == 0 {
            0.0
        } else {
            3.0 + (r + c) as f32 * 0.4
        }
    })];
    let disp = vec![map(40, 120, |r, c| {
        let g = gt[0].get(r, c);
        if g > 0.0 {
            1.0 / g
        } else {
            0.5
        }
    })];
    write_gt_depths_npz(d.join("gt1.npz"), &gt).unwrap();
    write_npy_images(d.join("disp1.npy"), &disp).unwrap();
    ok(&eval(
        &[
            "depth",
            "--pred",
            "disp1.npy",
            "--gt",
            "gt1.npz",
            "--json",
            "one.json",
        ],
        d,
    ));
    let r = json(&d.join("one.json"));
    assert!(r["mean"]["abs_rel"].as_f64().unwrap() < 1e-6, "{r}");
    assert!(r["mean"]["rmse"].as_f64().unwrap() < 1e-4, "{r}");
    assert_eq!(r["mean"]["a1"].as_f64().unwrap(), 1.0);
}

#[test]
fn depth_bad_inputs_are_errors_naming_the_file() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    let m = map(20, 60, |r, c| 1.0 + (r + c) as f32);
    write_npy_images(d.join("three.npy"), &[m.clone(), m.clone(), m.clone()]).unwrap();
    write_gt_depths_npz(d.join("two.npz"), &[m.clone(), m]).unwrap();
    std::fs::write(d.join("corrupt.npy"), b"\x93NUMPY\x01\x00garbage").unwrap();

    let o = eval(&["depth", "--pred", "three.npy", "--gt", "two.npz"], d);
    fails_naming(&o, "three.npy");
    assert!(String::from_utf8_lossy(&o.stderr).contains("two.npz"));
    fails_naming(
        &eval(&["depth", "--pred", "missing.npy", "--gt", "two.npz"], d),
        "missing.npy",
    );
    fails_naming(
        &eval(&["depth", "--pred", "three.npy", "--gt", "nope.npz"], d),
        "nope.npz",
    );
    fails_naming(
        &eval(&["depth", "--pred", "corrupt.npy", "--gt", "two.npz"], d),
        "corrupt.npy",
    );
    // A bad flag value names the flag (clap's exit status 2).
    let o = eval(
        &["depth", "--pred", "a", "--gt", "b", "--protocol", "nyu"],
        d,
    );
    assert!(!o.status.success() && String::from_utf8_lossy(&o.stderr).contains("nyu"));
}

fn kitti_09() -> Option<PathBuf> {
    let p = PathBuf::from(concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/../../../shared/data/kitti/poses/09.txt"
    ));
    if p.is_file() {
        Some(p)
    } else {
        eprintln!("skipping: {} is absent", p.display());
        None
    }
}

#[test]
fn odom_on_the_real_sequence_09() {
    let Some(gt) = kitti_09() else { return };
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    let gt_s = gt.to_str().unwrap();

    let t = ok(&eval(
        &["odom", "--pred", gt_s, "--gt", gt_s, "--json", "same.json"],
        d,
    ));
    assert!(t.contains("Translational error"), "{t}");
    let r = json(&d.join("same.json"));
    assert!(r["num_segments"].as_u64().unwrap() > 100, "{r}");
    for k in ["e_t_percent", "e_r_deg_per_100m", "ate_m", "rpe_trans_m"] {
        assert!(r[k].as_f64().unwrap().abs() < 1e-6, "{k}: {r}");
    }

    // A drifting copy: a growing sideways error the 7-DoF alignment cannot remove.
    let poses = read_kitti_poses(&gt).unwrap();
    let n = poses.len() as f64;
    let drift: Vec<Pose> = poses
        .iter()
        .enumerate()
        .map(|(i, p)| {
            let f = i as f64 / n;
            let mut q = *p;
            q.translation[0] += 20.0 * f * f;
            q.translation[2] += 3.0 * (6.0 * f).sin();
            q
        })
        .collect();
    std::fs::write(d.join("drift.txt"), format_kitti_poses(&drift)).unwrap();
    ok(&eval(
        &[
            "odom",
            "--pred",
            "drift.txt",
            "--gt",
            gt_s,
            "--json",
            "drift.json",
        ],
        d,
    ));
    let r = json(&d.join("drift.json"));
    assert!(r["e_t_percent"].as_f64().unwrap() > 0.1, "{r}");
    assert!(r["ate_m"].as_f64().unwrap() > 0.1, "{r}");
    assert_eq!(r["alignment"], "7dof");

    // A malformed line: file and line named.
    let text = std::fs::read_to_string(&gt).unwrap();
    let mut lines: Vec<&str> = text.lines().take(10).collect();
    lines[2] = "1 0 0 0 0 1 0 0 0 0 1";
    std::fs::write(d.join("bad.txt"), lines.join("\n")).unwrap();
    fails_naming(
        &eval(&["odom", "--pred", "bad.txt", "--gt", gt_s], d),
        "bad.txt:3",
    );
    // Different lengths name both files.
    std::fs::write(d.join("short.txt"), format_kitti_poses(&poses[..100])).unwrap();
    fails_naming(
        &eval(&["odom", "--pred", "short.txt", "--gt", gt_s], d),
        "short.txt",
    );
}

/// A tiny synthetic set (2 drives × 6 frames, 192×64): the test split is drive 2's frames.
fn synth(dir: &Path) -> PathBuf {
    let out = dir.join("synth");
    let mut o = SynthOptions::new(&out);
    o.drives = 2;
    o.frames_per_drive = 6;
    o.size = Some((192, 64));
    generate(&o, &|_, _| {}).unwrap();
    out
}

#[test]
fn export_gt_writes_native_size_maps_as_monodepth2() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    let root = synth(d);
    let drive = "2000_01_01/2000_01_01_drive_0001_sync";
    std::fs::write(
        d.join("split.txt"),
        format!("{drive} 0000000002 l\n{drive} 4 r\n"),
    )
    .unwrap();
    let base = ["export-gt", "--data", "synth", "--split-file", "split.txt"];
    let run = |extra: &[&str]| {
        let mut a = base.to_vec();
        a.extend_from_slice(extra);
        ok(&eval(&a, d))
    };
    let t = run(&["--split", "eigen", "--out", "x.npz"]);
    assert!(t.contains("2 ground-truth maps"), "{t}");
    run(&[
        "--split",
        "eigen",
        "--velo-depth",
        "camera-z",
        "--out",
        "z.npz",
    ]);
    run(&["--split", "eigen_benchmark", "--out", "b.npz"]);
    let (x, z, b) = (
        read_gt_depths_npz(d.join("x.npz")).unwrap(),
        read_gt_depths_npz(d.join("z.npz")).unwrap(),
        read_gt_depths_npz(d.join("b.npz")).unwrap(),
    );
    for maps in [&x, &z, &b] {
        assert_eq!(maps.len(), 2);
        for m in maps.iter() {
            assert_eq!((m.height, m.width), (64, 192));
            assert!(m.data.iter().filter(|&&v| v > 0.0).count() > 100);
        }
    }

    // camera-z is the data layer's projection, bit for bit.
    let source = scipad_data::source::open_source(root.to_str().unwrap(), None).unwrap();
    let lines = scipad_data::split::read_raw_split(d.join("split.txt")).unwrap();
    for (line, m) in lines.iter().zip(&z) {
        let want = scipad_data::raw::velodyne_depth(source.as_ref(), line).unwrap();
        assert_eq!(m.data, want.data);
    }
    // velodyne-x: the synthetic Velodyne sits 0.27 m behind the cameras, so x = z + 0.27.
    let mut diffs: Vec<f32> = x[0]
        .data
        .iter()
        .zip(&z[0].data)
        .filter(|(a, b)| **a > 0.0 && **b > 0.0)
        .map(|(a, b)| a - b)
        .collect();
    diffs.sort_by(f32::total_cmp);
    let med = diffs[diffs.len() / 2];
    assert!((med - 0.27).abs() < 0.01, "median x - z = {med}");
    // eigen_benchmark reads image_02 for `l`, image_03 for `r`.
    for (cam, frame, m) in [(2, 2, &b[0]), (3, 4, &b[1])] {
        let png = root.join(format!(
            "{drive}/proj_depth/groundtruth/image_0{cam}/{frame:010}.png"
        ));
        assert_eq!(
            m.data,
            scipad_data::depth_png::read_depth_png(png).unwrap().data
        );
    }

    // Errors name the file.
    std::fs::write(d.join("missing.txt"), format!("{drive} 0000000099 l\n")).unwrap();
    let o = eval(
        &[
            "export-gt",
            "--data",
            "synth",
            "--split",
            "eigen",
            "--split-file",
            "missing.txt",
            "--out",
            "m.npz",
        ],
        d,
    );
    fails_naming(&o, "0000000099.bin");
    std::fs::write(d.join("bad.txt"), format!("{drive} 2 l\n{drive} two l\n")).unwrap();
    let o = eval(
        &[
            "export-gt",
            "--data",
            "synth",
            "--split",
            "eigen",
            "--split-file",
            "bad.txt",
            "--out",
            "m.npz",
        ],
        d,
    );
    fails_naming(&o, "bad.txt:2");
}

#[test]
fn checkpoint_evaluates_depth_and_odometry_on_the_synthetic_set() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    synth(d);
    let train = Command::new(env!("CARGO_BIN_EXE_scipad-worker"))
        .args([
            "--data",
            "synth",
            "--max-steps",
            "1",
            "--store",
            "store",
            "--batch-size",
            "2",
            "--name",
            "ev",
            "--no-progress",
            "--set",
            "model.size=tiny",
            "--set",
            "data.height=64",
            "--set",
            "data.width=192",
        ])
        .current_dir(d)
        .env("RUST_LOG", "warn")
        .output()
        .unwrap();
    ok(&train);
    let ck = "store/runs/ev/checkpoints/0000000001";

    let t = ok(&eval(
        &[
            "checkpoint",
            "--ckpt",
            ck,
            "--data",
            "synth",
            "--split",
            "synth",
            "--batch-size",
            "4",
            "--out",
            "out",
            "--json",
            "r.json",
        ],
        d,
    ));
    assert!(
        t.contains("abs_rel") && t.contains("Translational error"),
        "{t}"
    );
    assert!(t.contains("note: ") && t.contains("poses_cam2.txt"), "{t}");
    let r = json(&d.join("r.json"));
    assert_eq!(r["depth"]["images"], 6);
    for m in METRICS {
        let v = r["depth"]["mean"][m].as_f64().unwrap();
        assert!(v.is_finite() && v >= 0.0, "{m}: {r}");
    }
    // Where the time went: every depth frame counted, each part measured, all within the total.
    let timing = &r["timing"];
    assert_eq!(timing["depth_frames"], 6, "{timing}");
    let part = |k: &str| timing[k].as_f64().unwrap();
    for k in ["load_s", "inference_s", "ground_truth_s", "scoring_s"] {
        assert!(part(k) > 0.0, "{k}: {timing}");
    }
    let parts = part("load_s") + part("inference_s") + part("ground_truth_s") + part("scoring_s");
    assert!(parts <= part("total_s"), "{timing}");
    assert!(
        t.contains("frames/s") && t.contains("evaluation took"),
        "{t}"
    );
    let disp = read_npy_images(d.join("out/disp.npy")).unwrap();
    assert_eq!((disp.len(), disp[0].height, disp[0].width), (6, 64, 192));
    assert!(r["synthetic"].as_bool().unwrap());
    let seqs = r["odometry"].as_array().unwrap();
    assert_eq!(seqs.len(), 1);
    assert_eq!(seqs[0]["frames"], 6);
    for k in ["ate_m", "rpe_trans_m", "rpe_rot_deg"] {
        assert!(
            seqs[0]["report"][k].as_f64().unwrap().is_finite(),
            "{k}: {r}"
        );
    }
    let traj = d.join("out/2000_01_01_drive_0002_sync.txt");
    assert_eq!(std::fs::read_to_string(&traj).unwrap().lines().count(), 6);
    assert_eq!(read_kitti_poses(&traj).unwrap()[0], Pose::IDENTITY);

    // Make3D zero-shot (`--split make3d`): portrait JPEGs and 55x305x4 depth grids.
    let m3 = d.join("make3d");
    std::fs::create_dir_all(m3.join("Test134")).unwrap();
    std::fs::create_dir_all(m3.join("Gridlaserdata")).unwrap();
    for (n, name) in ["a", "b", "c"].iter().enumerate() {
        let img = image::RgbImage::from_fn(90, 120, |x, y| {
            image::Rgb([
                (x * 3 + n as u32 * 40) as u8,
                (y * 2) as u8,
                ((x ^ y) * 5) as u8,
            ])
        });
        img.save(m3.join(format!("Test134/img-{name}.jpg")))
            .unwrap();
        // Column-major; channel 3 is depth: 2..60 m, a few out of range (0 and >= 70).
        let mut grid = vec![0f64; 55 * 305 * 4];
        for c in 0..305 {
            for r in 0..55 {
                let depth = match (r + c + n) % 37 {
                    0 => 0.0,
                    1 => 75.0,
                    k => 2.0 + k as f64 * 1.6,
                };
                grid[r + 55 * (c + 305 * 3)] = depth;
            }
        }
        std::fs::write(
            m3.join(format!("Gridlaserdata/depth_sph_corr-{name}.mat")),
            make3d::write_mat_v5("Position3DGrid", &[55, 305, 4], &grid),
        )
        .unwrap();
    }
    let t = ok(&eval(
        &[
            "checkpoint",
            "--ckpt",
            ck,
            "--data",
            "make3d",
            "--split",
            "make3d",
            "--out",
            "out3d",
            "--json",
            "m3.json",
            "--report",
        ],
        d,
    ));
    assert!(t.contains("log10") && t.contains("Make3D"), "{t}");
    let r = json(&d.join("m3.json"));
    assert_eq!(r["depth"]["images"], 3, "{r}");
    let disp = read_npy_images(d.join("out3d/disp.npy")).unwrap();
    assert_eq!((disp.len(), disp[0].height, disp[0].width), (3, 64, 192));
    // The checkpoint's numbers are exactly the file interface's on its own predictions.
    ok(&eval(
        &[
            "depth",
            "--pred",
            "out3d/disp.npy",
            "--gt",
            "make3d",
            "--protocol",
            "make3d",
            "--json",
            "m3files.json",
        ],
        d,
    ));
    let f = json(&d.join("m3files.json"));
    assert_eq!(r["depth"]["mean"], f["mean"], "checkpoint {r}\nfiles {f}");
    fails_naming(
        &eval(
            &[
                "checkpoint",
                "--ckpt",
                ck,
                "--data",
                "make3d",
                "--split",
                "make3d",
                "--kind",
                "odom",
            ],
            d,
        ),
        "depth only",
    );

    // The same drive through the Odometry layout (sequence 01, poses/01.txt).
    ok(&eval(
        &[
            "checkpoint",
            "--ckpt",
            ck,
            "--data",
            "synth",
            "--split",
            "synth_odom",
            "--kind",
            "odom",
            "--out",
            "odom",
            "--json",
            "o.json",
        ],
        d,
    ));
    let r = json(&d.join("o.json"));
    assert!(r["depth"].is_null());
    assert_eq!(r["odometry"][0]["sequence"], "01");
    assert_eq!(
        std::fs::read_to_string(d.join("odom/01.txt"))
            .unwrap()
            .lines()
            .count(),
        6
    );

    // Clear errors.
    fails_naming(
        &eval(
            &[
                "checkpoint",
                "--ckpt",
                "no-such-ckpt",
                "--data",
                "synth",
                "--split",
                "synth",
            ],
            d,
        ),
        "no-such-ckpt",
    );
    fails_naming(
        &eval(
            &[
                "checkpoint",
                "--ckpt",
                ck,
                "--data",
                "synth",
                "--split",
                "nope",
            ],
            d,
        ),
        "splits/nope/test_files.txt",
    );
    fails_naming(
        &eval(
            &[
                "checkpoint",
                "--ckpt",
                ck,
                "--data",
                "synth",
                "--split",
                "synth_odom",
                "--kind",
                "depth",
            ],
            d,
        ),
        "Odometry split",
    );
}

/// SCIPaD's framework trained with the synthetic set's semantic labels (the triplet loss on),
/// then scored with its multi-frame student (frame -1 through the PoseNet and the cost
/// volume) and, with --teacher, its single-frame DepthNet.
#[test]
fn a_multi_frame_checkpoint_is_scored_with_its_student_or_on_request_its_teacher() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    synth(d);
    let train = |labels: &str, name: &str| {
        Command::new(env!("CARGO_BIN_EXE_scipad-worker"))
            .args([
                "--data",
                "synth",
                "--max-steps",
                "1",
                "--store",
                "store",
                "--batch-size",
                "2",
                "--name",
                name,
                "--no-progress",
                "--log-format",
                "json",
                "--set",
                "loss.preset=scipad_release",
                "--set",
                "model.size=tiny",
                "--set",
                "data.height=64",
                "--set",
                "data.width=192",
                "--set",
                &format!("data.semantic_labels={labels}"),
            ])
            .current_dir(d)
            .env("RUST_LOG", "info")
            .output()
            .unwrap()
    };
    let log = ok(&train("true", "mf"));
    // The step's triplet term is in the step's log line; without labels it is 0.
    let triplet = |log: &str| -> f64 {
        log.lines()
            .filter_map(|l| serde_json::from_str::<Value>(l).ok())
            .find_map(|v| v["fields"]["triplet"].as_f64().or(v["triplet"].as_f64()))
            .unwrap_or_else(|| panic!("no triplet in the log:\n{log}"))
    };
    assert!(triplet(&log) > 0.0, "{log}");
    assert_eq!(triplet(&ok(&train("false", "mf0"))), 0.0);

    let ck = "store/runs/mf/checkpoints/0000000001";
    let score = |extra: &[&str], out: &str| {
        let mut args = vec![
            "checkpoint",
            "--ckpt",
            ck,
            "--data",
            "synth",
            "--split",
            "synth",
            "--kind",
            "depth",
            "--protocol",
            "benchmark",
            "--batch-size",
            "4",
            "--out",
            out,
        ];
        args.extend_from_slice(extra);
        ok(&eval(&args, d))
    };
    let t = score(&[], "student");
    assert!(t.contains("depth from the multi-frame student"), "{t}");
    // Frame 0 of the drive has no frame -1.
    assert!(t.contains("1 of 6 frames have no frame -1"), "{t}");
    let t = score(&["--teacher"], "teacher");
    assert!(t.contains("depth from the single-frame teacher"), "{t}");
    let student = read_npy_images(d.join("student/disp.npy")).unwrap();
    let teacher = read_npy_images(d.join("teacher/disp.npy")).unwrap();
    assert_eq!((student.len(), teacher.len()), (6, 6));
    assert!(
        student.iter().zip(&teacher).all(|(a, b)| a.data != b.data),
        "the student and the teacher are different networks"
    );

    // `scipad infer` on the drive's frames as a sequence: the student by default, the
    // teacher on request, and the teacher's maps are the evaluation's (same network).
    let frames = "synth/2000_01_01/2000_01_01_drive_0002_sync/image_02/data";
    let infer = |extra: &[&str], out: &str| {
        let mut args = vec![
            "infer", "--ckpt", ck, "--input", frames, "--out", out, "--npy",
        ];
        args.extend_from_slice(extra);
        ok(&Command::new(env!("CARGO_BIN_EXE_scipad"))
            .args(&args)
            .current_dir(d)
            .output()
            .unwrap())
    };
    infer(&[], "inf-student");
    infer(&["--teacher"], "inf-teacher");
    let map = |dir: &str, frame: u32| {
        read_npy_images(d.join(format!("{dir}/{frame:010}_disp.npy"))).unwrap()[0].clone()
    };
    for frame in 0..6 {
        assert_ne!(
            map("inf-student", frame).data,
            map("inf-teacher", frame).data
        );
        let e = &teacher[frame as usize].data;
        let max = map("inf-teacher", frame)
            .data
            .iter()
            .zip(e)
            .map(|(a, b)| (a - b).abs())
            .fold(0f32, f32::max);
        assert!(max < 1e-5, "frame {frame}: infer and eval differ by {max}");
    }

    // Missing label files stop training with the name of the first one read.
    for drive in ["0001", "0002"] {
        std::fs::remove_dir_all(d.join(format!(
            "synth/2000_01_01/2000_01_01_drive_{drive}_sync/semantic"
        )))
        .unwrap();
    }
    let o = train("true", "mf2");
    let err = String::from_utf8_lossy(&o.stderr);
    assert_eq!(o.status.code(), Some(1), "{}", text(&o));
    assert!(
        err.contains("_sync/semantic/image_0") && err.contains(".png") && !err.contains("panicked"),
        "{err}"
    );
}

fn rot_z(a: f64) -> [[f64; 3]; 3] {
    let (s, c) = a.sin_cos();
    [[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]]
}

/// The chaining the `checkpoint` trajectories use: a perfect PoseNet's `T_{k+1<-k}` chain back
/// to the (re-based) trajectory, and they are Monodepth2's ground-truth local poses.
#[test]
fn chaining_the_true_relative_motions_gives_back_the_trajectory() {
    use scipad_eval::odometry::snippet::monodepth2_local_poses;
    use scipad_train::evaluate::chain_relative_poses;
    let abs: Vec<Pose> = (0..6)
        .map(|i| {
            let i = i as f64;
            Pose::new(rot_z(0.1 * i), [i, 0.3 * i * i, -0.2 * i])
        })
        .collect();
    let first_inv = abs[0].inverse();
    let rebased: Vec<Pose> = abs.iter().map(|p| first_inv.compose(p)).collect();
    let rel: Vec<Pose> = abs
        .windows(2)
        .map(|w| w[1].inverse().compose(&w[0]))
        .collect();
    let close = |a: &Pose, b: &Pose| {
        a.to_row_major_3x4()
            .iter()
            .zip(b.to_row_major_3x4())
            .all(|(x, y)| (x - y).abs() < 1e-9)
    };
    let chained = chain_relative_poses(&rel);
    assert_eq!(chained.len(), abs.len());
    for (a, b) in chained.iter().zip(&rebased) {
        assert!(close(a, b), "{a:?} vs {b:?}");
    }
    for (a, b) in rel.iter().zip(&monodepth2_local_poses(&abs)) {
        assert!(close(a, b), "{a:?} vs {b:?}");
    }
}
