//! The KITTI Raw dataset kind.
//!
//! Layout (relative to the dataset root):
//! ```text
//! <date>/calib_cam_to_cam.txt, calib_velo_to_cam.txt
//! <date>/<drive>_sync/image_02/data/%010d.{png,jpg}        left colour camera (`l`)
//! <date>/<drive>_sync/image_03/data/%010d.{png,jpg}        right colour camera (`r`)
//! <date>/<drive>_sync/velodyne_points/data/%010d.bin       LiDAR scans
//! <date>/<drive>_sync/proj_depth/groundtruth/image_02/%010d.png   improved ground truth
//! ```
//! Frames may be PNG (as distributed) or JPEG (as Monodepth2 users convert them); each frame
//! uses whichever exists (PNG when both do). Calibration is read per date folder, and only
//! when [`IntrinsicsChoice::Calibration`] asks for it.

use std::collections::hash_map::Entry;
use std::collections::HashMap;
use std::sync::Arc;

use crate::calib::CamToCam;
use crate::dataset::{
    frames_by_number, is_date_folder, kitti_candidate, Candidate, DatasetKind, DatasetOptions,
    IndexedDataset, IntrinsicsChoice, NormalisedIntrinsics,
};
use crate::error::Result;
use crate::source::Source;
use crate::split::{read_split, RawSplitLine, Side, Split};
use crate::DataError;

/// `<folder>/image_0{2,3}/data`: the frame folder of a drive and side.
pub fn image_dir(folder: &str, side: Side) -> String {
    format!("{folder}/image_0{}/data", side.camera())
}

/// Key of a frame with the given extension (`png` or `jpg`).
pub fn frame_key(folder: &str, side: Side, frame: u32, ext: &str) -> String {
    format!("{}/{frame:010}.{ext}", image_dir(folder, side))
}

/// Key of a Velodyne scan.
pub fn velodyne_key(folder: &str, frame: u32) -> String {
    format!("{folder}/velodyne_points/data/{frame:010}.bin")
}

/// Key of an improved ground-truth depth PNG (camera 2, as KITTI distributes it).
pub fn groundtruth_key(folder: &str, frame: u32) -> String {
    format!("{folder}/proj_depth/groundtruth/image_02/{frame:010}.png")
}

/// Key of a date's `calib_cam_to_cam.txt`.
pub fn cam_to_cam_key(date: &str) -> String {
    format!("{date}/calib_cam_to_cam.txt")
}

/// Key of a date's `calib_velo_to_cam.txt`.
pub fn velo_to_cam_key(date: &str) -> String {
    format!("{date}/calib_velo_to_cam.txt")
}

/// Reads and parses a date's `calib_cam_to_cam.txt` through a source.
pub fn read_cam_to_cam(source: &dyn Source, date: &str) -> Result<CamToCam> {
    let key = cam_to_cam_key(date);
    let bytes = source.read(&key)?;
    let text = String::from_utf8(bytes).map_err(|_| {
        DataError::format(source.location(&key), "calibration file is not UTF-8 text")
    })?;
    CamToCam::parse(source.location(&key), &text)
}

/// Every split line in a drive folder: all frames of `image_02`, sorted (used when no split
/// file is given; only snippets whose frames all exist are kept).
fn all_left_frames(source: &dyn Source) -> Result<Vec<RawSplitLine>> {
    let mut out = Vec::new();
    for date in source
        .list_dir("")?
        .dirs
        .into_iter()
        .filter(|d| is_date_folder(d))
    {
        for drive in source
            .list_dir(&date)?
            .dirs
            .into_iter()
            .filter(|d| d.ends_with("_sync"))
        {
            let folder = format!("{date}/{drive}");
            let files = source.list_dir(&image_dir(&folder, Side::Left))?.files;
            let mut frames: Vec<i64> = frames_by_number(&files).into_keys().collect();
            frames.sort_unstable();
            out.extend(
                frames
                    .into_iter()
                    .filter_map(|f| u32::try_from(f).ok())
                    .map(|frame| RawSplitLine {
                        folder: folder.clone(),
                        frame,
                        side: Side::Left,
                        line: 0,
                    }),
            );
        }
    }
    Ok(out)
}

/// Opens a KITTI Raw dataset on `source` (see [`crate::dataset::open_dataset`]).
pub fn open(source: Arc<dyn Source>, options: &DatasetOptions) -> Result<IndexedDataset> {
    let (lines, from_split, summary) = match &options.split {
        Some(path) => match read_split(path)? {
            Split::Raw(lines) => {
                let n = lines.len();
                (
                    lines,
                    true,
                    format!("split {} with {n} lines", path.display()),
                )
            }
            Split::Odometry(_) => {
                return Err(DataError::parse(
                    path,
                    1,
                    "this is an Odometry split (`SEQ FRAME SIDE`), the dataset is KITTI Raw",
                ))
            }
        },
        None => (
            all_left_frames(source.as_ref())?,
            false,
            "all image_02 frames".to_string(),
        ),
    };

    // One listing per (drive, side).
    let mut listings: HashMap<(String, Side), HashMap<i64, String>> = HashMap::new();
    // Normalised intrinsics per (date, side), from calibration when asked.
    let mut intrinsics: HashMap<(String, Side), NormalisedIntrinsics> = HashMap::new();
    let mut candidates: Vec<Candidate> = Vec::with_capacity(lines.len());
    for line in &lines {
        let key = (line.folder.clone(), line.side);
        if let Entry::Vacant(slot) = listings.entry(key.clone()) {
            let files = source.list_dir(&image_dir(&line.folder, line.side))?.files;
            slot.insert(frames_by_number(&files));
        }
        let frames = &listings[&key];
        let k = match options.intrinsics {
            IntrinsicsChoice::Monodepth2 => NormalisedIntrinsics::MONODEPTH2,
            IntrinsicsChoice::Calibration => {
                let dk = (line.date().to_string(), line.side);
                match intrinsics.get(&dk) {
                    Some(k) => *k,
                    None => {
                        let calib = read_cam_to_cam(source.as_ref(), line.date())?;
                        let k = calib.cameras[line.side.camera()].normalised_intrinsics();
                        intrinsics.insert(dk, k);
                        k
                    }
                }
            }
        };
        let dir = image_dir(&line.folder, line.side);
        let c = kitti_candidate(
            line.to_line(),
            &dir,
            line.frame as i64,
            &options.offsets,
            frames,
            |n, ext| format!("{n:010}.{ext}"),
            k,
            line.side,
        );
        // Without a split file, frames at the ends of a drive simply are not snippets.
        if from_split || c.missing.is_none() {
            candidates.push(c);
        }
    }
    Ok(IndexedDataset::build(
        DatasetKind::KittiRaw,
        source,
        candidates,
        options.missing,
        summary,
    ))
}

/// Reads and parses a date's `calib_velo_to_cam.txt` through a source.
pub fn read_velo_to_cam(source: &dyn Source, date: &str) -> Result<crate::calib::VeloToCam> {
    let key = velo_to_cam_key(date);
    let bytes = source.read(&key)?;
    let text = String::from_utf8(bytes).map_err(|_| {
        DataError::format(source.location(&key), "calibration file is not UTF-8 text")
    })?;
    crate::calib::VeloToCam::parse(source.location(&key), &text)
}

/// The sparse ground truth of a split line, projected from its Velodyne scan onto the
/// line's camera exactly as Monodepth2's `generate_depth_map` (see [`crate::velodyne`]).
pub fn velodyne_depth(
    source: &dyn Source,
    line: &RawSplitLine,
) -> Result<crate::velodyne::DepthMap> {
    let cam2cam = read_cam_to_cam(source, line.date())?;
    let velo2cam = read_velo_to_cam(source, line.date())?;
    let key = velodyne_key(&line.folder, line.frame);
    let points = crate::velodyne::parse_velodyne(source.location(&key), &source.read(&key)?)?;
    crate::velodyne::project_to_depth_map(&cam2cam, &velo2cam, &points, line.side.camera())
}

/// The improved ground truth (`proj_depth/groundtruth/image_02`) of a split line's frame.
pub fn improved_groundtruth(
    source: &dyn Source,
    line: &RawSplitLine,
) -> Result<crate::velodyne::DepthMap> {
    let key = groundtruth_key(&line.folder, line.frame);
    crate::depth_png::decode_depth_png(source.location(&key), &source.read(&key)?)
}
