//! Split files in the real formats: KITTI Raw lines `<date>/<drive>_sync 0000000005 l` and
//! KITTI Odometry lines `3 42 l` (`l` = image_02 / image_2, `r` = image_03 / image_3).
//!
//! Policy: with two or more drives the last drive is the test set (every frame, side `l`,
//! like the Eigen test split); with one drive its last fifth is. Train and val take, from
//! the other frames, only those whose neighbours -1 and +1 exist in the same part (so a
//! snippet never reaches into the test frames); every tenth of them (index % 10 == 5) is
//! val. Their side (`l`/`r`) is drawn from the seed, as eigen_zhou mixes both sides.

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use crate::output::{drive_name, DATE};

/// One split entry.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Entry {
    pub drive: usize,
    pub frame: usize,
    pub right: bool,
}

#[derive(Clone, Debug, Default, PartialEq, Eq)]
pub struct Splits {
    pub train: Vec<Entry>,
    pub val: Vec<Entry>,
    pub test: Vec<Entry>,
}

pub fn make_splits(seed: u64, drives: usize, frames: usize) -> Splits {
    let mut rng = ChaCha8Rng::seed_from_u64(seed ^ 0x5350_4c49_54);
    let mut sp = Splits::default();
    let single_test_start = if drives == 1 {
        frames - (frames / 5).max(1).min(frames)
    } else {
        frames
    };
    for d in 0..drives {
        let is_test_drive = drives >= 2 && d == drives - 1;
        let test_start = if is_test_drive { 0 } else { single_test_start };
        for f in 0..frames {
            let right = rng.random_bool(0.5);
            if f >= test_start {
                sp.test.push(Entry {
                    drive: d,
                    frame: f,
                    right: false,
                });
            } else if f >= 1 && f + 1 < test_start {
                let e = Entry {
                    drive: d,
                    frame: f,
                    right,
                };
                if f % 10 == 5 {
                    sp.val.push(e);
                } else {
                    sp.train.push(e);
                }
            }
        }
    }
    sp
}

fn side(e: &Entry) -> char {
    if e.right {
        'r'
    } else {
        'l'
    }
}

/// Lines of a KITTI Raw split file.
pub fn raw_lines(entries: &[Entry]) -> String {
    entries
        .iter()
        .map(|e| {
            format!(
                "{DATE}/{} {:010} {}\n",
                drive_name(e.drive),
                e.frame,
                side(e)
            )
        })
        .collect()
}

/// Lines of a KITTI Odometry split file (sequence number = drive index).
pub fn odometry_lines(entries: &[Entry]) -> String {
    entries
        .iter()
        .map(|e| format!("{} {} {}\n", e.drive, e.frame, side(e)))
        .collect()
}
