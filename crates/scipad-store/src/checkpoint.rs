//! Writing, listing, verifying and reading checkpoints.
//!
//! A checkpoint is committed by its manifest: parts are uploaded first (any order, plain puts
//! or multipart uploads), then `manifest.json` is created with `PutMode::Create` (S3:
//! `If-None-Match: *`), which fails if a manifest is already there. Readers only ever look for
//! manifests, so a writer that dies before [`CheckpointWriter::commit`] leaves parts nobody
//! sees (the next attempt at that step overwrites them, and [`Store::apply_retention`]
//! removes uncommitted folders older than the newest checkpoint), and a second commit of the
//! same step fails with [`StoreError::AlreadyExists`] instead of replacing the first.
//!
//! One writer per (run, step) is assumed (rank 0 of a run). Two concurrent writers of the same
//! step would overwrite each other's parts; the loser's commit fails, and if the parts were
//! interleaved, verification of the winner's manifest catches it.

use std::collections::BTreeMap;

use bytes::Bytes;
use object_store::path::Path as StorePath;
use object_store::{ObjectStore, PutMode, WriteMultipart};
use sha2::{Digest, Sha256};

use crate::error::{Result, StoreError};
use crate::layout::{self, check_name, check_part_name, MANIFEST};
use crate::manifest::MANIFEST_FORMAT;
use crate::manifest::{hex, now_rfc3339, sha256_hex, CheckpointMeta, Manifest, PartInfo};
use crate::store::Store;

/// A committed checkpoint as listed: its manifest has been read and parsed, its parts have
/// not been checked.
#[derive(Debug, Clone, PartialEq)]
pub struct CheckpointInfo {
    pub step: u64,
    /// URL of the checkpoint folder, for messages.
    pub location: String,
    pub manifest: Manifest,
}

/// A checkpoint whose parts were downloaded and verified against the manifest.
#[derive(Debug, Clone)]
pub struct Checkpoint {
    pub info: CheckpointInfo,
    /// Part name → bytes.
    pub parts: BTreeMap<String, Bytes>,
}

impl Checkpoint {
    /// One part's bytes; an error naming the checkpoint if it has no such part.
    pub fn part(&self, name: &str) -> Result<&Bytes> {
        self.parts.get(name).ok_or_else(|| StoreError::Invalid {
            location: self.info.location.clone(),
            message: format!(
                "checkpoint has no part `{name}` (it has: {})",
                self.parts.keys().cloned().collect::<Vec<_>>().join(", ")
            ),
        })
    }
}

/// A checkpoint that [`Store::latest_valid`] passed over, and why.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct SkippedCheckpoint {
    pub step: u64,
    /// URL of the checkpoint folder.
    pub location: String,
    /// The error that disqualified it (names the part for corruption).
    pub reason: String,
}

/// Result of [`Store::latest_valid`].
#[derive(Debug, Clone)]
pub struct LatestValid {
    /// The newest checkpoint whose every part verified, with its bytes; `None` if none did.
    pub checkpoint: Option<Checkpoint>,
    /// Newer checkpoints that failed verification (or had an unreadable manifest), newest
    /// first. Each was also logged with `tracing::warn!`.
    pub skipped: Vec<SkippedCheckpoint>,
}

/// Uploads the parts of one checkpoint; [`commit`](Self::commit) makes it visible. Dropping
/// the writer without committing leaves the checkpoint invisible (the "killed during upload"
/// case).
#[derive(Debug)]
pub struct CheckpointWriter {
    store: Store,
    meta: CheckpointMeta,
    parts: BTreeMap<String, PartInfo>,
    extra: BTreeMap<String, serde_json::Value>,
}

/// Streams one part of a checkpoint. Bytes are buffered up to the store's multipart
/// threshold; beyond it a multipart upload starts and chunks go up as they fill, with at most
/// `upload_concurrency` in flight. [`finish`](Self::finish) records the part's size and SHA-256.
/// Dropping it unfinished records nothing; an S3 multipart upload left open that way is
/// invisible and is reclaimed by the bucket's `AbortIncompleteMultipartUpload` lifecycle rule.
pub struct PartWriter<'a> {
    writer: &'a mut CheckpointWriter,
    name: String,
    key: String,
    hasher: Sha256,
    size: u64,
    buffer: Vec<u8>,
    upload: Option<WriteMultipart>,
}

impl Store {
    /// Starts a checkpoint of `meta.run` at `meta.step`. Fails with
    /// [`StoreError::AlreadyExists`] if that step is already committed.
    pub async fn begin_checkpoint(&self, meta: CheckpointMeta) -> Result<CheckpointWriter> {
        check_name("run name", &meta.run)?;
        let key = layout::manifest_key(&meta.run, meta.step);
        if self.exists(&key).await? {
            return Err(StoreError::AlreadyExists {
                location: self.location(&key),
            });
        }
        Ok(CheckpointWriter {
            store: self.clone(),
            meta,
            parts: BTreeMap::new(),
            extra: BTreeMap::new(),
        })
    }

    /// Writes a whole checkpoint: every part, then the manifest. The convenient form for a
    /// trainer that has each part as bytes.
    pub async fn write_checkpoint<N, B>(
        &self,
        meta: CheckpointMeta,
        parts: impl IntoIterator<Item = (N, B)>,
    ) -> Result<Manifest>
    where
        N: AsRef<str>,
        B: Into<Bytes>,
    {
        let mut w = self.begin_checkpoint(meta).await?;
        for (name, bytes) in parts {
            w.put_part(name.as_ref(), bytes).await?;
        }
        w.commit().await
    }

    /// Every committed checkpoint of `run` (manifest present and parseable), sorted by step.
    /// Parts are not checked (see [`Store::verify_checkpoint`]). A manifest that cannot be
    /// used is left out with a `tracing::warn!` naming it.
    pub async fn list_checkpoints(&self, run: &str) -> Result<Vec<CheckpointInfo>> {
        Ok(self.scan(run).await?.0)
    }

    /// Lists manifests: (usable, unusable).
    async fn scan(&self, run: &str) -> Result<(Vec<CheckpointInfo>, Vec<SkippedCheckpoint>)> {
        check_name("run name", run)?;
        let dir = layout::checkpoints_dir(run);
        let mut steps: Vec<u64> = self
            .list(&dir)
            .await?
            .into_iter()
            .filter_map(|m| {
                let mut parts = m.location.parts();
                // `runs/<run>/checkpoints/<step>/manifest.json`, nothing deeper.
                let rel: Vec<String> = parts
                    .by_ref()
                    .skip(3)
                    .map(|p| p.as_ref().to_string())
                    .collect();
                match rel.as_slice() {
                    [step, file] if file == MANIFEST => layout::parse_step_dir(step),
                    _ => None,
                }
            })
            .collect();
        steps.sort_unstable();
        steps.dedup();
        let mut ok = Vec::new();
        let mut bad = Vec::new();
        for step in steps {
            match self.checkpoint_info(run, step).await {
                Ok(info) => ok.push(info),
                // Deleted between the listing and the read: it no longer exists.
                Err(StoreError::NotFound { .. }) => {}
                Err(e @ StoreError::Invalid { .. }) => {
                    let location = self.location(&layout::checkpoint_dir(run, step));
                    tracing::warn!("ignoring checkpoint {location}: {e}");
                    bad.push(SkippedCheckpoint {
                        step,
                        location,
                        reason: e.to_string(),
                    });
                }
                Err(e) => return Err(e),
            }
        }
        Ok((ok, bad))
    }

    /// Reads and checks the manifest of one checkpoint ([`StoreError::NotFound`] if absent).
    pub async fn checkpoint_info(&self, run: &str, step: u64) -> Result<CheckpointInfo> {
        check_name("run name", run)?;
        let key = layout::manifest_key(run, step);
        let location = self.location(&layout::checkpoint_dir(run, step));
        let Some((bytes, _)) = self.get_opt(&key).await? else {
            return Err(StoreError::NotFound { location });
        };
        let invalid = |message: String| StoreError::Invalid {
            location: self.location(&key),
            message,
        };
        let manifest: Manifest = serde_json::from_slice(&bytes)
            .map_err(|e| invalid(format!("not a valid manifest: {e}")))?;
        if manifest.format_version != MANIFEST_FORMAT {
            return Err(invalid(format!(
                "manifest format {} is not supported (this build reads format {MANIFEST_FORMAT})",
                manifest.format_version
            )));
        }
        if manifest.run != run || manifest.step != step {
            return Err(invalid(format!(
                "manifest says run `{}` step {}, but it is stored as run `{run}` step {step}",
                manifest.run, manifest.step
            )));
        }
        for name in manifest.parts.keys() {
            check_part_name(name).map_err(|e| invalid(e.to_string()))?;
        }
        Ok(CheckpointInfo {
            step,
            location,
            manifest,
        })
    }

    /// Checks every part's size and SHA-256 against the manifest, streaming (nothing is kept
    /// in memory). [`StoreError::Corrupt`] names the first part that does not match.
    pub async fn verify_checkpoint(&self, info: &CheckpointInfo) -> Result<()> {
        use tokio_stream::StreamExt;
        let m = &info.manifest;
        for (name, want) in &m.parts {
            let key = layout::part_key(&m.run, m.step, name);
            let got = match self
                .object_store()
                .get_opts(&StorePath::from(key.as_str()), Default::default())
                .await
            {
                Ok(g) => g,
                Err(object_store::Error::NotFound { .. }) => {
                    return Err(corrupt(info, name, "missing from the store".into()))
                }
                Err(e) => return Err(self.err(&key, e)),
            };
            if got.meta.size != want.size {
                return Err(size_mismatch(info, name, got.meta.size, want.size));
            }
            let mut hasher = Sha256::new();
            let mut size = 0u64;
            let mut stream = got.into_stream();
            while let Some(chunk) = stream.next().await {
                let chunk = chunk.map_err(|e| self.err(&key, e))?;
                size += chunk.len() as u64;
                hasher.update(&chunk);
            }
            check_part(info, name, want, size, &hex(&hasher.finalize()))?;
        }
        Ok(())
    }

    /// Downloads every part of a listed checkpoint and verifies it.
    pub async fn read_verified(&self, info: &CheckpointInfo) -> Result<Checkpoint> {
        let m = &info.manifest;
        let mut parts = BTreeMap::new();
        for (name, want) in &m.parts {
            let key = layout::part_key(&m.run, m.step, name);
            let Some((bytes, _)) = self.get_opt(&key).await.map_err(|e| match e {
                // A part whose length disagrees with its own listing is a damaged object.
                StoreError::Invalid { message, .. } => corrupt(info, name, message),
                e => e,
            })?
            else {
                return Err(corrupt(info, name, "missing from the store".into()));
            };
            check_part(info, name, want, bytes.len() as u64, &sha256_hex(&bytes))?;
            parts.insert(name.clone(), bytes);
        }
        Ok(Checkpoint {
            info: info.clone(),
            parts,
        })
    }

    /// Reads one checkpoint and verifies it ([`StoreError::NotFound`] without a manifest,
    /// [`StoreError::Corrupt`] naming the part that does not match).
    pub async fn read_checkpoint(&self, run: &str, step: u64) -> Result<Checkpoint> {
        let info = self.checkpoint_info(run, step).await?;
        self.read_verified(&info).await
    }

    /// The newest checkpoint of `run` whose every part verifies, with its bytes (what a
    /// resume loads). Newer ones that fail are skipped with a `tracing::warn!` naming them and
    /// returned in [`LatestValid::skipped`]. Request errors (network, permissions) are
    /// returned, not skipped: resuming from an older checkpoint because of a transient error
    /// would silently throw away work.
    pub async fn latest_valid(&self, run: &str) -> Result<LatestValid> {
        let (ok, bad) = self.scan(run).await?;
        let mut skipped: Vec<SkippedCheckpoint> = Vec::new();
        let mut chosen = None;
        for info in ok.iter().rev() {
            match self.read_verified(info).await {
                Ok(c) => {
                    chosen = Some(c);
                    break;
                }
                Err(e @ (StoreError::Corrupt { .. } | StoreError::Invalid { .. })) => {
                    tracing::warn!("skipping checkpoint {}: {e}", info.location);
                    skipped.push(SkippedCheckpoint {
                        step: info.step,
                        location: info.location.clone(),
                        reason: e.to_string(),
                    });
                }
                Err(e) => return Err(e),
            }
        }
        let floor = chosen.as_ref().map_or(0, |c: &Checkpoint| c.info.step);
        skipped.extend(
            bad.into_iter()
                .filter(|b| chosen.is_none() || b.step > floor),
        );
        skipped.sort_by_key(|b| std::cmp::Reverse(b.step));
        Ok(LatestValid {
            checkpoint: chosen,
            skipped,
        })
    }
}

fn corrupt(info: &CheckpointInfo, part: &str, reason: String) -> StoreError {
    StoreError::Corrupt {
        checkpoint: info.location.clone(),
        part: part.to_string(),
        reason,
    }
}

fn size_mismatch(info: &CheckpointInfo, part: &str, got: u64, want: u64) -> StoreError {
    let what = if got < want { " (truncated)" } else { "" };
    corrupt(
        info,
        part,
        format!("stored size is {got} bytes, the manifest says {want}{what}"),
    )
}

fn check_part(
    info: &CheckpointInfo,
    part: &str,
    want: &PartInfo,
    size: u64,
    sha: &str,
) -> Result<()> {
    if size != want.size {
        return Err(size_mismatch(info, part, size, want.size));
    }
    if sha != want.sha256 {
        return Err(corrupt(
            info,
            part,
            format!("SHA-256 is {sha}, the manifest says {}", want.sha256),
        ));
    }
    Ok(())
}

impl CheckpointWriter {
    /// URL of the checkpoint folder being written.
    pub fn location(&self) -> String {
        self.store
            .location(&layout::checkpoint_dir(&self.meta.run, self.meta.step))
    }

    pub fn meta(&self) -> &CheckpointMeta {
        &self.meta
    }

    /// Parts uploaded so far.
    pub fn parts(&self) -> &BTreeMap<String, PartInfo> {
        &self.parts
    }

    /// Records a free-form value in the manifest's `extra` map.
    pub fn set_extra(&mut self, key: impl Into<String>, value: serde_json::Value) {
        self.extra.insert(key.into(), value);
    }

    fn claim(&self, name: &str) -> Result<String> {
        check_part_name(name)?;
        if self.parts.contains_key(name) {
            return Err(StoreError::Usage(format!(
                "part `{name}` of {} was already written",
                self.location()
            )));
        }
        Ok(layout::part_key(&self.meta.run, self.meta.step, name))
    }

    /// Uploads one part from memory: a plain put up to the multipart threshold, a multipart
    /// upload above it.
    pub async fn put_part(&mut self, name: &str, bytes: impl Into<Bytes>) -> Result<PartInfo> {
        let key = self.claim(name)?;
        let bytes: Bytes = bytes.into();
        let info = PartInfo {
            size: bytes.len() as u64,
            sha256: sha256_hex(&bytes),
        };
        let opts = self.store.options().clone();
        if info.size > opts.multipart_threshold {
            let path = StorePath::from(key.as_str());
            let upload = self
                .store
                .object_store()
                .put_multipart_opts(&path, Default::default())
                .await
                .map_err(|e| self.store.err(&key, e))?;
            let mut w = WriteMultipart::new_with_chunk_size(upload, opts.multipart_chunk.max(1));
            let chunk = opts.multipart_chunk.max(1);
            let mut rest = bytes;
            while !rest.is_empty() {
                let take = rest.len().min(chunk);
                w.put(rest.split_to(take));
                if let Err(e) = w.wait_for_capacity(opts.upload_concurrency.max(1)).await {
                    let _ = w.abort().await;
                    return Err(self.store.err(&key, e));
                }
            }
            w.finish().await.map_err(|e| self.store.err(&key, e))?;
        } else {
            self.store.put(&key, bytes, PutMode::Overwrite).await?;
        }
        self.parts.insert(name.to_string(), info.clone());
        Ok(info)
    }

    /// Starts streaming a part (see [`PartWriter`]).
    pub fn part(&mut self, name: &str) -> Result<PartWriter<'_>> {
        let key = self.claim(name)?;
        Ok(PartWriter {
            writer: self,
            name: name.to_string(),
            key,
            hasher: Sha256::new(),
            size: 0,
            buffer: Vec::new(),
            upload: None,
        })
    }

    /// Writes the manifest with conditional create: the checkpoint becomes visible, all at
    /// once. [`StoreError::AlreadyExists`] if a manifest for this step appeared meanwhile.
    pub async fn commit(self) -> Result<Manifest> {
        if self.parts.is_empty() {
            return Err(StoreError::Usage(format!(
                "checkpoint {} has no parts",
                self.location()
            )));
        }
        let m = self.meta;
        let manifest = Manifest {
            format_version: MANIFEST_FORMAT,
            run: m.run,
            step: m.step,
            epoch: m.epoch,
            world_size: m.world_size,
            config_digest: m.config_digest,
            code_version: m.code_version,
            created: now_rfc3339(),
            parts: self.parts,
            extra: self.extra,
        };
        crate::fault::point("upload", manifest.step);
        let json = serde_json::to_vec_pretty(&manifest).expect("manifest serialises");
        let key = layout::manifest_key(&manifest.run, manifest.step);
        self.store.put(&key, json.into(), PutMode::Create).await?;
        tracing::info!(
            "checkpoint {} committed ({} parts, {} bytes)",
            self.store
                .location(&layout::checkpoint_dir(&manifest.run, manifest.step)),
            manifest.parts.len(),
            manifest.total_size()
        );
        Ok(manifest)
    }
}

impl PartWriter<'_> {
    /// Appends bytes to the part.
    pub async fn write(&mut self, buf: &[u8]) -> Result<()> {
        self.hasher.update(buf);
        self.size += buf.len() as u64;
        let opts = self.writer.store.options().clone();
        if self.upload.is_none() {
            self.buffer.extend_from_slice(buf);
            if self.buffer.len() as u64 <= opts.multipart_threshold {
                return Ok(());
            }
            let path = StorePath::from(self.key.as_str());
            let upload = self
                .writer
                .store
                .object_store()
                .put_multipart_opts(&path, Default::default())
                .await
                .map_err(|e| self.writer.store.err(&self.key, e))?;
            let mut w = WriteMultipart::new_with_chunk_size(upload, opts.multipart_chunk.max(1));
            w.put(Bytes::from(std::mem::take(&mut self.buffer)));
            self.upload = Some(w);
        } else if let Some(w) = &mut self.upload {
            w.write(buf);
        }
        let w = self.upload.as_mut().expect("upload started above");
        if let Err(e) = w.wait_for_capacity(opts.upload_concurrency.max(1)).await {
            if let Some(w) = self.upload.take() {
                let _ = w.abort().await;
            }
            return Err(self.writer.store.err(&self.key, e));
        }
        Ok(())
    }

    /// Completes the upload and records the part's size and SHA-256 in the checkpoint.
    pub async fn finish(self) -> Result<PartInfo> {
        let store = self.writer.store.clone();
        match self.upload {
            Some(w) => {
                w.finish().await.map_err(|e| store.err(&self.key, e))?;
            }
            None => {
                store
                    .put(&self.key, Bytes::from(self.buffer), PutMode::Overwrite)
                    .await?;
            }
        }
        let info = PartInfo {
            size: self.size,
            sha256: hex(&self.hasher.finalize()),
        };
        self.writer.parts.insert(self.name, info.clone());
        Ok(info)
    }

    /// Abandons the part (aborting a multipart upload); nothing is recorded.
    pub async fn abort(self) -> Result<()> {
        if let Some(w) = self.upload {
            w.abort()
                .await
                .map_err(|e| self.writer.store.err(&self.key, e))?;
        }
        Ok(())
    }
}
