//! What [`crate::generate`] wrote, printable for the `scipad synth` command.

use std::fmt;
use std::path::PathBuf;
use std::time::Duration;

use crate::output::{FileCounts, Kind};
use crate::Preset;

#[derive(Clone, Debug)]
pub struct SynthSummary {
    pub out: PathBuf,
    pub preset: Preset,
    pub seed: u64,
    pub drives: usize,
    pub frames_per_drive: usize,
    pub width: usize,
    pub height: usize,
    /// Files and bytes per kind.
    pub files: FileCounts,
    /// Velodyne points over all scans.
    pub lidar_points: u64,
    /// `(split name, train, val, test)` line counts.
    pub splits: Vec<(String, usize, usize, usize)>,
    /// Whether the odometry images are hard links to the raw frames (else copies).
    pub odometry_hard_links: bool,
    pub elapsed: Duration,
}

impl SynthSummary {
    pub fn frames(&self) -> usize {
        self.drives * self.frames_per_drive
    }
}

fn human(bytes: u64) -> String {
    let b = bytes as f64;
    if b >= 1e9 {
        format!("{:.2} GB", b / 1e9)
    } else if b >= 1e6 {
        format!("{:.2} MB", b / 1e6)
    } else if b >= 1e3 {
        format!("{:.1} kB", b / 1e3)
    } else {
        format!("{bytes} B")
    }
}

impl fmt::Display for SynthSummary {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        writeln!(f, "synthetic KITTI dataset at {}", self.out.display())?;
        writeln!(
            f,
            "  preset {} ({}x{} px), seed {}",
            self.preset.name(),
            self.width,
            self.height,
            self.seed
        )?;
        writeln!(
            f,
            "  {} drives x {} frames = {} frames",
            self.drives,
            self.frames_per_drive,
            self.frames()
        )?;
        writeln!(f, "  files:")?;
        for kind in Kind::ALL {
            let (n, bytes) = self.files.get(kind);
            let note = if kind == Kind::OdometryImage {
                if self.odometry_hard_links {
                    " (hard links to the raw frames)"
                } else {
                    " (copies of the raw frames)"
                }
            } else {
                ""
            };
            writeln!(
                f,
                "    {:>7}  {:>10}  {}{}",
                n,
                human(bytes),
                kind.label(),
                note
            )?;
        }
        let linked = if self.odometry_hard_links {
            self.files.get(Kind::OdometryImage).1
        } else {
            0
        };
        writeln!(
            f,
            "    total {} ({} on disk, hard links counted once)",
            human(self.files.total_bytes()),
            human(self.files.total_bytes() - linked)
        )?;
        writeln!(
            f,
            "  velodyne points: {} ({:.0} per scan)",
            self.lidar_points,
            self.lidar_points as f64 / self.frames().max(1) as f64
        )?;
        for (name, tr, va, te) in &self.splits {
            writeln!(f, "  split {name}: train {tr}, val {va}, test {te}")?;
        }
        write!(f, "  time {:.2} s", self.elapsed.as_secs_f64())
    }
}
