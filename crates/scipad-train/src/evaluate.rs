//! Evaluation of a trained checkpoint, ground-truth export and the file-level entry points of
//! the `scipad-eval` binary.
//!
//! - [`export_ground_truth`]: Monodepth2's `export_gt_depth.py` — the Velodyne scan of each
//!   split line projected by `generate_depth_map` (Eigen), or the improved ground-truth PNG
//!   divided by 256 (`eigen_benchmark`), at the native image size.
//! - [`evaluate_depth_files`] / [`evaluate_odometry_files`]: `disp.npy` against
//!   `gt_depths.npz` (or a Make3D folder), and a KITTI pose file against another.
//! - [`evaluate_checkpoint`]: loads `model.bpk` + `config.toml`, runs DepthNet on each split
//!   frame (Lanczos-resized to the training size, as the loader does for training), converts
//!   to Monodepth2's scaled disparity (`disp_to_depth(...)[0]`) and scores it; runs the
//!   PoseNet over consecutive frame pairs of each sequence of the split, chains the relative
//!   poses into a trajectory ([`chain_relative_poses`]), writes it as a KITTI pose file and
//!   scores it against the ground-truth poses of the data folder. With [`Protocol::Make3d`]
//!   the data folder is a Make3D root instead (`Test134/img-*.jpg`,
//!   `Gridlaserdata/depth_sph_corr-*.mat`): each image is cropped to its central 2:1 rows
//!   ([`make3d::crop_image_rows`], Godard's script), Lanczos-resized to the training size
//!   and scored against the 21×305 cropped ground truth (zero-shot: no KITTI split).
//!
//! # Pose convention
//! For the pair (frame `k`, frame `k + 1`) in temporal order the PoseNet predicts, exactly as
//! in training for source `+1` and as Monodepth2's `evaluate_pose.py` uses it,
//! `T_k = transformation_from_parameters(axisangle, translation)` = `T_{k+1←k}`: it maps a
//! point in camera `k`'s coordinates to camera `k + 1`'s. With camera-to-world poses `P`
//! (KITTI's pose files), `T_{k+1←k} = P_{k+1}⁻¹ P_k`, so the trajectory is
//! `P_0 = I`, `P_{k+1} = P_k · T_k⁻¹`. Monodepth2's ground-truth "local poses"
//! `(G_{k}⁻¹ G_{k+1})⁻¹` are the same quantity, so the report also carries its 5-frame
//! snippet ATE computed from the raw `T_k` exactly as `dump_xyz` chains them
//! ([`scipad_eval::odometry::snippet::snippet_ate_chained`]).
//!
//! # Ground-truth depth values
//! Monodepth2's `export_gt_depth.py` calls `generate_depth_map(calib_dir, velo, 2, True)`:
//! `vel_depth=True` stores each point's **Velodyne x** (forward distance), not the camera z
//! (`vel_depth=False`, the function's default,
//! which its training-time depth metrics use). [`VeloDepth::VelodyneX`] is the default here so
//! numbers match published Eigen results; [`VeloDepth::CameraZ`] is available. The script also
//! always projects onto camera 2 and reads `image_02` ground truth; here an `r` line uses
//! camera 3 / `image_03` (the Eigen test splits hold only `l` lines, so this changes nothing
//! there).

use std::collections::{BTreeMap, HashMap};
use std::path::{Path, PathBuf};
use std::sync::Arc;

use burn::tensor::{Device, Tensor, TensorData};
use rayon::prelude::*;
use serde::Serialize;

use scipad_data::augment::AugmentDraw;
use scipad_data::calib::{CamToCam, VeloToCam};
use scipad_data::dataset::{
    open_dataset, Dataset, DatasetKind, DatasetOptions, IntrinsicsChoice, MissingNeighbour,
    NormalisedIntrinsics,
};
use scipad_data::decode::{decode_file, Rgb8Image};
use scipad_data::resize::LanczosResizer;
use scipad_data::snippet::{prepare_frame, scaled_k, SnippetLoader, SnippetOptions};
use scipad_data::source::{open_source, Source};
use scipad_data::split::{parse_split, read_split, RawSplitLine, Side, Split};
use scipad_data::velodyne::{parse_velodyne, project_to_depth_map_with, DepthMap};
use scipad_data::DataError;
use scipad_eval::depth::DepthImage;
use scipad_eval::make3d;
use scipad_eval::npy::{read_gt_depths_npz, read_npy_images, write_npy_images, NpyError};
use scipad_eval::odometry::snippet::{monodepth2_local_poses, snippet_ate_chained};
use scipad_eval::odometry::{
    evaluate_odometry, parse_kitti_poses, read_kitti_poses, write_kitti_poses, Alignment,
    OdometryError, OdometryReport, Pose, SnippetAte, MONODEPTH2_TRACK_LENGTH,
};
use scipad_eval::protocol::{evaluate_depth_predictions, DepthReport, Protocol};

use crate::backend::open_device;
use crate::batch::invert_4x4;
use crate::config::{BackendKind, IntrinsicsConfig, PoseNetKind, TrainConfig};
use crate::model::{DepthBranch, DepthQuery, PoseNet, ScipadModel};
use crate::probe::load_checkpoint;
use crate::TrainError;

/// Frames per forward pass of [`evaluate_checkpoint`].
pub const DEFAULT_EVAL_BATCH: usize = 8;

/// Why an evaluation could not run. Every message names the file (and line or field).
#[derive(Debug, thiserror::Error)]
pub enum EvalError {
    #[error(transparent)]
    Data(#[from] DataError),
    #[error(transparent)]
    Train(#[from] TrainError),
    #[error(transparent)]
    Npy(#[from] NpyError),
    #[error(transparent)]
    Odometry(#[from] OdometryError),
    /// Inputs that cannot be scored together (counts, sizes, empty masks), with the files.
    #[error("{0}")]
    Mismatch(String),
    /// A missing or inconsistent option or input.
    #[error("{0}")]
    Invalid(String),
}

pub type Result<T, E = EvalError> = std::result::Result<T, E>;

/// Which value a projected Velodyne point stores (Monodepth2's `vel_depth`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize)]
#[serde(rename_all = "kebab-case")]
pub enum VeloDepth {
    /// The point's Velodyne x, forward distance (`vel_depth=True`, what
    /// `export_gt_depth.py` uses for the Eigen split).
    #[default]
    VelodyneX,
    /// The projected camera z (`vel_depth=False`, the function's default).
    CameraZ,
}

impl std::str::FromStr for VeloDepth {
    type Err = String;
    fn from_str(s: &str) -> std::result::Result<Self, String> {
        match s {
            "velodyne-x" | "x" => Ok(VeloDepth::VelodyneX),
            "camera-z" | "z" => Ok(VeloDepth::CameraZ),
            other => Err(format!(
                "unknown depth value `{other}` (expected velodyne-x or camera-z)"
            )),
        }
    }
}

/// Which ground truth [`export_ground_truth`] builds.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum GroundTruth {
    /// `eigen`: the Velodyne scan projected as `generate_depth_map`.
    Velodyne(VeloDepth),
    /// `eigen_benchmark`: `proj_depth/groundtruth/image_0{2,3}/<frame>.png` / 256.
    Improved,
}

/// `generate_depth_map` with Monodepth2's `vel_depth` switch: the data layer's
/// [`project_to_depth_map_with`] (cross-checked against NumPy for both settings).
pub fn velodyne_depth_map(
    cam2cam: &CamToCam,
    velo2cam: &VeloToCam,
    points: &[[f32; 4]],
    cam: usize,
    value: VeloDepth,
) -> Result<DepthMap> {
    let vel_depth = value == VeloDepth::VelodyneX;
    Ok(project_to_depth_map_with(
        cam2cam, velo2cam, points, cam, vel_depth,
    )?)
}

fn to_image(m: DepthMap) -> DepthImage {
    DepthImage {
        height: m.height,
        width: m.width,
        data: m.data,
    }
}

fn read_text(source: &dyn Source, key: &str) -> Result<String> {
    let bytes = source.read(key)?;
    String::from_utf8(bytes).map_err(|_| {
        EvalError::Data(DataError::format(
            source.location(key),
            "not UTF-8 text".to_string(),
        ))
    })
}

/// The ground-truth depth of every raw split line, in order, at the native image size.
///
/// # Errors
/// A missing or malformed calibration, scan or PNG, named.
pub fn export_ground_truth(
    source: &dyn Source,
    lines: &[RawSplitLine],
    kind: GroundTruth,
) -> Result<Vec<DepthImage>> {
    let mut calibs: HashMap<String, (CamToCam, VeloToCam)> = HashMap::new();
    if let GroundTruth::Velodyne(_) = kind {
        for line in lines {
            if !calibs.contains_key(line.date()) {
                let c = scipad_data::raw::read_cam_to_cam(source, line.date())?;
                let v = scipad_data::raw::read_velo_to_cam(source, line.date())?;
                calibs.insert(line.date().to_string(), (c, v));
            }
        }
    }
    lines
        .par_iter()
        .map(|line| -> Result<DepthImage> {
            match kind {
                GroundTruth::Velodyne(value) => {
                    let (c, v) = &calibs[line.date()];
                    let key = scipad_data::raw::velodyne_key(&line.folder, line.frame);
                    let points = parse_velodyne(source.location(&key), &source.read(&key)?)?;
                    Ok(to_image(velodyne_depth_map(
                        c,
                        v,
                        &points,
                        line.side.camera(),
                        value,
                    )?))
                }
                GroundTruth::Improved => {
                    let key = format!(
                        "{}/proj_depth/groundtruth/image_0{}/{:010}.png",
                        line.folder,
                        line.side.camera(),
                        line.frame
                    );
                    let m = scipad_data::depth_png::decode_depth_png(
                        source.location(&key),
                        &source.read(&key)?,
                    )?;
                    Ok(to_image(m))
                }
            }
        })
        .collect()
}

/// Reads a KITTI Raw split file (an Odometry split is an error naming it).
pub fn read_raw_split_file(path: &Path) -> Result<Vec<RawSplitLine>> {
    match read_split(path)? {
        Split::Raw(lines) => Ok(lines),
        Split::Odometry(_) => Err(EvalError::Invalid(format!(
            "{}: an Odometry split (`SEQ FRAME SIDE`); depth ground truth needs KITTI Raw lines \
             (`DATE/DRIVE FRAME SIDE`)",
            path.display()
        ))),
    }
}

/// Ground truth for `scipad-eval depth --gt`: `gt_depths.npz` for the KITTI protocols; for
/// Make3D a folder: the Test134 root (`Test134/img-*.jpg` + `Gridlaserdata/*.mat`), or a folder
/// of `depth*.mat` files in sorted name order. Make3D maps are cropped to the central 21 rows.
pub fn load_depth_ground_truth(path: &Path, protocol: Protocol) -> Result<Vec<DepthImage>> {
    match protocol {
        Protocol::Eigen | Protocol::Benchmark => {
            if path.is_dir() {
                return Err(EvalError::Invalid(format!(
                    "{}: a folder; the {protocol} protocol needs a gt_depths.npz file",
                    path.display()
                )));
            }
            Ok(read_gt_depths_npz(path)?)
        }
        Protocol::Make3d => {
            let files: Vec<PathBuf> = if path.join("Test134").is_dir() {
                make3d::list_test134(path)?
                    .into_iter()
                    .map(|p| p.depth)
                    .collect()
            } else {
                let rd = std::fs::read_dir(path).map_err(|source| NpyError::Io {
                    path: path.to_path_buf(),
                    source,
                })?;
                let mut v: Vec<PathBuf> = rd
                    .filter_map(|e| e.ok().map(|e| e.path()))
                    .filter(|p| {
                        let n = p.file_name().and_then(|n| n.to_str()).unwrap_or("");
                        n.starts_with("depth") && n.ends_with(".mat")
                    })
                    .collect();
                v.sort();
                v
            };
            if files.is_empty() {
                return Err(EvalError::Invalid(format!(
                    "{}: no Make3D depth files (Test134/ + Gridlaserdata/, or depth*.mat)",
                    path.display()
                )));
            }
            files
                .iter()
                .map(|f| {
                    let d = make3d::read_make3d_depth(f)?;
                    if d.height < make3d::CROPPED_DEPTH_ROWS {
                        return Err(EvalError::Invalid(format!(
                            "{}: depth grid has {} rows, the Make3D crop needs at least {}",
                            f.display(),
                            d.height,
                            make3d::CROPPED_DEPTH_ROWS
                        )));
                    }
                    Ok(make3d::crop_depth(&d))
                })
                .collect()
        }
    }
}

/// `scipad-eval depth`: `pred` (an `(N, h, w)` `.npy` of scaled disparities) against `gt`.
pub fn evaluate_depth_files(
    pred: &Path,
    gt: &Path,
    protocol: Protocol,
    median_scaling: bool,
) -> Result<DepthReport> {
    let p = read_npy_images(pred)?;
    let g = load_depth_ground_truth(gt, protocol)?;
    if p.len() != g.len() {
        return Err(EvalError::Mismatch(format!(
            "{} holds {} predictions but {} holds {} ground-truth maps",
            pred.display(),
            p.len(),
            gt.display(),
            g.len()
        )));
    }
    evaluate_depth_predictions(&p, &g, protocol, median_scaling).map_err(|e| {
        EvalError::Mismatch(format!("{} against {}: {e}", pred.display(), gt.display()))
    })
}

/// `scipad-eval odom`: a predicted KITTI pose file against the ground-truth one.
pub fn evaluate_odometry_files(pred: &Path, gt: &Path, align: Alignment) -> Result<OdometryReport> {
    let p = read_kitti_poses(pred)?;
    let g = read_kitti_poses(gt)?;
    evaluate_odometry(&g, &p, align).map_err(|e| match e {
        OdometryError::LengthMismatch {
            gt: n_gt,
            pred: n_pred,
        } => EvalError::Mismatch(format!(
            "{} holds {n_pred} poses but {} holds {n_gt}: they must match frame for frame",
            pred.display(),
            gt.display()
        )),
        other => EvalError::Mismatch(format!(
            "{} against {}: {other}",
            pred.display(),
            gt.display()
        )),
    })
}

/// Chains the PoseNet's frame-to-frame transforms `T_k = T_{k+1←k}` into camera-to-world
/// poses: `P_0 = I`, `P_{k+1} = P_k · T_k⁻¹` (see the module docs). `n` transforms give
/// `n + 1` poses.
pub fn chain_relative_poses(relative: &[Pose]) -> Vec<Pose> {
    let mut out = Vec::with_capacity(relative.len() + 1);
    let mut p = Pose::IDENTITY;
    out.push(p);
    for t in relative {
        p = p.compose(&t.inverse());
        out.push(p);
    }
    out
}

/// The split file of `--split-file PATH` or `--split NAME`: `<data>/splits/NAME/test_files.txt`,
/// else `splits/NAME/test_files.txt` relative to the working folder.
pub fn resolve_split(
    data: &str,
    split_file: Option<&Path>,
    split: Option<&str>,
) -> Result<PathBuf> {
    match (split_file, split) {
        (Some(p), None) => Ok(p.to_path_buf()),
        (None, Some(name)) => {
            let tried = [
                Path::new(data)
                    .join("splits")
                    .join(name)
                    .join("test_files.txt"),
                Path::new("splits").join(name).join("test_files.txt"),
            ];
            tried.iter().find(|p| p.is_file()).cloned().ok_or_else(|| {
                EvalError::Invalid(format!(
                    "--split {name}: neither {} nor {} exists",
                    tried[0].display(),
                    tried[1].display()
                ))
            })
        }
        (Some(_), Some(_)) => Err(EvalError::Invalid(
            "give --split-file or --split, not both".into(),
        )),
        (None, None) => Err(EvalError::Invalid(
            "no split: give --split-file PATH or --split NAME".into(),
        )),
    }
}

/// What [`evaluate_checkpoint`] measures.
#[derive(Debug, Clone)]
pub struct CheckpointEvalOptions {
    pub checkpoint: PathBuf,
    /// Dataset root (KITTI Raw, KITTI Odometry, or the synthetic set's root).
    pub data: String,
    pub split: PathBuf,
    /// `None`: the checkpoint's `run.backend`.
    pub backend: Option<BackendKind>,
    pub depth: bool,
    pub odometry: bool,
    /// [`Protocol::Eigen`] (Velodyne ground truth) or [`Protocol::Benchmark`] (improved PNGs).
    pub protocol: Protocol,
    pub median_scaling: bool,
    pub velo_depth: VeloDepth,
    pub align: Alignment,
    /// Where `disp.npy` and the trajectories go.
    pub out: PathBuf,
    pub batch_size: usize,
    /// Which network's depth is scored (the multi-frame student by default, when the
    /// checkpoint has one; `--teacher` for the single-frame DepthNet).
    pub depth_branch: DepthBranch,
    /// On `wgpu` and `cuda`, first check the backend against the CPU on a test pair
    /// ([`crate::cross_check`]) and refuse to score on a disagreement.
    pub backend_check: bool,
}

/// One sequence's trajectory and its scores.
#[derive(Debug, Clone, Serialize)]
pub struct SequenceReport {
    /// `09` (Odometry) or the drive folder (Raw), with `_r` for the right camera.
    pub sequence: String,
    pub frames: usize,
    pub first_frame: u32,
    pub trajectory: PathBuf,
    pub ground_truth: String,
    pub report: OdometryReport,
    /// Monodepth2's `evaluate_pose.py` number: the raw PoseNet transforms chained by
    /// `dump_xyz`, against its ground-truth local poses.
    pub monodepth2_snippet_ate: SnippetAte,
}

/// Where [`evaluate_checkpoint`]'s time went, in seconds (the evaluation speed of issue 12).
/// Frames are loaded and then predicted batch by batch, one after the other.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize)]
pub struct EvalTiming {
    /// Frames whose depth was predicted (KITTI Raw splits; 0 for Make3D and odometry only).
    pub depth_frames: usize,
    /// Reading, decoding and resizing those frames (CPU threads).
    pub load_s: f64,
    /// The depth forward passes, disparities read back to the host.
    pub inference_s: f64,
    /// Reading the ground truth (Velodyne scans projected, or PNGs).
    pub ground_truth_s: f64,
    /// Median scaling and the metrics.
    pub scoring_s: f64,
    /// The whole evaluation: the checkpoint loaded, the backend checked (on a GPU, with its
    /// kernels compiled), depth and odometry.
    pub total_s: f64,
}

impl EvalTiming {
    /// Seconds of the depth evaluation: loading, inference, ground truth and scoring.
    pub fn depth_s(&self) -> f64 {
        self.load_s + self.inference_s + self.ground_truth_s + self.scoring_s
    }

    /// Depth frames per second over [`EvalTiming::depth_s`].
    pub fn depth_frames_per_second(&self) -> f64 {
        let s = self.depth_s();
        if s > 0.0 {
            self.depth_frames as f64 / s
        } else {
            0.0
        }
    }
}

/// Everything [`evaluate_checkpoint`] found.
#[derive(Debug, Clone, Serialize)]
pub struct CheckpointReport {
    pub checkpoint: PathBuf,
    pub data: String,
    pub split: PathBuf,
    pub backend: String,
    pub pose_net: String,
    /// The network whose depth was scored: `DepthNet`, `multi-frame student` or
    /// `single-frame teacher`.
    pub depth_network: String,
    pub height: u32,
    pub width: u32,
    /// Whether the data folder is the synthetic set (it has `poses_cam2.txt` files).
    pub synthetic: bool,
    pub ground_truth: Option<GroundTruth>,
    pub depth: Option<DepthReport>,
    pub predictions: Option<PathBuf>,
    pub odometry: Vec<SequenceReport>,
    /// How this run's ground truth differs from KITTI's, and other caveats.
    pub notes: Vec<String>,
    pub timing: EvalTiming,
}

impl CheckpointReport {
    /// The human-readable report: header, notes, the depth table and one odometry table per
    /// sequence.
    pub fn format_table(&self) -> String {
        let mut s = format!(
            "checkpoint {} ({} PoseNet, depth from the {}, {}x{}, backend {})\ndata {} split {}\n",
            self.checkpoint.display(),
            self.pose_net,
            self.depth_network,
            self.height,
            self.width,
            self.backend,
            self.data,
            self.split.display()
        );
        for n in &self.notes {
            s.push_str(&format!("note: {n}\n"));
        }
        if let Some(d) = &self.depth {
            s.push_str(&format!(
                "\ndepth: {} images, protocol {}{}\n",
                d.images,
                d.options.protocol,
                if d.options.median_scaling {
                    ", median scaling"
                } else {
                    ""
                }
            ));
            s.push_str(&d.format_table());
            let t = &self.timing;
            if t.depth_frames > 0 {
                s.push_str(&format!(
                    "  time: {:.2} s for {} frames ({:.1} frames/s): load {:.2} s, \
                     inference {:.2} s, ground truth {:.2} s, scoring {:.2} s\n",
                    t.depth_s(),
                    t.depth_frames,
                    t.depth_frames_per_second(),
                    t.load_s,
                    t.inference_s,
                    t.ground_truth_s,
                    t.scoring_s
                ));
            }
        }
        if let Some(p) = &self.predictions {
            s.push_str(&format!("disparities written to {}\n", p.display()));
        }
        for q in &self.odometry {
            s.push_str(&format!(
                "\nodometry: sequence {} ({} frames from {}), trajectory {}\n",
                q.sequence,
                q.frames,
                q.first_frame,
                q.trajectory.display()
            ));
            s.push_str(&q.report.format_table());
            s.push_str(&format!(
                "  Monodepth2 snippet ATE (dump_xyz) {:.4} ± {:.4} m\n",
                q.monodepth2_snippet_ate.mean, q.monodepth2_snippet_ate.std
            ));
        }
        s.push_str(&format!("\nevaluation took {:.1} s\n", self.timing.total_s));
        s
    }

    pub fn to_json(&self) -> String {
        serde_json::to_string_pretty(self).expect("a report always serialises")
    }
}

/// `[B, 3, H, W]` in [0, 1] from frames of one size.
pub(crate) fn frames_tensor(frames: &[&Rgb8Image], device: &Device) -> Tensor<4> {
    let (h, w) = (frames[0].height as usize, frames[0].width as usize);
    let per = 3 * h * w;
    let mut data = vec![0f32; per * frames.len()];
    for (f, chunk) in frames.iter().zip(data.chunks_exact_mut(per)) {
        f.write_chw_f32(chunk);
    }
    Tensor::<4>::from_data(TensorData::new(data, [frames.len(), 3, h, w]), device)
}

/// A [`DepthQuery`] for frames of one size: `frames0[i]`, its frame −1 (`None` at the start
/// of a sequence) and its intrinsics at that size.
///
/// # Errors
/// Singular intrinsics, lists of different lengths.
pub(crate) fn depth_query(
    frames0: &[&Rgb8Image],
    previous: &[Option<&Rgb8Image>],
    k: &[[[f32; 4]; 4]],
    device: &Device,
) -> Result<DepthQuery> {
    if previous.len() != frames0.len() || k.len() != frames0.len() {
        return Err(EvalError::Invalid(format!(
            "internal: {} frames, {} previous frames, {} intrinsics",
            frames0.len(),
            previous.len(),
            k.len()
        )));
    }
    let b = frames0.len();
    let matrices = |ms: &[[[f32; 4]; 4]]| {
        let flat: Vec<f32> = ms.iter().flatten().flatten().copied().collect();
        Tensor::<3>::from_data(TensorData::new(flat, [b, 4, 4]), device)
    };
    let inv = k
        .iter()
        .map(|m| {
            invert_4x4(m).ok_or_else(|| EvalError::Invalid(format!("singular intrinsics {m:?}")))
        })
        .collect::<Result<Vec<_>>>()?;
    let no_previous: Vec<bool> = previous.iter().map(Option::is_none).collect();
    let previous = (!no_previous.iter().all(|&m| m)).then(|| {
        let lookups: Vec<&Rgb8Image> = previous
            .iter()
            .zip(frames0)
            .map(|(p, f)| p.unwrap_or(f))
            .collect();
        frames_tensor(&lookups, device)
    });
    Ok(DepthQuery {
        frame0: frames_tensor(frames0, device),
        previous,
        no_previous,
        k: matrices(k),
        inv_k: matrices(&inv),
    })
}

/// Monodepth2's scaled disparities (`disp_to_depth(disp)[0]`) of a batch from `branch`
/// (see [`ScipadModel::predict_depth`]), one map each.
pub(crate) fn scaled_disparities(
    model: &ScipadModel,
    query: DepthQuery,
    branch: DepthBranch,
) -> Result<Vec<DepthImage>> {
    let [b, _, h, w] = query.frame0.dims();
    let scaled = model.predict_depth(query, branch)?.scaled_disp; // [B, 1, H, W]
    let data: Vec<f32> = scaled.into_data().iter::<f32>().collect();
    Ok(data
        .chunks_exact(h * w)
        .take(b)
        .map(|c| DepthImage {
            height: h,
            width: w,
            data: c.to_vec(),
        })
        .collect())
}

/// `T_{k+1←k}` for each pair `(first[i], second[i])` in temporal order.
pub(crate) fn relative_poses(
    model: &ScipadModel,
    first: Tensor<4>,
    second: Tensor<4>,
    k: &[[f32; 4]; 4],
) -> Result<Vec<Pose>> {
    let b = first.dims()[0];
    let device = first.device();
    // The SCIPaD PoseNet back-projects frame k with its DepthNet depth.
    let depth0 = match &model.pose {
        PoseNet::Scipad(_) => {
            model
                .single_frame_depth(first.clone())
                .map_err(EvalError::Train)?
                .depth
        }
        // Read only by the SCIPaD PoseNet: any [B, 1, H, W] view will do.
        PoseNet::Baseline(_) => first.clone().slice([0..b, 0..1]),
    };
    let inv =
        invert_4x4(k).ok_or_else(|| EvalError::Invalid(format!("singular intrinsics {k:?}")))?;
    let flat: Vec<f32> = (0..b).flat_map(|_| inv.iter().flatten().copied()).collect();
    let inv_k = Tensor::<3>::from_data(TensorData::new(flat, [b, 4, 4]), &device);
    let t = model.source_transform(first, second, 1, depth0, inv_k, None)?;
    let m: Vec<f32> = t.into_data().iter::<f32>().collect();
    Ok(m.chunks_exact(16)
        .map(|c| {
            let mut r = [[0f64; 3]; 3];
            let mut tr = [0f64; 3];
            for i in 0..3 {
                for j in 0..3 {
                    r[i][j] = c[4 * i + j] as f64;
                }
                tr[i] = c[4 * i + 3] as f64;
            }
            Pose::new(r, tr)
        })
        .collect())
}

/// A sequence of the split: frames by number, their keys, the camera intrinsics.
struct Sequence {
    name: String,
    /// Ground-truth pose file key (relative to the source).
    gt_key: String,
    frames: BTreeMap<u32, String>,
    intrinsics: NormalisedIntrinsics,
}

fn dataset_options(config: &TrainConfig, kind: DatasetKind, split: &Path) -> DatasetOptions {
    DatasetOptions {
        kind: Some(kind),
        split: Some(split.to_path_buf()),
        intrinsics: match config.data.intrinsics {
            IntrinsicsConfig::Monodepth2 => IntrinsicsChoice::Monodepth2,
            IntrinsicsConfig::Calibration => IntrinsicsChoice::Calibration,
        },
        ..DatasetOptions::default()
    }
}

/// The sequences of a split, each frame paired with its `+1` neighbour where that exists (so
/// Monodepth2's odometry splits, which list frames `0 .. n − 2`, give all `n` frames, and a
/// split listing every frame gives those frames).
fn split_sequences(dataset: &dyn Dataset) -> Result<Vec<Sequence>> {
    let mut seqs: BTreeMap<String, Sequence> = BTreeMap::new();
    for i in 0..dataset.len() {
        let s = dataset.snippet(i)?;
        let (name, gt_key, frame) = match parse_split("snippet", &s.id)? {
            Split::Raw(l) => {
                let drive = l[0].folder.rsplit('/').next().unwrap_or("").to_string();
                let name = match l[0].side {
                    Side::Left => drive,
                    Side::Right => format!("{drive}_r"),
                };
                (name, format!("{}/poses_cam2.txt", l[0].folder), l[0].frame)
            }
            Split::Odometry(l) => {
                let name = match l[0].side {
                    Side::Left => format!("{:02}", l[0].sequence),
                    Side::Right => format!("{:02}_r", l[0].sequence),
                };
                (
                    name,
                    scipad_data::odometry::poses_key(l[0].sequence),
                    l[0].frame,
                )
            }
        };
        let seq = seqs.entry(name.clone()).or_insert_with(|| Sequence {
            name,
            gt_key,
            frames: BTreeMap::new(),
            intrinsics: s.intrinsics,
        });
        for (f, offset) in s.frames.iter().zip([0u32, 1]) {
            seq.frames.insert(frame + offset, f.key.clone());
        }
    }
    for seq in seqs.values() {
        let nums: Vec<u32> = seq.frames.keys().copied().collect();
        if let Some(w) = nums.windows(2).find(|w| w[1] != w[0] + 1) {
            return Err(EvalError::Invalid(format!(
                "sequence {}: the split's frames are not consecutive (frame {} is followed by \
                 {}); odometry needs every frame of a sequence",
                seq.name, w[0], w[1]
            )));
        }
        if nums.len() < 2 {
            return Err(EvalError::Invalid(format!(
                "sequence {}: only {} frame, odometry needs at least 2",
                seq.name,
                nums.len()
            )));
        }
    }
    Ok(seqs.into_values().collect())
}

/// Loads and resizes frames in parallel (no augmentation).
fn load_frames(source: &dyn Source, keys: &[&String], w: u32, h: u32) -> Result<Vec<Rgb8Image>> {
    let draw = AugmentDraw {
        flip: false,
        jitter: None,
    };
    keys.par_iter()
        .map(|key| {
            let bytes = source.read(key)?;
            let mut resizer = LanczosResizer::new();
            let (plain, _) =
                prepare_frame(&bytes, Path::new(key.as_str()), &mut resizer, w, h, &draw)?;
            Ok(plain)
        })
        .collect()
}

/// Runs DepthNet on every Make3D Test134 image under `root` (see the module docs); returns the
/// scaled disparities at the training size and the cropped 21×305 ground truth, in name order.
fn make3d_predictions(
    model: &ScipadModel,
    device: &Device,
    root: &str,
    w: u32,
    h: u32,
    batch: usize,
    progress: &mut dyn FnMut(&str),
) -> Result<(Vec<DepthImage>, Vec<DepthImage>)> {
    if !is_local_dir(root) {
        return Err(EvalError::Invalid(format!(
            "Make3D: {root} is not a local folder (expected Test134/ and Gridlaserdata/ in it)"
        )));
    }
    let pairs = make3d::list_test134(root)?;
    if pairs.is_empty() {
        return Err(EvalError::Invalid(format!(
            "Make3D: no img-*.jpg in {}",
            Path::new(root).join("Test134").display()
        )));
    }
    progress(&format!("depth: {} Make3D images of {root}", pairs.len()));
    let gt = make3d::load_ground_truth(&pairs)?;
    let mut preds = Vec::with_capacity(pairs.len());
    for chunk in pairs.chunks(batch) {
        let frames = chunk
            .par_iter()
            .map(|p| {
                let img = decode_file(&p.image)?;
                let (pixels, rows) =
                    make3d::crop_image_rows(&img.data, img.height as usize, img.width as usize, 3);
                let cropped = Rgb8Image::from_raw(img.width, rows as u32, pixels)?;
                Ok(LanczosResizer::new().resize(&cropped, w, h)?)
            })
            .collect::<Result<Vec<Rgb8Image>>>()?;
        let refs: Vec<&Rgb8Image> = frames.iter().collect();
        // Single pictures: the single-frame DepthNet (which reads no intrinsics).
        let k = scaled_k(&NormalisedIntrinsics::MONODEPTH2, w, h, false);
        let query = depth_query(&refs, &vec![None; refs.len()], &vec![k; refs.len()], device)?;
        preds.extend(scaled_disparities(model, query, DepthBranch::Teacher)?);
    }
    Ok((preds, gt))
}

fn is_local_dir(location: &str) -> bool {
    !location.contains("://") && Path::new(location).is_dir()
}

/// Runs a checkpoint over a split and scores depth and/or odometry (see the module docs).
///
/// # Errors
/// A missing or unreadable checkpoint, data file or ground truth (named), a split that does
/// not fit the evaluation asked for, a backend without a device.
pub fn evaluate_checkpoint(
    opts: &CheckpointEvalOptions,
    progress: &mut dyn FnMut(&str),
) -> Result<CheckpointReport> {
    if !opts.checkpoint.join("model.bpk").is_file() {
        return Err(EvalError::Invalid(format!(
            "{}: not a checkpoint folder (no model.bpk)",
            opts.checkpoint.display()
        )));
    }
    let started = std::time::Instant::now();
    let cpu = Device::flex();
    let config_only = load_checkpoint_config(&opts.checkpoint)?;
    let backend = opts.backend.unwrap_or(config_only.run.backend);
    let device = if backend == BackendKind::Flex {
        cpu
    } else {
        open_device(backend)?
    };
    let (config, model) = load_checkpoint(&opts.checkpoint, &device)?;
    let (h, w) = (config.data.height, config.data.width);
    let checked = if opts.backend_check {
        crate::cross_check::check_checkpoint(
            &opts.checkpoint,
            backend,
            &model,
            &device,
            opts.depth_branch,
            (w, h),
        )?
    } else {
        None
    };
    let batch = opts.batch_size.max(1);
    let make3d_depth = opts.protocol == Protocol::Make3d;
    if make3d_depth && opts.odometry {
        return Err(EvalError::Invalid(
            "Make3D has no camera trajectories: evaluate it with --kind depth".into(),
        ));
    }
    // Make3D lists its own images; every other protocol reads a KITTI split file.
    let split = if make3d_depth {
        None
    } else {
        Some(read_split(&opts.split)?)
    };
    let mut report = CheckpointReport {
        checkpoint: opts.checkpoint.clone(),
        data: opts.data.clone(),
        split: opts.split.clone(),
        backend: backend.name().to_string(),
        pose_net: match config.model.pose_net {
            PoseNetKind::Scipad => "scipad".into(),
            PoseNetKind::Baseline => "baseline".into(),
        },
        depth_network: match (model.multi.is_some(), model.uses_student(opts.depth_branch)) {
            (false, _) => "DepthNet",
            (true, true) => "multi-frame student",
            (true, false) => "single-frame teacher",
        }
        .into(),
        height: h,
        width: w,
        synthetic: false,
        ground_truth: None,
        depth: None,
        predictions: None,
        odometry: Vec::new(),
        notes: Vec::new(),
        timing: EvalTiming::default(),
    };
    if let Some(found) = checked {
        report.notes.push(format!(
            "{} checked against the CPU (flex) on a test pair: disparity {:.1e}, translation \
             {:.1e}, rotation {:.1e} relative error (limit {})",
            backend.name(),
            found.disparity,
            found.translation,
            found.rotation,
            crate::cross_check::TOLERANCE
        ));
    }
    if opts.depth || opts.odometry {
        std::fs::create_dir_all(&opts.out).map_err(|e| DataError::io(&opts.out, e))?;
    }

    if opts.depth && make3d_depth {
        let (preds, gt) = make3d_predictions(&model, &device, &opts.data, w, h, batch, progress)?;
        let depth = evaluate_depth_predictions(&preds, &gt, opts.protocol, opts.median_scaling)
            .map_err(|e| {
                EvalError::Mismatch(format!(
                    "{} on Make3D {}: {e}",
                    opts.checkpoint.display(),
                    opts.data
                ))
            })?;
        let npy = opts.out.join("disp.npy");
        write_npy_images(&npy, &preds)?;
        report.predictions = Some(npy);
        report.depth = Some(depth);
        report.notes.push(format!(
            "Make3D Test134 zero-shot: central 2:1 rows of each image resized to {w}x{h} \
             (Lanczos), depth resized to the 21x305 cropped ground truth (nearest), \
             0 < gt < 70 m, predictions capped at 70 m (Godard's script, monodepth2 issue #89)"
        ));
        if model.multi.is_some() {
            report.depth_network = "single-frame teacher".into();
            report.notes.push(
                "Make3D has single pictures, no frame -1: depth from the single-frame DepthNet"
                    .into(),
            );
        }
    } else if opts.depth {
        let Some(Split::Raw(lines)) = &split else {
            return Err(EvalError::Invalid(format!(
                "{}: an Odometry split; depth evaluation needs KITTI Raw lines \
                 (`DATE/DRIVE FRAME SIDE`) — use --kind odom",
                opts.split.display()
            )));
        };
        let source = open_source(&opts.data, None)?;
        report.synthetic = lines
            .first()
            .is_some_and(|l| source.read(&format!("{}/poses_cam2.txt", l.folder)).is_ok());
        let student = model.uses_student(opts.depth_branch);
        let open_loader = |offsets: Vec<i32>| -> Result<SnippetLoader> {
            let mut ds_opts = dataset_options(&config, DatasetKind::KittiRaw, &opts.split);
            ds_opts.offsets = offsets;
            let dataset: Arc<dyn Dataset> = Arc::from(open_dataset(&opts.data, &ds_opts)?);
            Ok(SnippetLoader::new(
                dataset,
                SnippetOptions {
                    height: h,
                    width: w,
                    augment: false,
                    seed: 0,
                },
            )?)
        };
        let loader = open_loader(vec![0])?;
        // The student also reads frame −1 (same split, same line order; missing at the
        // start of a drive, where the single-frame sample is used).
        let with_previous = if student {
            Some(open_loader(vec![0, -1])?)
        } else {
            None
        };
        let load = |i: usize| -> Result<scipad_data::snippet::Sample> {
            if let Some(l) = &with_previous {
                match l.load(i) {
                    Err(DataError::MissingFrame { offset: -1, .. }) => {}
                    other => return Ok(other?),
                }
            }
            Ok(loader.load(i)?)
        };
        let gt_kind = match opts.protocol {
            Protocol::Eigen => GroundTruth::Velodyne(opts.velo_depth),
            Protocol::Benchmark => GroundTruth::Improved,
            Protocol::Make3d => unreachable!("Make3D is scored above"),
        };
        report.ground_truth = Some(gt_kind);
        progress(&format!(
            "depth: {} frames of {}",
            loader.len(),
            opts.split.display()
        ));
        let mut preds = Vec::with_capacity(loader.len());
        let mut without_previous = 0usize;
        for start in (0..loader.len()).step_by(batch) {
            let idx: Vec<usize> = (start..(start + batch).min(loader.len())).collect();
            let loading = std::time::Instant::now();
            let samples = idx
                .par_iter()
                .map(|&i| load(i))
                .collect::<Result<Vec<_>>>()?;
            report.timing.load_s += loading.elapsed().as_secs_f64();
            for (s, i) in samples.iter().zip(&idx) {
                if s.id != lines[*i].to_line() {
                    return Err(EvalError::Invalid(format!(
                        "internal: sample {i} is `{}` but split line {} is `{}`",
                        s.id,
                        lines[*i].line,
                        lines[*i].to_line()
                    )));
                }
            }
            let frames: Vec<&Rgb8Image> = samples.iter().map(|s| &s.frames[0]).collect();
            let previous: Vec<Option<&Rgb8Image>> = samples
                .iter()
                .map(|s| {
                    s.offsets
                        .iter()
                        .position(|&o| o == -1)
                        .map(|j| &s.frames[j])
                })
                .collect();
            without_previous += previous.iter().filter(|p| p.is_none()).count();
            let k: Vec<[[f32; 4]; 4]> = samples.iter().map(|s| s.k).collect();
            let inferring = std::time::Instant::now();
            let query = depth_query(&frames, &previous, &k, &device)?;
            preds.extend(scaled_disparities(&model, query, opts.depth_branch)?);
            report.timing.inference_s += inferring.elapsed().as_secs_f64();
        }
        report.timing.depth_frames = preds.len();
        if student {
            report.notes.push(format!(
                "depth from the multi-frame student, matched against frame -1 with the \
                 PoseNet's pose at the checkpoint's depth-bin range; {without_previous} of {} \
                 frames have no frame -1 (first of a drive) and get the empty cost volume of \
                 the zero-pose augmentation (`--teacher` scores the single-frame DepthNet)",
                preds.len()
            ));
        }
        let reading = std::time::Instant::now();
        let gt = export_ground_truth(source.as_ref(), lines, gt_kind)?;
        report.timing.ground_truth_s = reading.elapsed().as_secs_f64();
        let scoring = std::time::Instant::now();
        let depth = evaluate_depth_predictions(&preds, &gt, opts.protocol, opts.median_scaling)
            .map_err(|e| {
                EvalError::Mismatch(format!(
                    "{} on {}: {e}",
                    opts.checkpoint.display(),
                    opts.split.display()
                ))
            })?;
        report.timing.scoring_s = scoring.elapsed().as_secs_f64();
        let npy = opts.out.join("disp.npy");
        write_npy_images(&npy, &preds)?;
        report.predictions = Some(npy);
        report.depth = Some(depth);
        match gt_kind {
            GroundTruth::Velodyne(v) => {
                report.notes.push(format!(
                    "depth ground truth: Velodyne scans projected as Monodepth2's generate_depth_map, \
                     storing the {} ({}); native size {}x{}",
                    match v {
                        VeloDepth::VelodyneX => "Velodyne x (vel_depth=True, as export_gt_depth.py)",
                        VeloDepth::CameraZ => "camera z (vel_depth=False)",
                    },
                    "an `r` line projects onto camera 3",
                    gt.first().map_or(0, |g| g.height),
                    gt.first().map_or(0, |g| g.width)
                ));
                if report.synthetic {
                    report.notes.push(
                        "synthetic set: its Velodyne scans are noise-free instantaneous ray casts \
                         with 64 evenly spaced beams (KITTI's are real HDL-64E sweeps with noise, \
                         motion during the sweep and returns off the ego vehicle)"
                            .into(),
                    );
                }
            }
            GroundTruth::Improved => {
                if report.synthetic {
                    report.notes.push(
                        "synthetic set: proj_depth/groundtruth is the dense ray-cast z-depth of \
                         every non-sky pixel; KITTI's improved ground truth is sparse (accumulated, \
                         filtered LiDAR), about 15% of pixels"
                            .into(),
                    );
                }
            }
        }
    }

    if opts.odometry {
        let Some(split) = &split else {
            unreachable!("odometry with Make3D is refused above")
        };
        let (location, kind) = match split {
            Split::Raw(_) => (opts.data.clone(), DatasetKind::KittiRaw),
            Split::Odometry(_) => {
                let nested = Path::new(&opts.data).join("odometry");
                if !is_local_dir(&format!("{}/sequences", opts.data))
                    && nested.join("sequences").is_dir()
                {
                    (
                        nested.to_string_lossy().into_owned(),
                        DatasetKind::KittiOdometry,
                    )
                } else {
                    (opts.data.clone(), DatasetKind::KittiOdometry)
                }
            }
        };
        let mut ds_opts = dataset_options(&config, kind, &opts.split);
        ds_opts.offsets = vec![0, 1];
        ds_opts.missing = MissingNeighbour::Skip;
        let dataset = open_dataset(&location, &ds_opts)?;
        let source = open_source(&location, None)?;
        let seqs = split_sequences(dataset.as_ref())?;
        if seqs.is_empty() {
            return Err(EvalError::Invalid(format!(
                "{}: no frame of the split has a next frame in {location}",
                opts.split.display()
            )));
        }
        for seq in seqs {
            let gt_text = read_text(source.as_ref(), &seq.gt_key).map_err(|e| match kind {
                DatasetKind::KittiRaw => EvalError::Invalid(format!(
                    "{e}\nKITTI Raw drives have no ground-truth poses; the synthetic set writes \
                     <drive>/poses_cam2.txt; for KITTI use an Odometry split and data folder \
                     (poses/NN.txt)"
                )),
                _ => e,
            })?;
            let gt_location = source.location(&seq.gt_key);
            let gt_all = parse_kitti_poses(&gt_text, Path::new(&gt_location))?;
            let nums: Vec<u32> = seq.frames.keys().copied().collect();
            let last = *nums.last().expect("two or more frames");
            if last as usize >= gt_all.len() {
                return Err(EvalError::Mismatch(format!(
                    "{gt_location} holds {} poses but sequence {} needs frame {last}",
                    gt_all.len(),
                    seq.name
                )));
            }
            let gt: Vec<Pose> = nums.iter().map(|&f| gt_all[f as usize]).collect();
            progress(&format!(
                "odometry: sequence {}, {} frames",
                seq.name,
                nums.len()
            ));
            let k = scaled_k(&seq.intrinsics, w, h, false);
            let keys: Vec<&String> = seq.frames.values().collect();
            let mut rel = Vec::with_capacity(keys.len() - 1);
            for start in (0..keys.len() - 1).step_by(batch) {
                let end = (start + batch).min(keys.len() - 1); // pairs start..end
                let frames = load_frames(source.as_ref(), &keys[start..=end], w, h)?;
                let refs: Vec<&Rgb8Image> = frames.iter().collect();
                let first = frames_tensor(&refs[..refs.len() - 1], &device);
                let second = frames_tensor(&refs[1..], &device);
                rel.extend(relative_poses(&model, first, second, &k)?);
            }
            let pred = chain_relative_poses(&rel);
            let path = opts.out.join(format!("{}.txt", seq.name));
            write_kitti_poses(&path, &pred)?;
            let seq_report = evaluate_odometry(&gt, &pred, opts.align).map_err(|e| {
                EvalError::Mismatch(format!("{} against {gt_location}: {e}", path.display()))
            })?;
            let md2 =
                snippet_ate_chained(&monodepth2_local_poses(&gt), &rel, MONODEPTH2_TRACK_LENGTH)?;
            if kind == DatasetKind::KittiRaw {
                report.synthetic = true;
                report.notes.push(format!(
                    "sequence {}: ground-truth poses from the synthetic set's poses_cam2.txt \
                     (exact poses of camera 2, the camera evaluated); KITTI Odometry's \
                     poses/NN.txt are camera-0 poses, against which Monodepth2 and \
                     kitti-odom-eval score image_2 predictions",
                    seq.name
                ));
            }
            report.odometry.push(SequenceReport {
                sequence: seq.name.clone(),
                frames: nums.len(),
                first_frame: nums[0],
                trajectory: path,
                ground_truth: gt_location,
                report: seq_report,
                monodepth2_snippet_ate: md2,
            });
        }
    }
    report.timing.total_s = started.elapsed().as_secs_f64();
    Ok(report)
}

/// The configuration of a checkpoint folder alone (to choose the device before loading).
pub fn load_checkpoint_config(dir: &Path) -> Result<TrainConfig> {
    let path = dir.join("config.toml");
    let text = std::fs::read_to_string(&path).map_err(|e| TrainError::Checkpoint {
        path: path.clone(),
        message: e.to_string(),
    })?;
    Ok(TrainConfig::from_toml_str(
        &text,
        &path.display().to_string(),
    )?)
}
