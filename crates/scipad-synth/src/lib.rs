//! Renderer for a synthetic dataset in the KITTI Raw and KITTI Odometry layouts.
//!
//! [`generate`] ray-casts driving sequences and writes them where the real KITTI readers of
//! `scipad-data` expect them, so that every reader, the training snippets and the
//! evaluation run end to end on a fresh machine without the 180 GB dataset.
//!
//! # What it renders
//! - A ground plane with a two-lane road that follows the camera path (asphalt noise at
//!   several scales, a dashed lane divider and solid edge lines), paved sidewalks with slab
//!   joints, and grass-like terrain beyond ([`scene`] documents the layout across the road).
//! - Building facades on both sides: boxes 8-22 m long and 5-22 m high with noise-textured
//!   walls and a grid of windows; parked cars (body + cabin boxes) on both parking strips;
//!   3-6 moving cars per drive in the oncoming lane, driving along the path.
//! - A sky gradient that is infinitely far away: depth 0 (invalid) in the ground truth.
//! - Lighting is ambient plus one Lambertian sun, nothing view-dependent: a static point
//!   has the same colour in every frame (up to texture filtering, below).
//!
//! # Files (`<out>/...`)
//! KITTI Raw: `2000_01_01/calib_cam_to_cam.txt`, `calib_velo_to_cam.txt`, and per drive
//! `2000_01_01/2000_01_01_drive_%04d_sync/` (drives numbered from 1) with
//! `image_02/data/%010d.png`, `image_03/data/%010d.png` (RGB8),
//! `velodyne_points/data/%010d.bin` (float32 x, y, z, reflectance) and
//! `proj_depth/groundtruth/image_0{2,3}/%010d.png` (dense z-depth, uint16 = round(256 d),
//! 0 = invalid: sky, or beyond 255 m).
//! Extras, not KITTI files: `poses_cam2.txt` (camera-2 poses `T_w_c2`, KITTI pose format,
//! world = the drive's first camera-0 pose), `semantic/image_0{2,3}/%010d.png` (8-bit
//! [`scene::Class`] per pixel) and `moving_mask/image_0{2,3}/%010d.png` (255 where a moving
//! car covers any part of the pixel).
//! KITTI Odometry: `odometry/sequences/%02d/{image_2,image_3}/%06d.png` (hard links to the
//! raw frames, copies where links fail), `calib.txt` (P0-P3, Tr), `times.txt`, and
//! `odometry/poses/%02d.txt` (camera-0 poses); sequence `k` is drive `k + 1`.
//! Splits: `splits/synth/{train,val,test}_files.txt` (raw lines) and
//! `splits/synth_odom/...` (odometry lines); [`splits`] documents the policy.
//!
//! # Conventions
//! - Cameras (see [`rig`]): KITTI's rectified intrinsics scaled to the preset size (fx by
//!   the width, fy by the height), `R_rect_00 = I`, image_02 6 cm left of camera 0 and
//!   image_03 48 cm right (baseline 0.54 m), pixel centres at integer coordinates.
//! - Poses `T_w_c` map camera to world; camera axes x right, y down, z forward.
//! - Velodyne 0.27 m behind and 8 cm above camera 0, x forward, y left, z up: a point's
//!   Velodyne x is its camera-0 z plus 0.27 m.
//! - Every number is rounded to the precision it is written with (6-digit `%e`) before
//!   rendering, so pixels, depths and files agree exactly.
//! - Deterministic: a seed gives bit-identical files whatever the thread count.
//!
//! # Limits
//! - Geometry is a plane and boxes: no curbs, trees, pedestrians, shadows, reflections,
//!   motion blur, noise, exposure changes or lens distortion (`D_0x` = 0).
//! - Textures fade out octaves whose wavelength is below 6 pixel footprints (gone below 3):
//!   an analytic anti-aliasing that keeps them smooth enough for bilinear warping; colour
//!   is the mean of 3x3 rays per pixel. So the same point seen from farther is a little
//!   smoother, and edges are anti-aliased in colour while depth, class and moving mask use
//!   the centre ray (the mask: any of the 9 rays). That alone ([`Texture::Smooth`]) leaves
//!   surfaces nearly flat at pixel scale at small sizes, and the frames then hardly
//!   constrain depth; the default [`Texture::Rich`] multiplies every surface by scale-free
//!   detail kept down to 1.5-3 footprints (see [`Texture`]).
//! - Measured on the Tiny preset with rich textures (tests/geometry.rs): warping frame +1
//!   into frame 0 with the ground truth leaves a mean absolute error of about 1.2/255 on
//!   judgeable pixels; a half-pixel sampling error gives 4.1/255, fx + 1 px in the source
//!   view 3.2/255, mixed align-corners 2.5/255, cx + 1 px 5.8/255, the inverted pose
//!   16.0/255. A plane sweep with the true motion at 192x64 (tests/plane_sweep.rs) finds
//!   depth to Abs Rel 0.19 with rich textures, 0.24 with smooth ones.
//! - The ground is one plane per drive (fitted 1.65 m below the mean camera position along
//!   the mean camera down axis): real trajectories with hills leave the camera higher or
//!   lower than 1.65 m above it.
//! - The Velodyne scan is instantaneous (no rolling sweep), its 64 beams are evenly spaced
//!   between +2.0 and -24.8 degrees, it has no noise and no ego-vehicle returns.
//! - Moving cars follow the path in the oncoming lane; they can overlap parked cars on
//!   sharp turns.

pub mod math;
pub mod noise;
pub mod output;
pub mod render;
pub mod rig;
pub mod scene;
pub mod splits;
pub mod summary;
pub mod trajectory;

use std::path::{Path, PathBuf};
use std::str::FromStr;
use std::sync::atomic::{AtomicUsize, Ordering};
use std::time::Instant;

use rayon::prelude::*;
use scipad_data::depth_png::write_depth_png;
use scipad_data::velodyne::DepthMap;

pub use output::{FileCounts, Kind};
pub use summary::SynthSummary;
pub use trajectory::Trajectory;

use math::{fmt_e, Pose};
use output::*;
use render::{render_camera, scan_lidar, CameraImage, LidarModel};
use rig::Rig;
use scene::Scene;

/// Errors of the generator; each names the file involved.
#[derive(Debug, thiserror::Error)]
pub enum SynthError {
    #[error("{path}: {source}")]
    Io {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    /// An input file (KITTI poses) that does not parse or is too short, or an output
    /// that could not be encoded.
    #[error("{path}: {message}")]
    Input { path: PathBuf, message: String },
    /// Options that make no dataset.
    #[error("invalid option: {0}")]
    Invalid(String),
    /// A `scipad-data` reader or writer failed (it names the file).
    #[error(transparent)]
    Data(#[from] scipad_data::DataError),
}

impl SynthError {
    pub fn io(path: impl AsRef<Path>, source: std::io::Error) -> Self {
        SynthError::Io {
            path: path.as_ref().to_path_buf(),
            source,
        }
    }
}

/// Image sizes, from a test size up to the full KITTI frame.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Default)]
pub enum Preset {
    /// 160x48: unit tests.
    #[default]
    Tiny,
    /// 320x96.
    Small,
    /// 640x192, Monodepth2's training resolution.
    Medium,
    /// 1242x375, the real rectified KITTI frame.
    Kitti,
}

impl Preset {
    pub const NAMES: [&'static str; 4] = ["tiny", "small", "medium", "kitti"];

    pub fn name(self) -> &'static str {
        Self::NAMES[self as usize]
    }

    /// `(width, height)` in pixels.
    pub fn size(self) -> (usize, usize) {
        match self {
            Preset::Tiny => (160, 48),
            Preset::Small => (320, 96),
            Preset::Medium => (640, 192),
            Preset::Kitti => (1242, 375),
        }
    }

    /// Horizontal Velodyne step (degrees): coarser for small images, HDL-64E's ~0.17 at
    /// 10 Hz for the full frame.
    pub fn lidar_azimuth_step(self) -> f64 {
        match self {
            Preset::Tiny => 1.0,
            Preset::Small => 0.5,
            Preset::Medium => 0.25,
            Preset::Kitti => 0.17,
        }
    }
}

impl FromStr for Preset {
    type Err = SynthError;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        match s.to_ascii_lowercase().as_str() {
            "tiny" => Ok(Preset::Tiny),
            "small" => Ok(Preset::Small),
            "medium" => Ok(Preset::Medium),
            "kitti" => Ok(Preset::Kitti),
            _ => Err(SynthError::Invalid(format!(
                "unknown preset `{s}` (expected one of {})",
                Preset::NAMES.join(", ")
            ))),
        }
    }
}

impl std::fmt::Display for Preset {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

/// How much surface detail the scene has.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Default)]
pub enum Texture {
    /// Band-limited textures that keep only wavelengths above 3-6 pixel footprints: smooth
    /// at pixel scale, so the photometric error barely depends on depth at small sizes.
    Smooth,
    /// [`Texture::Smooth`] times scale-free detail kept down to 1.5-3 footprints, on the
    /// ground and on every box: per-pixel contrast at any distance, so that the photometric
    /// error pins depth down per pixel even at 64x192 (tests/depth_signal.rs of scipad-train
    /// measures it). The default.
    #[default]
    Rich,
}

impl Texture {
    pub const NAMES: [&'static str; 2] = ["smooth", "rich"];

    pub fn name(self) -> &'static str {
        Self::NAMES[self as usize]
    }
}

impl FromStr for Texture {
    type Err = SynthError;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        match s.to_ascii_lowercase().as_str() {
            "smooth" => Ok(Texture::Smooth),
            "rich" => Ok(Texture::Rich),
            _ => Err(SynthError::Invalid(format!(
                "unknown texture `{s}` (expected one of {})",
                Texture::NAMES.join(", ")
            ))),
        }
    }
}

impl std::fmt::Display for Texture {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

/// What to generate.
#[derive(Clone, Debug, PartialEq)]
pub struct SynthOptions {
    pub out: PathBuf,
    pub preset: Preset,
    pub seed: u64,
    pub drives: usize,
    pub frames_per_drive: usize,
    pub trajectory: Trajectory,
    /// Rendering threads; `None` uses rayon's global pool.
    pub threads: Option<usize>,
    /// Override the preset's image size (`(width, height)`), e.g. for tests.
    pub size: Option<(usize, usize)>,
    /// Surface detail ([`Texture::Rich`] unless set).
    pub texture: Texture,
}

impl SynthOptions {
    /// Defaults: Tiny preset, seed 0, 2 drives of 20 frames, generated trajectories.
    pub fn new(out: impl Into<PathBuf>) -> SynthOptions {
        SynthOptions {
            out: out.into(),
            preset: Preset::Tiny,
            seed: 0,
            drives: 2,
            frames_per_drive: 20,
            trajectory: Trajectory::Generated,
            threads: None,
            size: None,
            texture: Texture::default(),
        }
    }

    /// `(width, height)` of the rendered images: the override, else the preset's.
    pub fn image_size(&self) -> (usize, usize) {
        self.size.unwrap_or(self.preset.size())
    }
}

impl Default for SynthOptions {
    /// [`SynthOptions::new`] writing to `./synth`.
    fn default() -> Self {
        SynthOptions::new("synth")
    }
}

/// One rendered frame's files and counts.
struct FrameResult {
    files: FileCounts,
    lidar_points: u64,
}

/// Renders and writes the whole dataset. `progress(done, total)` is called after each
/// frame (from the rendering threads, in completion order).
pub fn generate(
    opts: &SynthOptions,
    progress: &(dyn Fn(usize, usize) + Sync),
) -> Result<SynthSummary, SynthError> {
    let start = Instant::now();
    let (width, height) = opts.image_size();
    if opts.drives == 0 || opts.frames_per_drive == 0 {
        return Err(SynthError::Invalid(
            "drives and frames_per_drive must be at least 1".into(),
        ));
    }
    if width < 8 || height < 8 {
        return Err(SynthError::Invalid(format!(
            "image size {width}x{height} is below 8x8"
        )));
    }
    if opts.drives > 100 {
        return Err(SynthError::Invalid(
            "at most 100 drives (odometry sequences are numbered %02d)".into(),
        ));
    }
    let out = &opts.out;
    let rig = Rig::new(width, height);
    let dt = opts.trajectory.frame_dt();
    let mut files = FileCounts::default();

    let date_dir = out.join(DATE);
    files.add(
        Kind::Calibration,
        write_text(
            &date_dir.join("calib_cam_to_cam.txt"),
            &rig.cam_to_cam_text(),
        )?,
    );
    files.add(
        Kind::Calibration,
        write_text(
            &date_dir.join("calib_velo_to_cam.txt"),
            &rig.velo_to_cam_text(),
        )?,
    );

    // Poses and scenes, serially (cheap); then every frame in parallel.
    let mut drives = Vec::with_capacity(opts.drives);
    for d in 0..opts.drives {
        let cam0 = trajectory::drive_poses(&opts.trajectory, opts.seed, d, opts.frames_per_drive)?;
        let scene = Scene::build(opts.seed.wrapping_add(mix_drive(d)), &cam0, opts.texture);
        drives.push((cam0, scene));
    }
    let cam2_in_0 = rig.camera_in_cam0(2);
    let cam3_in_0 = rig.camera_in_cam0(3);
    let velo_in_0 = rig.velo_in_cam0();
    let lidar = LidarModel::hdl64(opts.preset.lidar_azimuth_step());
    let total = opts.drives * opts.frames_per_drive;
    let done = AtomicUsize::new(0);

    let render_frame = |job: usize| -> Result<FrameResult, SynthError> {
        let (d, f) = (job / opts.frames_per_drive, job % opts.frames_per_drive);
        let (cam0, scene) = &drives[d];
        let boxes = scene.boxes_at(f as f64 * dt);
        let mut fc = FileCounts::default();
        for (cam, in0) in [(2usize, &cam2_in_0), (3, &cam3_in_0)] {
            let pose = cam0[f].compose(in0);
            let img = render_camera(scene, &boxes, &pose, &rig.k, width, height);
            fc.add(
                Kind::Image,
                write_png8(&raw_image_path(out, d, cam, f), width, height, 3, &img.rgb)?,
            );
            fc.add(
                Kind::DepthGt,
                write_depth(&depth_gt_path(out, d, cam, f), &img)?,
            );
            fc.add(
                Kind::Semantic,
                write_png8(&semantic_path(out, d, cam, f), width, height, 1, &img.class)?,
            );
            fc.add(
                Kind::MovingMask,
                write_png8(
                    &moving_mask_path(out, d, cam, f),
                    width,
                    height,
                    1,
                    &img.moving,
                )?,
            );
        }
        let velo_pose = cam0[f].compose(&velo_in_0);
        let points = scan_lidar(scene, &boxes, &velo_pose, &lidar);
        fc.add(
            Kind::Velodyne,
            write_velodyne(&velodyne_path(out, d, f), &points)?,
        );
        let n = done.fetch_add(1, Ordering::SeqCst) + 1;
        progress(n, total);
        Ok(FrameResult {
            files: fc,
            lidar_points: points.len() as u64,
        })
    };
    let run_all = || -> Result<Vec<FrameResult>, SynthError> {
        (0..total).into_par_iter().map(render_frame).collect()
    };
    let results = match opts.threads {
        Some(n) => rayon::ThreadPoolBuilder::new()
            .num_threads(n.max(1))
            .build()
            .map_err(|e| SynthError::Invalid(format!("cannot start {n} rendering threads: {e}")))?
            .install(run_all)?,
        None => run_all()?,
    };
    let mut lidar_points = 0;
    for r in results {
        files = files.merge(r.files);
        lidar_points += r.lidar_points;
    }

    // Poses, odometry layout.
    let mut hard_links = true;
    let odo_calib = rig.odometry_calib_text();
    for (d, (cam0, _)) in drives.iter().enumerate() {
        let cam2: Vec<Pose> = cam0.iter().map(|p| p.compose(&cam2_in_0)).collect();
        files.add(
            Kind::Poses,
            write_text(&poses_cam2_path(out, d), &pose_lines(&cam2))?,
        );
        files.add(
            Kind::Poses,
            write_text(&odometry_poses_path(out, d), &pose_lines(cam0))?,
        );
        let seq = odometry_sequence_dir(out, d);
        files.add(
            Kind::Calibration,
            write_text(&seq.join("calib.txt"), &odo_calib)?,
        );
        let times: String = (0..opts.frames_per_drive)
            .map(|f| format!("{}\n", fmt_e(f as f64 * dt, 6)))
            .collect();
        files.add(Kind::Poses, write_text(&seq.join("times.txt"), &times)?);
        for f in 0..opts.frames_per_drive {
            for cam in [2, 3] {
                let (bytes, linked) = link_or_copy(
                    &raw_image_path(out, d, cam, f),
                    &odometry_image_path(out, d, cam, f),
                )?;
                hard_links &= linked;
                files.add(Kind::OdometryImage, bytes);
            }
        }
    }

    // Splits.
    let sp = splits::make_splits(opts.seed, opts.drives, opts.frames_per_drive);
    for (name, lines) in [
        ("synth", splits::raw_lines as fn(&[splits::Entry]) -> String),
        ("synth_odom", splits::odometry_lines),
    ] {
        let dir = out.join("splits").join(name);
        for (file, entries) in [
            ("train_files.txt", &sp.train),
            ("val_files.txt", &sp.val),
            ("test_files.txt", &sp.test),
        ] {
            files.add(Kind::Split, write_text(&dir.join(file), &lines(entries))?);
        }
    }
    let counts = (sp.train.len(), sp.val.len(), sp.test.len());
    Ok(SynthSummary {
        out: out.clone(),
        preset: opts.preset,
        seed: opts.seed,
        drives: opts.drives,
        frames_per_drive: opts.frames_per_drive,
        width,
        height,
        files,
        lidar_points,
        splits: vec![
            ("synth".into(), counts.0, counts.1, counts.2),
            ("synth_odom".into(), counts.0, counts.1, counts.2),
        ],
        odometry_hard_links: hard_links,
        elapsed: start.elapsed(),
    })
}

fn mix_drive(d: usize) -> u64 {
    noise::mix64(0x6472_6976_65 + d as u64)
}

/// KITTI pose lines: 12 `%e` numbers of `[R | t]`, row-major.
fn pose_lines(poses: &[Pose]) -> String {
    poses
        .iter()
        .map(|p| {
            p.to_row_major_3x4()
                .iter()
                .map(|x| fmt_e(*x, 6))
                .collect::<Vec<_>>()
                .join(" ")
                + "\n"
        })
        .collect()
}

/// Dense GT depth through `scipad-data`'s KITTI writer (round(256 d), 0 = invalid).
fn write_depth(path: &Path, img: &CameraImage) -> Result<u64, SynthError> {
    if let Some(dir) = path.parent() {
        std::fs::create_dir_all(dir).map_err(|e| SynthError::io(dir, e))?;
    }
    let map = DepthMap {
        width: img.width,
        height: img.height,
        data: img.depth.clone(),
    };
    write_depth_png(path, &map)?;
    Ok(std::fs::metadata(path)
        .map_err(|e| SynthError::io(path, e))?
        .len())
}
