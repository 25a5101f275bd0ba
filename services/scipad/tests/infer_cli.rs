//! `scipad infer` and `scipad-eval checkpoint --report` as users run them, on a checkpoint
//! trained for one step by `scipad-worker` (tiny networks, 64×192).

use std::path::{Path, PathBuf};
use std::process::{Command, Output};

use scipad_data::decode::decode_file;
use scipad_eval::npy::read_npy_images;
use scipad_eval::odometry::read_kitti_poses;
use scipad_synth::{generate, SynthOptions};
use scipad_testkit::process::{ok, text};
use serde_json::Value;

const PHOTO: &str = concat!(
    env!("CARGO_MANIFEST_DIR"),
    "/../../../shared/data/images/monodepth2_test_image.jpg"
);

fn run(bin: &str, args: &[&str], cwd: &Path) -> Output {
    Command::new(bin)
        .args(args)
        .current_dir(cwd)
        .env("RUST_LOG", "warn")
        .output()
        .expect("the binary starts")
}

/// A tiny synthetic set (2 drives × 6 frames, 192×64) and a checkpoint trained on it for one
/// step; returns the checkpoint folder (relative to `d`).
fn trained(d: &Path) -> PathBuf {
    let mut o = SynthOptions::new(d.join("synth"));
    o.drives = 2;
    o.frames_per_drive = 6;
    o.size = Some((192, 64));
    generate(&o, &|_, _| {}).unwrap();
    ok(&run(
        env!("CARGO_BIN_EXE_scipad-worker"),
        &[
            "--data",
            "synth",
            "--max-steps",
            "1",
            "--store",
            "store",
            "--batch-size",
            "2",
            "--name",
            "inf",
            "--no-progress",
            "--set",
            "model.size=tiny",
            "--set",
            "data.height=64",
            "--set",
            "data.width=192",
        ],
        d,
    ));
    find_checkpoint(&d.join("store")).expect("a checkpoint folder with model.bpk")
}

fn find_checkpoint(dir: &Path) -> Option<PathBuf> {
    if dir.join("model.bpk").is_file() {
        return Some(dir.to_path_buf());
    }
    let mut entries: Vec<PathBuf> = std::fs::read_dir(dir)
        .ok()?
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| p.is_dir())
        .collect();
    entries.sort();
    entries.iter().find_map(|p| find_checkpoint(p))
}

#[test]
fn infer_writes_depth_pngs_and_a_trajectory() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    let ckpt = trained(d);
    let ck = ckpt.to_str().unwrap();
    let infer = |args: &[&str]| {
        let mut a = vec!["infer", "--ckpt", ck];
        a.extend_from_slice(args);
        run(env!("CARGO_BIN_EXE_scipad"), &a, d)
    };

    // The real photo: a PNG of its size that decodes, and the .npy beside it.
    if Path::new(PHOTO).is_file() {
        let t = ok(&infer(&["--input", PHOTO, "--out", "photo", "--npy"]));
        assert!(t.contains("638x235"), "{t}");
        let png = d.join("photo/monodepth2_test_image_disp.png");
        let im = decode_file(&png).unwrap();
        assert_eq!((im.width, im.height), (638, 235));
        // The colours vary over the picture.
        assert!(im.data.chunks(3).any(|p| p != &im.data[..3]));
        let npy = read_npy_images(d.join("photo/monodepth2_test_image_disp.npy")).unwrap();
        assert_eq!((npy.len(), npy[0].height, npy[0].width), (1, 235, 638));
        assert!(npy[0].data.iter().all(|v| v.is_finite() && *v > 0.0));
    } else {
        eprintln!("skipping the real photo: {PHOTO} is absent");
    }

    // A folder of 4 synthetic frames (named so that only a numeric sort orders them).
    let frames = d.join("frames");
    std::fs::create_dir(&frames).unwrap();
    let src = d.join("synth/2000_01_01/2000_01_01_drive_0001_sync/image_02/data");
    for k in 0..4u32 {
        std::fs::copy(
            src.join(format!("{k:010}.png")),
            frames.join(format!("{}.png", [8, 9, 10, 11][k as usize])),
        )
        .unwrap();
    }
    let t = ok(&infer(&[
        "--input",
        "frames",
        "--out",
        "fo",
        "--trajectory",
    ]));
    assert!(t.contains("trajectory"), "{t}");
    for n in [8, 9, 10, 11] {
        let im = decode_file(&d.join(format!("fo/{n}_disp.png"))).unwrap();
        assert_eq!((im.width, im.height), (192, 64));
    }
    let traj = d.join("fo/trajectory.txt");
    let body = std::fs::read_to_string(&traj).unwrap();
    assert_eq!(body.lines().count(), 4, "{body}");
    let poses = read_kitti_poses(&traj).unwrap();
    assert_eq!(poses[0], scipad_eval::odometry::Pose::IDENTITY);
    assert!(poses.iter().all(|p| p.is_finite()));

    // A corrupt frame: an error naming it, non-zero exit, no panic.
    let bad = d.join("bad");
    std::fs::create_dir(&bad).unwrap();
    std::fs::copy(src.join("0000000000.png"), bad.join("0.png")).unwrap();
    let mut bytes = std::fs::read(src.join("0000000001.png")).unwrap();
    bytes.truncate(bytes.len() / 2);
    std::fs::write(bad.join("1.png"), bytes).unwrap();
    let o = infer(&["--input", "bad", "--out", "bo"]);
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(!o.status.success(), "{}", text(&o));
    assert!(err.contains("1.png") && !err.contains("panicked"), "{err}");

    // --trajectory on one image is refused.
    let o = infer(&["--input", "frames/8.png", "--out", "one", "--trajectory"]);
    assert!(!o.status.success());
    assert!(String::from_utf8_lossy(&o.stderr).contains("--trajectory"));
}

fn json(path: &Path) -> Value {
    serde_json::from_str(&std::fs::read_to_string(path).unwrap()).unwrap()
}

/// Every `src="…"` of the HTML.
fn links(html: &str) -> Vec<String> {
    html.split("src=\"")
        .skip(1)
        .map(|s| s[..s.find('"').unwrap()].to_string())
        .collect()
}

#[test]
fn checkpoint_report_has_tables_pictures_and_trajectories() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    let ckpt = trained(d);
    let t = ok(&run(
        env!("CARGO_BIN_EXE_scipad-eval"),
        &[
            "checkpoint",
            "--ckpt",
            ckpt.to_str().unwrap(),
            "--data",
            "synth",
            "--split",
            "synth",
            "--out",
            "out",
            "--json",
            "r.json",
            "--report",
            "--report-samples",
            "3",
        ],
        d,
    ));
    let html_path = d.join("out/report.html");
    assert!(
        t.contains(&format!(
            "report written to {}",
            Path::new("out/report.html").display()
        )),
        "{t}"
    );
    let html = std::fs::read_to_string(&html_path).unwrap();
    let md = std::fs::read_to_string(d.join("out/report.md")).unwrap();
    let srcs = links(&html);
    let pngs: Vec<&String> = srcs.iter().filter(|s| s.ends_with(".png")).collect();
    let svgs: Vec<&String> = srcs.iter().filter(|s| s.ends_with(".svg")).collect();
    assert_eq!(
        pngs.len(),
        9,
        "3 samples × (input, prediction, error): {srcs:?}"
    );
    assert_eq!(svgs.len(), 1, "{srcs:?}");
    for s in &srcs {
        assert!(!s.starts_with('/') && !s.contains(".."), "{s}");
        let p = d.join("out").join(s);
        assert!(p.is_file(), "{s} is missing");
        assert!(md.contains(s.as_str()), "report.md lacks {s}");
    }
    for s in &pngs {
        let im = decode_file(&d.join("out").join(s)).unwrap();
        assert_eq!((im.width, im.height), (192, 64), "{s}");
    }
    let svg = std::fs::read_to_string(d.join("out").join(svgs[0])).unwrap();
    assert!(svg.contains("class=\"gt\"") && svg.contains("class=\"pred\""));
    assert!(!html.contains("<script"));

    // The numbers of the JSON report, as the tables print them.
    let r = json(&d.join("r.json"));
    for m in ["abs_rel", "sq_rel", "rmse", "rmse_log", "a1", "a2", "a3"] {
        let v = format!("{:.3}", r["depth"]["mean"][m].as_f64().unwrap());
        assert!(
            html.contains(&format!("<td>{v}</td>")),
            "{m} {v} not in the HTML"
        );
        assert!(md.contains(&v), "{m} {v} not in the Markdown");
    }
    let seq = &r["odometry"][0];
    assert!(html.contains(seq["sequence"].as_str().unwrap()));
    for k in ["ate_m", "rpe_trans_m", "rpe_rot_deg"] {
        let v = format!("{:.4}", seq["report"][k].as_f64().unwrap());
        assert!(
            html.contains(&format!("<td>{v}</td>")),
            "{k} {v} not in the HTML"
        );
        assert!(md.contains(&v), "{k} {v} not in the Markdown");
    }
}
