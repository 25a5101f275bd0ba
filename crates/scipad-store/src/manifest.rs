//! The checkpoint manifest: what a committed checkpoint is made of.

use std::collections::BTreeMap;

use serde::{Deserialize, Serialize};
use sha2::{Digest, Sha256};

/// Version of the manifest format this crate writes and reads. A manifest with another
/// version is refused (with a message naming it) rather than half-understood.
pub const MANIFEST_FORMAT: u32 = 1;

/// Size and SHA-256 of one part as uploaded.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct PartInfo {
    /// Bytes.
    pub size: u64,
    /// Lower-case hex SHA-256 of the bytes.
    pub sha256: String,
}

/// What the writer says about the checkpoint (everything in the manifest except the parts
/// and the creation time).
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct CheckpointMeta {
    /// Run name (a single key component: `[A-Za-z0-9._-]`).
    pub run: String,
    /// Optimiser steps done when the checkpoint was taken.
    pub step: u64,
    /// Epoch the step belongs to (the data cursor's epoch).
    pub epoch: u64,
    /// Number of data-parallel workers that trained it (1 for single-process runs).
    pub world_size: u32,
    /// Digest of the effective training configuration (e.g. SHA-256 of `config.toml`).
    pub config_digest: String,
    /// Version of the code that wrote it (crate version, git revision, ...).
    pub code_version: String,
}

/// `manifest.json` of a checkpoint: written last, with conditional create. Unknown fields
/// are ignored when reading (additions that do not change meaning need no new version).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Manifest {
    /// [`MANIFEST_FORMAT`].
    pub format_version: u32,
    pub run: String,
    pub step: u64,
    pub epoch: u64,
    pub world_size: u32,
    pub config_digest: String,
    pub code_version: String,
    /// Creation time, RFC 3339 UTC (`2026-12-20T13:45:00.123Z`).
    pub created: String,
    /// Every part of the checkpoint by name.
    pub parts: BTreeMap<String, PartInfo>,
    /// Free-form extras the writer wants to record (loss, learning rate, host, ...).
    #[serde(default, skip_serializing_if = "BTreeMap::is_empty")]
    pub extra: BTreeMap<String, serde_json::Value>,
}

impl Manifest {
    /// The metadata part of the manifest.
    pub fn meta(&self) -> CheckpointMeta {
        CheckpointMeta {
            run: self.run.clone(),
            step: self.step,
            epoch: self.epoch,
            world_size: self.world_size,
            config_digest: self.config_digest.clone(),
            code_version: self.code_version.clone(),
        }
    }

    /// Total bytes of all parts.
    pub fn total_size(&self) -> u64 {
        self.parts.values().map(|p| p.size).sum()
    }
}

/// Lower-case hex SHA-256 of `bytes`.
pub fn sha256_hex(bytes: &[u8]) -> String {
    hex(&Sha256::digest(bytes))
}

pub(crate) fn hex(bytes: &[u8]) -> String {
    use std::fmt::Write;
    let mut s = String::with_capacity(bytes.len() * 2);
    for b in bytes {
        let _ = write!(s, "{b:02x}");
    }
    s
}

/// The current time as RFC 3339 UTC with milliseconds.
pub fn now_rfc3339() -> String {
    let d = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .unwrap_or_default();
    rfc3339(d.as_secs() as i64, d.subsec_millis())
}

/// Formats Unix seconds (+ milliseconds) as `YYYY-MM-DDTHH:MM:SS.mmmZ`.
fn rfc3339(secs: i64, millis: u32) -> String {
    let days = secs.div_euclid(86_400);
    let rem = secs.rem_euclid(86_400);
    // Civil date from days since 1970-01-01 (Howard Hinnant's algorithm).
    let z = days + 719_468;
    let era = z.div_euclid(146_097);
    let doe = z.rem_euclid(146_097);
    let yoe = (doe - doe / 1460 + doe / 36_524 - doe / 146_096) / 365;
    let doy = doe - (365 * yoe + yoe / 4 - yoe / 100);
    let mp = (5 * doy + 2) / 153;
    let day = doy - (153 * mp + 2) / 5 + 1;
    let month = if mp < 10 { mp + 3 } else { mp - 9 };
    let year = yoe + era * 400 + i64::from(month <= 2);
    format!(
        "{year:04}-{month:02}-{day:02}T{:02}:{:02}:{:02}.{millis:03}Z",
        rem / 3600,
        rem % 3600 / 60,
        rem % 60
    )
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rfc3339_known_dates() {
        assert_eq!(rfc3339(0, 0), "1970-01-01T00:00:00.000Z");
        assert_eq!(rfc3339(951_782_400, 5), "2000-02-29T00:00:00.005Z");
        assert_eq!(rfc3339(1_798_761_599, 999), "2026-12-31T23:59:59.999Z");
    }

    #[test]
    fn sha256_of_abc() {
        assert_eq!(
            sha256_hex(b"abc"),
            "ba7816bf8f01cfea414140de5dae2223b00361a396177a9cb410ff61f20015ad"
        );
    }
}
