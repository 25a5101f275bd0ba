//! Inference with a trained checkpoint (`scipad infer`), and the pictures of an evaluation
//! report (`scipad-eval checkpoint --report`).
//!
//! - [`Inference`]: `model.bpk` + `config.toml` on a device. [`Inference::depth`] runs
//!   DepthNet on frames of any size, in batches: each frame is Lanczos-resized to the
//!   training size (as the loader and [`crate::evaluate`] do), the scaled disparity
//!   (`disp_to_depth(disp)[0]`) is resized back to the frame's native size with bilinear
//!   interpolation (half-pixel centres, clamped edges: `cv2.resize` / PyTorch's
//!   `align_corners=False`), and the depth is its inverse. [`Inference::trajectory`] runs the
//!   PoseNet over consecutive pairs and chains them with
//!   [`crate::evaluate::chain_relative_poses`] (the same convention as the evaluation).
//! - [`run_infer`]: an image file or a folder of frames (sorted by name, numbers compared
//!   as numbers) → `<name>_disp.png` (magma, Monodepth2's `test_simple.py` colouring),
//!   optionally `<name>_disp.npy` (the scaled disparity, `(1, H, W)` float32 at the input's
//!   size; Monodepth2 saves it at the network's size), and with `trajectory` a KITTI pose file
//!   `trajectory.txt`.
//! - [`checkpoint_report_inputs`]: what [`scipad_eval::report::write_report`] needs after
//!   [`crate::evaluate::evaluate_checkpoint`]: a few split images with their predictions
//!   and ground truth, and both trajectories of each sequence.

use std::path::{Path, PathBuf};

use burn::tensor::Device;
use rayon::prelude::*;

use scipad_data::dataset::NormalisedIntrinsics;
use scipad_data::decode::{decode_file, decode_rgb8, Rgb8Image};
use scipad_data::resize::LanczosResizer;
use scipad_data::snippet::scaled_k;
use scipad_data::source::open_source;
use scipad_data::split::{read_split, Split};
use scipad_data::DataError;
use scipad_eval::depth::DepthImage;
use scipad_eval::npy::{read_npy_images, write_npy_images};
use scipad_eval::odometry::{read_kitti_poses, write_kitti_poses, Pose};
use scipad_eval::render::{colorize_disparity, write_png, RgbImage};
use scipad_eval::report::{DepthSample, DepthSection, OdometrySection, ReportInputs};
use scipad_eval::resize::resize_linear;

use crate::backend::open_device;
use crate::config::{BackendKind, TrainConfig};
use crate::evaluate::{
    chain_relative_poses, depth_query, export_ground_truth, frames_tensor, load_checkpoint_config,
    relative_poses, scaled_disparities, CheckpointEvalOptions, CheckpointReport, EvalError, Result,
    DEFAULT_EVAL_BATCH,
};
use crate::model::{DepthBranch, ScipadModel};
use crate::probe::load_checkpoint;

/// A checkpoint loaded for inference.
pub struct Inference {
    pub config: TrainConfig,
    pub backend: BackendKind,
    model: ScipadModel,
    device: Device,
    /// Frames per forward pass.
    pub batch_size: usize,
}

/// One frame's prediction at its native size.
#[derive(Debug, Clone)]
pub struct DepthPrediction {
    /// Monodepth2's scaled disparity (`disp_to_depth(disp, min, max)[0]`).
    pub scaled_disp: DepthImage,
    /// `1 / scaled_disp`, in the network's (unknown for monocular training) scale.
    pub depth: DepthImage,
}

impl Inference {
    /// Loads `dir/model.bpk` + `dir/config.toml` on `backend` (`None`: the checkpoint's
    /// `run.backend`).
    ///
    /// # Errors
    /// No checkpoint there, an unreadable file (named), a backend without a device.
    pub fn load(dir: &Path, backend: Option<BackendKind>) -> Result<Self> {
        if !dir.join("model.bpk").is_file() {
            return Err(EvalError::Invalid(format!(
                "{}: not a checkpoint folder (no model.bpk)",
                dir.display()
            )));
        }
        let backend = backend.unwrap_or(load_checkpoint_config(dir)?.run.backend);
        let device = if backend == BackendKind::Flex {
            Device::flex()
        } else {
            open_device(backend)?
        };
        let (config, model) = load_checkpoint(dir, &device)?;
        // A GPU backend's predictions are only handed out once they match the CPU's.
        let size = (config.data.width, config.data.height);
        crate::cross_check::check_checkpoint(
            dir,
            backend,
            &model,
            &device,
            DepthBranch::default(),
            size,
        )?;
        Ok(Inference {
            config,
            backend,
            model,
            device,
            batch_size: DEFAULT_EVAL_BATCH,
        })
    }

    /// The training size `(height, width)` frames are resized to.
    pub fn size(&self) -> (u32, u32) {
        (self.config.data.height, self.config.data.width)
    }

    /// Frames Lanczos-resized to the training size, in parallel. `names` are for errors.
    fn resized(&self, frames: &[&Rgb8Image]) -> Result<Vec<Rgb8Image>> {
        let (h, w) = self.size();
        frames
            .par_iter()
            .map(|f| {
                if (f.height, f.width) == (h, w) {
                    return Ok((*f).clone());
                }
                Ok(LanczosResizer::new().resize(f, w, h)?)
            })
            .collect()
    }

    /// Depth of each frame (any sizes), in batches of [`Self::batch_size`]; the maps come
    /// back at each frame's size (see the module docs). `frames` are in temporal order: the
    /// multi-frame student (unless `branch` is the teacher) matches each against the one
    /// before it, the first against `before` (`None`: the start of the sequence, an empty
    /// cost volume), with `intrinsics` (fractions of width/height).
    pub fn depth(
        &self,
        frames: &[&Rgb8Image],
        before: Option<&Rgb8Image>,
        intrinsics: &NormalisedIntrinsics,
        branch: DepthBranch,
    ) -> Result<Vec<DepthPrediction>> {
        let (h, w) = self.size();
        let k = scaled_k(intrinsics, w, h, false);
        let student = self.model.uses_student(branch);
        let mut previous = match before {
            Some(f) if student => Some(self.resized(&[f])?.remove(0)),
            _ => None,
        };
        let mut out = Vec::with_capacity(frames.len());
        for chunk in frames.chunks(self.batch_size.max(1)) {
            let small = self.resized(chunk)?;
            let refs: Vec<&Rgb8Image> = small.iter().collect();
            let lookups: Vec<Option<&Rgb8Image>> = if student {
                std::iter::once(previous.as_ref())
                    .chain(refs[..refs.len() - 1].iter().map(|f| Some(*f)))
                    .collect()
            } else {
                vec![None; refs.len()]
            };
            let query = depth_query(&refs, &lookups, &vec![k; refs.len()], &self.device)?;
            let disps = scaled_disparities(&self.model, query, branch)?;
            for (d, f) in disps.into_iter().zip(chunk) {
                out.push(native_prediction(d, f.height as usize, f.width as usize));
            }
            if student {
                previous = small.last().cloned();
            }
        }
        Ok(out)
    }

    /// The PoseNet over consecutive frames `(k, k + 1)` → `T_{k+1←k}`, chained into
    /// camera-to-world poses with `P_0 = I` (one pose per frame). `intrinsics` is the
    /// camera's K as fractions of width/height (the SCIPaD PoseNet back-projects with it).
    ///
    /// # Errors
    /// Fewer than 2 frames; a model error.
    pub fn trajectory(
        &self,
        frames: &[&Rgb8Image],
        intrinsics: &NormalisedIntrinsics,
    ) -> Result<Vec<Pose>> {
        if frames.len() < 2 {
            return Err(EvalError::Invalid(format!(
                "a trajectory needs at least 2 frames, got {}",
                frames.len()
            )));
        }
        let (h, w) = self.size();
        let k = scaled_k(intrinsics, w, h, false);
        let batch = self.batch_size.max(1);
        let mut rel = Vec::with_capacity(frames.len() - 1);
        for start in (0..frames.len() - 1).step_by(batch) {
            let end = (start + batch).min(frames.len() - 1); // pairs start..end
            let small = self.resized(&frames[start..=end])?;
            let refs: Vec<&Rgb8Image> = small.iter().collect();
            let first = frames_tensor(&refs[..refs.len() - 1], &self.device);
            let second = frames_tensor(&refs[1..], &self.device);
            rel.extend(relative_poses(&self.model, first, second, &k)?);
        }
        Ok(chain_relative_poses(&rel))
    }
}

/// A network-size scaled disparity resized (bilinear) to `h × w`, with its depth.
fn native_prediction(d: DepthImage, h: usize, w: usize) -> DepthPrediction {
    let data = if (d.height, d.width) == (h, w) {
        d.data
    } else {
        resize_linear(&d.data, d.height, d.width, h, w)
    };
    let depth = data.iter().map(|v| 1.0 / v).collect();
    DepthPrediction {
        scaled_disp: DepthImage {
            height: h,
            width: w,
            data,
        },
        depth: DepthImage {
            height: h,
            width: w,
            data: depth,
        },
    }
}

/// `true` for `.png`, `.jpg`, `.jpeg` (any case).
fn is_image_name(p: &Path) -> bool {
    p.extension()
        .and_then(|e| e.to_str())
        .is_some_and(|e| matches!(e.to_ascii_lowercase().as_str(), "png" | "jpg" | "jpeg"))
}

/// Orders names with digit runs compared as numbers (`2.png` before `10.png`).
fn natural_key(name: &str) -> Vec<(u8, u128, String)> {
    let mut out = Vec::new();
    let mut chars = name.chars().peekable();
    while let Some(&c) = chars.peek() {
        let digits = c.is_ascii_digit();
        let mut run = String::new();
        while let Some(&c) = chars.peek() {
            if c.is_ascii_digit() != digits {
                break;
            }
            run.push(c);
            chars.next();
        }
        if digits {
            out.push((0, run.parse().unwrap_or(u128::MAX), run));
        } else {
            out.push((1, 0, run));
        }
    }
    out
}

/// The frames of `input`: the file itself, or the PNG/JPEG files of a folder (not its
/// sub-folders) in name order, digit runs compared as numbers.
///
/// # Errors
/// A path that does not exist, a file that is not `.png`/`.jpg`/`.jpeg`, a folder without
/// frames.
pub fn list_frames(input: &Path) -> Result<Vec<PathBuf>> {
    if input.is_file() {
        return Ok(vec![input.to_path_buf()]);
    }
    if !input.is_dir() {
        return Err(EvalError::Invalid(format!(
            "{}: no such file or folder",
            input.display()
        )));
    }
    let rd = std::fs::read_dir(input).map_err(|e| DataError::io(input, e))?;
    let mut files: Vec<PathBuf> = rd
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| p.is_file() && is_image_name(p))
        .collect();
    files.sort_by_cached_key(|p| natural_key(&p.file_name().unwrap_or_default().to_string_lossy()));
    if files.is_empty() {
        return Err(EvalError::Invalid(format!(
            "{}: no .png or .jpg frames in this folder",
            input.display()
        )));
    }
    Ok(files)
}

/// What [`run_infer`] does.
#[derive(Debug, Clone)]
pub struct InferOptions {
    pub checkpoint: PathBuf,
    /// An image file or a folder of frames.
    pub input: PathBuf,
    pub out: PathBuf,
    /// Also write `<name>_disp.npy`.
    pub npy: bool,
    /// `None`: the checkpoint's `run.backend`.
    pub backend: Option<BackendKind>,
    /// Run the PoseNet over the frames and write `trajectory.txt` (a folder only).
    pub trajectory: bool,
    pub batch_size: usize,
    /// The multi-frame student (frames of a folder are a sequence) or the teacher.
    pub depth_branch: DepthBranch,
}

/// One written frame.
#[derive(Debug, Clone)]
pub struct InferredFrame {
    pub input: PathBuf,
    pub width: usize,
    pub height: usize,
    pub png: PathBuf,
    pub npy: Option<PathBuf>,
}

/// What [`run_infer`] wrote.
#[derive(Debug, Clone)]
pub struct InferSummary {
    pub backend: BackendKind,
    pub frames: Vec<InferredFrame>,
    pub trajectory: Option<PathBuf>,
    /// Where the trajectory's intrinsics came from.
    pub intrinsics: Option<String>,
}

/// `scipad infer` (see the module docs). Frames are read, predicted and written one batch
/// at a time; with `trajectory` the frames are kept (at the training size) for the PoseNet.
///
/// # Errors
/// A missing checkpoint, an unreadable or corrupt frame (named), `trajectory` on a single
/// image, an output file that cannot be written.
pub fn run_infer(opts: &InferOptions, progress: &mut dyn FnMut(&str)) -> Result<InferSummary> {
    let files = list_frames(&opts.input)?;
    if opts.trajectory && files.len() < 2 {
        return Err(EvalError::Invalid(format!(
            "{}: --trajectory needs a folder of at least 2 frames",
            opts.input.display()
        )));
    }
    let mut inf = Inference::load(&opts.checkpoint, opts.backend)?;
    inf.batch_size = opts.batch_size.max(1);
    std::fs::create_dir_all(&opts.out).map_err(|e| DataError::io(&opts.out, e))?;
    progress(&format!(
        "{} frame(s) from {}, checkpoint {} ({}x{}, backend {})",
        files.len(),
        opts.input.display(),
        opts.checkpoint.display(),
        inf.size().0,
        inf.size().1,
        inf.backend.name()
    ));
    // The camera: the folder's intrinsics.json, else Monodepth2's KITTI K (the student's
    // cost volume and the SCIPaD PoseNet back-project with it).
    let json = opts.input.join("intrinsics.json");
    let (intrinsics, intrinsics_source) = if json.is_file() {
        (
            scipad_data::own_frames::read_intrinsics(&json)?,
            json.display().to_string(),
        )
    } else {
        (
            NormalisedIntrinsics::MONODEPTH2,
            "Monodepth2's KITTI K (fx 0.58, fy 1.92, cx = cy = 0.5 of the size); put an \
             intrinsics.json in the folder for your camera's"
                .to_string(),
        )
    };
    let mut written = Vec::with_capacity(files.len());
    let mut kept: Vec<Rgb8Image> = Vec::new();
    let mut before: Option<Rgb8Image> = None;
    let mut names = std::collections::HashSet::new();
    for chunk in files.chunks(inf.batch_size) {
        let frames = chunk
            .par_iter()
            .map(|p| Ok(decode_file(p)?))
            .collect::<Result<Vec<Rgb8Image>>>()?;
        let refs: Vec<&Rgb8Image> = frames.iter().collect();
        let preds = inf.depth(&refs, before.as_ref(), &intrinsics, opts.depth_branch)?;
        for ((path, frame), pred) in chunk.iter().zip(&frames).zip(&preds) {
            let stem = path
                .file_stem()
                .map(|s| s.to_string_lossy().into_owned())
                .unwrap_or_else(|| "frame".into());
            if !names.insert(stem.clone()) {
                return Err(EvalError::Invalid(format!(
                    "{}: another frame of the folder has the name `{stem}` (different \
                     extension); outputs would overwrite each other",
                    path.display()
                )));
            }
            let png = opts.out.join(format!("{stem}_disp.png"));
            write_png(&png, &colorize_disparity(&pred.scaled_disp))
                .map_err(|e| EvalError::Invalid(e.to_string()))?;
            let npy = if opts.npy {
                let p = opts.out.join(format!("{stem}_disp.npy"));
                write_npy_images(&p, std::slice::from_ref(&pred.scaled_disp))?;
                Some(p)
            } else {
                None
            };
            written.push(InferredFrame {
                input: path.clone(),
                width: frame.width as usize,
                height: frame.height as usize,
                png,
                npy,
            });
        }
        if opts.trajectory {
            kept.extend(inf.resized(&refs)?);
        }
        before = frames.last().cloned();
        progress(&format!("depth: {}/{} frames", written.len(), files.len()));
    }
    let mut summary = InferSummary {
        backend: inf.backend,
        frames: written,
        trajectory: None,
        intrinsics: None,
    };
    if opts.trajectory {
        let refs: Vec<&Rgb8Image> = kept.iter().collect();
        let poses = inf.trajectory(&refs, &intrinsics)?;
        let path = opts.out.join("trajectory.txt");
        write_kitti_poses(&path, &poses)?;
        progress(&format!("trajectory: {} poses", poses.len()));
        summary.trajectory = Some(path);
        summary.intrinsics = Some(intrinsics_source);
    }
    Ok(summary)
}

/// The inputs of [`scipad_eval::report::write_report`] for a finished
/// [`crate::evaluate::evaluate_checkpoint`] run: up to `samples` split images evenly spread
/// over the split (input picture, predicted disparity from `disp.npy`, ground truth exported
/// again), and each sequence's trajectories (the written pose file and the ground truth read
/// back; a ground truth that is not a local file leaves the plot out with a note).
///
/// # Errors
/// A file of the run that cannot be read back (named).
pub fn checkpoint_report_inputs(
    opts: &CheckpointEvalOptions,
    report: &CheckpointReport,
    samples: usize,
) -> Result<ReportInputs> {
    let mut inputs = ReportInputs {
        title: format!(
            "scipad evaluation: {}",
            opts.checkpoint.file_name().map_or_else(
                || opts.checkpoint.display().to_string(),
                |n| n.to_string_lossy().into_owned()
            )
        ),
        header: vec![
            ("checkpoint".into(), report.checkpoint.display().to_string()),
            ("data".into(), report.data.clone()),
            ("split".into(), report.split.display().to_string()),
            (
                "model".into(),
                format!(
                    "{} PoseNet, {}x{}",
                    report.pose_net, report.height, report.width
                ),
            ),
            ("backend".into(), report.backend.clone()),
        ],
        notes: report.notes.clone(),
        depth: None,
        odometry: Vec::new(),
    };
    if let (Some(depth), Some(pred_path), Some(gt_kind)) =
        (&report.depth, &report.predictions, report.ground_truth)
    {
        let Split::Raw(lines) = read_split(&opts.split)? else {
            return Err(EvalError::Invalid(format!(
                "{}: not a KITTI Raw split",
                opts.split.display()
            )));
        };
        let preds = read_npy_images(pred_path)?;
        let n = samples.min(lines.len()).min(preds.len());
        let picks: Vec<usize> = (0..n).map(|i| i * lines.len() / n).collect();
        let source = open_source(&opts.data, None)?;
        let chosen: Vec<_> = picks.iter().map(|&i| lines[i].clone()).collect();
        let gt = export_ground_truth(source.as_ref(), &chosen, gt_kind)?;
        let mut section = DepthSection {
            report: depth.clone(),
            samples: Vec::new(),
        };
        for ((&i, line), gt) in picks.iter().zip(&chosen).zip(gt) {
            let png = scipad_data::raw::frame_key(&line.folder, line.side, line.frame, "png");
            let jpg = scipad_data::raw::frame_key(&line.folder, line.side, line.frame, "jpg");
            let (key, bytes) = match source.read(&png) {
                Ok(b) => (png, b),
                Err(_) => (jpg.clone(), source.read(&jpg)?),
            };
            let img = decode_rgb8(&bytes, Path::new(&source.location(&key)))?;
            section.samples.push(DepthSample {
                name: line.to_line(),
                index: i,
                image: RgbImage {
                    width: img.width as usize,
                    height: img.height as usize,
                    data: img.data,
                },
                pred_disp: preds[i].clone(),
                gt,
            });
        }
        inputs.depth = Some(section);
    } else if let Some(depth) = &report.depth {
        // Make3D: the table only (its 21x305 ground truth does not line up with a picture).
        inputs.depth = Some(DepthSection {
            report: depth.clone(),
            samples: Vec::new(),
        });
    }
    for seq in &report.odometry {
        let pred = read_kitti_poses(&seq.trajectory)?;
        let gt_path = Path::new(&seq.ground_truth);
        let trajectories = if gt_path.is_file() {
            let all = read_kitti_poses(gt_path)?;
            let first = seq.first_frame as usize;
            all.get(first..first + seq.frames)
                .map(|gt| (gt.to_vec(), pred))
        } else {
            None
        };
        if trajectories.is_none() {
            inputs.notes.push(format!(
                "sequence {}: no trajectory plot ({} is not a local file holding frames \
                 {}..{})",
                seq.sequence,
                seq.ground_truth,
                seq.first_frame,
                seq.first_frame as usize + seq.frames
            ));
        }
        inputs.odometry.push(OdometrySection {
            sequence: seq.sequence.clone(),
            report: seq.report.clone(),
            trajectories,
        });
    }
    Ok(inputs)
}
