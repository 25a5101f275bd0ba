//! Fuzz targets for every parser that reads a file a user (or an attacker) hands scipad:
//! calibration, split, pose and Velodyne files, images and depth PNGs, `.npy` / `.npz` /
//! `.mat` ground truth, checkpoint manifests, evaluation indexes, store URLs and the training
//! configuration.
//!
//! Each target takes arbitrary bytes and must return (an error is fine) without panicking,
//! looping or allocating without bound. The same functions run under libFuzzer
//! (`fuzz/`, nightly, `scripts/fuzz.sh`) and in the stable replay test (`tests/replay.rs`),
//! which feeds every file of `fuzz/corpus/<target>/` to its target under an allocation cap.

use std::io::Write;
use std::path::{Path, PathBuf};

use scipad_data::calib::{CamToCam, OdometryCalib, VeloToCam};

/// One fuzz target: its name (the corpus folder and the cargo-fuzz binary) and its body.
pub struct Target {
    pub name: &'static str,
    pub run: fn(&[u8]),
}

/// Every target, in corpus order.
pub const TARGETS: &[Target] = &[
    Target {
        name: "calib",
        run: calib,
    },
    Target {
        name: "split",
        run: split,
    },
    Target {
        name: "poses",
        run: poses,
    },
    Target {
        name: "odometry_eval",
        run: odometry_eval,
    },
    Target {
        name: "velodyne",
        run: velodyne,
    },
    Target {
        name: "image",
        run: image,
    },
    Target {
        name: "depth_png",
        run: depth_png,
    },
    Target {
        name: "intrinsics",
        run: intrinsics,
    },
    Target {
        name: "npy",
        run: npy,
    },
    Target {
        name: "npz",
        run: npz,
    },
    Target {
        name: "mat",
        run: mat,
    },
    Target {
        name: "manifest",
        run: manifest,
    },
    Target {
        name: "store_url",
        run: store_url,
    },
    #[cfg(feature = "train")]
    Target {
        name: "config",
        run: config,
    },
];

/// The target called `name`.
pub fn target(name: &str) -> Option<&'static Target> {
    TARGETS.iter().find(|t| t.name == name)
}

fn text(data: &[u8]) -> std::borrow::Cow<'_, str> {
    String::from_utf8_lossy(data)
}

/// The three KITTI calibration parsers on the same text (the keys differ; the line
/// grammar is shared), and a projection of a few points through whatever parsed.
pub fn calib(data: &[u8]) {
    let t = text(data);
    let cam = CamToCam::parse("calib_cam_to_cam.txt", &t);
    let velo = VeloToCam::parse("calib_velo_to_cam.txt", &t);
    let _ = OdometryCalib::parse("calib.txt", &t);
    if let (Ok(cam), Ok(velo)) = (cam, velo) {
        let points = [
            [5.0, 0.5, -0.2, 1.0],
            [f32::NAN, 1.0, 0.0, 0.5],
            [1e30, -1e30, 0.0, 0.0],
        ];
        for c in 0..4 {
            let _ = scipad_data::velodyne::project_to_depth_map_with(&cam, &velo, &points, c, true);
        }
    }
}

/// Split files (KITTI Raw and Odometry lines).
pub fn split(data: &[u8]) {
    let _ = scipad_data::split::parse_split("test_files.txt", &text(data));
}

/// KITTI pose files, through both readers (the data layer's and the evaluation's).
pub fn poses(data: &[u8]) {
    let t = text(data);
    let _ = scipad_data::odometry::parse_poses("poses/09.txt", &t);
    let _ = scipad_eval::odometry::parse_kitti_poses(&t, Path::new("poses/09.txt"));
}

/// Two pose files (split at the first `|` byte) scored against each other with every
/// alignment: NaN and degenerate trajectories must be errors or numbers, never a panic.
pub fn odometry_eval(data: &[u8]) {
    use scipad_eval::odometry::{evaluate_odometry, parse_kitti_poses, Alignment};
    let cut = data.iter().position(|&b| b == b'|').unwrap_or(data.len());
    let (a, b) = (&data[..cut], data.get(cut + 1..).unwrap_or(&[]));
    let (Ok(gt), Ok(pred)) = (
        parse_kitti_poses(&text(a), Path::new("gt.txt")),
        parse_kitti_poses(&text(b), Path::new("pred.txt")),
    ) else {
        return;
    };
    // The metrics walk every frame pair: keep the work per input small.
    if gt.len() > 2000 {
        return;
    }
    for align in [
        Alignment::None,
        Alignment::Scale,
        Alignment::SixDof,
        Alignment::SevenDof,
    ] {
        let _ = evaluate_odometry(&gt, &pred, align);
    }
    let _ = scipad_eval::odometry::snippet_ate(
        &gt,
        &pred,
        scipad_eval::odometry::MONODEPTH2_TRACK_LENGTH,
    );
}

/// Velodyne `.bin` scans, parsed and projected with a fixed, valid calibration.
pub fn velodyne(data: &[u8]) {
    let Ok(points) = scipad_data::velodyne::parse_velodyne("0000000000.bin", data) else {
        return;
    };
    let cam = CamToCam::parse("calib_cam_to_cam.txt", SEED_CAM_TO_CAM).expect("seed calibration");
    let velo =
        VeloToCam::parse("calib_velo_to_cam.txt", SEED_VELO_TO_CAM).expect("seed calibration");
    for vel_depth in [false, true] {
        let _ =
            scipad_data::velodyne::project_to_depth_map_with(&cam, &velo, &points, 2, vel_depth);
    }
}

/// PNG and JPEG frames.
pub fn image(data: &[u8]) {
    let _ = scipad_data::decode::decode_rgb8(data, Path::new("image_02/data/0000000000.png"));
}

/// KITTI's 16-bit improved ground-truth PNGs.
pub fn depth_png(data: &[u8]) {
    let _ = scipad_data::depth_png::decode_depth_png("proj_depth/groundtruth/0000000005.png", data);
}

/// The intrinsics file of a folder of one's own frames.
pub fn intrinsics(data: &[u8]) {
    let _ = scipad_data::own_frames::parse_intrinsics("intrinsics.json", &text(data));
}

/// `.npy` predictions (`disp.npy`).
pub fn npy(data: &[u8]) {
    let path = scratch_file("npy", data);
    let _ = scipad_eval::npy::read_npy(&path);
    let _ = scipad_eval::npy::read_npy_images(&path);
}

/// `.npz` archives, including Monodepth2's pickled `gt_depths.npz`.
pub fn npz(data: &[u8]) {
    let path = scratch_file("npz", data);
    let _ = scipad_eval::npy::read_gt_depths_npz(&path);
    let _ = scipad_eval::npy::read_npz_array(&path, "data");
}

/// MATLAB level-5 `.mat` files (Make3D ground truth).
pub fn mat(data: &[u8]) {
    let path = scratch_file("mat", data);
    let _ = scipad_eval::make3d::read_make3d_depth(&path);
}

/// Checkpoint manifests and evaluation records, as the store reads them.
pub fn manifest(data: &[u8]) {
    if let Ok(m) = serde_json::from_slice::<scipad_store::Manifest>(data) {
        let _ = m.meta();
        let _ = m.total_size();
    }
    let _ = serde_json::from_slice::<scipad_store::EvalIndex>(data);
    let _ = serde_json::from_slice::<scipad_store::EvalResult>(data);
}

/// `--store` URLs.
pub fn store_url(data: &[u8]) {
    let _ = scipad_store::StoreUrl::parse(&text(data));
}

/// A user's configuration file (merged over the default) and a `--set key=value` override.
#[cfg(feature = "train")]
pub fn config(data: &[u8]) {
    use scipad_train::config::TrainConfig;
    let path = scratch_file("toml", data);
    let _ = TrainConfig::load(Some(&path), &[]);
    let t = text(data);
    if let Some(line) = t.lines().next() {
        let _ = TrainConfig::load(None, &[line.to_string()]);
    }
}

/// Writes `data` to this process's scratch file for readers that take a path.
fn scratch_file(ext: &str, data: &[u8]) -> PathBuf {
    let path = std::env::temp_dir().join(format!(
        "scipad-fuzz-{}-{:?}.{ext}",
        std::process::id(),
        std::thread::current().id()
    ));
    let mut f = std::fs::File::create(&path).expect("temporary folder is writable");
    f.write_all(data).expect("temporary folder is writable");
    path
}

/// A valid `calib_cam_to_cam.txt` (the shape of KITTI's 2011_09_26 file; the velodyne target
/// projects through it).
pub const SEED_CAM_TO_CAM: &str = "\
calib_time: 09-Jan-2012 13:57:47
corner_dist: 9.950000e-02
S_00: 1.392000e+03 5.120000e+02
K_00: 9.842439e+02 0.000000e+00 6.900000e+02 0.000000e+00 9.808141e+02 2.331966e+02 0.000000e+00 0.000000e+00 1.000000e+00
D_00: -3.728755e-01 2.037299e-01 2.219027e-03 1.383707e-03 -7.233722e-02
R_00: 1.000000e+00 0.000000e+00 0.000000e+00 0.000000e+00 1.000000e+00 0.000000e+00 0.000000e+00 0.000000e+00 1.000000e+00
T_00: 2.573699e-16 -1.059758e-16 1.614870e-16
S_rect_00: 1.242000e+03 3.750000e+02
R_rect_00: 9.999239e-01 9.837760e-03 -7.445048e-03 -9.869795e-03 9.999421e-01 -4.278459e-03 7.402527e-03 4.351614e-03 9.999631e-01
P_rect_00: 7.215377e+02 0.000000e+00 6.095593e+02 0.000000e+00 0.000000e+00 7.215377e+02 1.728540e+02 0.000000e+00 0.000000e+00 0.000000e+00 1.000000e+00 0.000000e+00
S_rect_01: 1.242000e+03 3.750000e+02
R_rect_01: 1 0 0 0 1 0 0 0 1
P_rect_01: 7.215377e+02 0.000000e+00 6.095593e+02 -3.875744e+02 0.000000e+00 7.215377e+02 1.728540e+02 0.000000e+00 0.000000e+00 0.000000e+00 1.000000e+00 0.000000e+00
S_rect_02: 1.242000e+03 3.750000e+02
R_rect_02: 1 0 0 0 1 0 0 0 1
P_rect_02: 7.215377e+02 0.000000e+00 6.095593e+02 4.485728e+01 0.000000e+00 7.215377e+02 1.728540e+02 2.163791e-01 0.000000e+00 0.000000e+00 1.000000e+00 2.745884e-03
S_rect_03: 1.242000e+03 3.750000e+02
R_rect_03: 1 0 0 0 1 0 0 0 1
P_rect_03: 7.215377e+02 0.000000e+00 6.095593e+02 -3.395242e+02 0.000000e+00 7.215377e+02 1.728540e+02 2.199936e+00 0.000000e+00 0.000000e+00 1.000000e+00 2.729905e-03
";

/// A valid `calib_velo_to_cam.txt`.
pub const SEED_VELO_TO_CAM: &str = "\
calib_time: 15-Mar-2012 11:37:16
R: 7.533745e-03 -9.999714e-01 -6.166020e-04 1.480249e-02 7.280733e-04 -9.998902e-01 9.998621e-01 7.523790e-03 1.480755e-02
T: -4.069766e-03 -7.631618e-02 -2.717806e-01
delta_f: 0.000000e+00 0.000000e+00
delta_c: 0.000000e+00 0.000000e+00
";
