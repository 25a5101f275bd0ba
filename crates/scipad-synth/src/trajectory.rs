//! Camera-0 paths: generated smooth driving, or real KITTI Odometry trajectories.
//!
//! Either way a drive is a list of camera-0 poses `T_w_c0` at 10 Hz, expressed in the frame
//! of its first pose (as KITTI Odometry's poses), rounded to the 6-digit `%e` precision of
//! the pose files so that renderer and files agree exactly.

use std::path::{Path, PathBuf};

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use crate::math::{round_e, Mat3, Pose, Vec3};
use crate::SynthError;

/// KITTI's frame rate.
pub const FRAME_DT: f64 = 0.1;

/// Where the camera path of each drive comes from.
#[derive(Clone, Debug, PartialEq)]
pub enum Trajectory {
    /// Real KITTI Odometry camera-0 poses from `<poses_dir>/<sequence:02>.txt`. Drive `d`
    /// uses poses `start + (d * frames_per_drive + k) * step`, `k = 0..frames_per_drive`.
    Kitti {
        poses_dir: PathBuf,
        sequence: u32,
        start: usize,
        step: usize,
    },
    /// Smooth driving with straights, turns of 25-80 m radius, speed changes between 5 and
    /// 13 m/s and a little pitch and roll; needs no external files (the default).
    Generated,
}

impl Trajectory {
    /// Seconds between consecutive frames of a drive.
    pub fn frame_dt(&self) -> f64 {
        match self {
            Trajectory::Kitti { step, .. } => FRAME_DT * (*step).max(1) as f64,
            Trajectory::Generated => FRAME_DT,
        }
    }
}

/// Camera-0 poses of one drive, in the frame of its first pose, rounded as written.
pub fn drive_poses(
    traj: &Trajectory,
    seed: u64,
    drive: usize,
    frames: usize,
) -> Result<Vec<Pose>, SynthError> {
    let raw = match traj {
        Trajectory::Generated => generated(seed, drive, frames),
        Trajectory::Kitti {
            poses_dir,
            sequence,
            start,
            step,
        } => {
            let path = poses_dir.join(format!("{sequence:02}.txt"));
            let all = read_kitti_poses(&path)?;
            let step = (*step).max(1);
            let first = start + drive * frames * step;
            let last = first + frames.saturating_sub(1) * step;
            if last >= all.len() {
                return Err(SynthError::Input {
                    path,
                    message: format!(
                        "drive {drive} needs poses {first}..={last} (step {step}) but the file has {} poses",
                        all.len()
                    ),
                });
            }
            (0..frames).map(|k| all[first + k * step]).collect()
        }
    };
    let base_inv = raw[0].inverse();
    Ok(raw
        .iter()
        .map(|p| round_pose(&base_inv.compose(p)))
        .collect())
}

/// A pose as read back from a `%e` pose line.
pub fn round_pose(p: &Pose) -> Pose {
    let v = p.to_row_major_3x4().map(|x| round_e(x, 6));
    Pose::from_row_major_3x4(&v)
}

/// KITTI Odometry pose file, through `scipad-data`'s reader.
fn read_kitti_poses(path: &Path) -> Result<Vec<Pose>, SynthError> {
    let poses = scipad_data::odometry::read_poses(path)?;
    if poses.is_empty() {
        return Err(SynthError::Input {
            path: path.into(),
            message: "no poses".into(),
        });
    }
    Ok(poses
        .iter()
        .map(|m| {
            let mut v = [0.0; 12];
            for r in 0..3 {
                v[r * 4..r * 4 + 4].copy_from_slice(&m[r]);
            }
            Pose::from_row_major_3x4(&v)
        })
        .collect())
}

/// Smooth generated driving: a speed and a yaw rate that change piecewise, low-pass
/// filtered, integrated at 100 Hz and sampled at 10 Hz.
fn generated(seed: u64, drive: usize, frames: usize) -> Vec<Pose> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed ^ 0x7472_616a ^ ((drive as u64) << 32));
    let sub = 10; // integration steps per frame
    let dt = FRAME_DT / sub as f64;
    let mut speed: f64 = rng.random_range(6.0..10.0);
    let mut target_speed = speed;
    let mut yaw_rate: f64 = 0.0;
    let mut target_yaw_rate: f64 = 0.0;
    let mut segment_left = 0.0;
    let (mut x, mut z, mut yaw) = (0.0_f64, 0.0_f64, 0.0_f64);
    let phase: [f64; 4] = std::array::from_fn(|_| rng.random_range(0.0..std::f64::consts::TAU));
    let mut poses = Vec::with_capacity(frames);
    let mut t = 0.0;
    for _ in 0..frames {
        // Gentle pitch/roll (body motion), a few tenths of a degree.
        let pitch = 0.004 * (0.9 * t + phase[0]).sin() + 0.002 * (2.3 * t + phase[1]).sin();
        let roll = 0.003 * (0.7 * t + phase[2]).sin() + 0.001 * (1.9 * t + phase[3]).sin();
        poses.push(Pose {
            r: Mat3::from_yaw_pitch_roll(yaw, pitch, roll),
            t: Vec3(x, 0.0, z),
        });
        for _ in 0..sub {
            if segment_left <= 0.0 {
                segment_left = rng.random_range(2.0..6.0);
                target_speed = rng.random_range(5.0..13.0);
                target_yaw_rate = if rng.random_bool(0.45) {
                    let radius: f64 = rng.random_range(25.0..80.0);
                    let sign = if rng.random_bool(0.5) { 1.0 } else { -1.0 };
                    sign * target_speed / radius
                } else {
                    0.0
                };
            }
            segment_left -= dt;
            // First-order lags: ~1.5 s for speed, ~0.7 s for steering; bounded acceleration.
            let accel = ((target_speed - speed) / 1.5).clamp(-2.0, 1.5);
            speed += accel * dt;
            yaw_rate += (target_yaw_rate - yaw_rate) * (dt / 0.7);
            yaw += yaw_rate * dt;
            // Camera axes: forward = (sin yaw, 0, cos yaw) in the level world frame.
            x += speed * yaw.sin() * dt;
            z += speed * yaw.cos() * dt;
            t += dt;
        }
    }
    poses
}
