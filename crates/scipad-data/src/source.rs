//! Where a dataset's bytes come from: a local folder, or object storage with a local cache.
//!
//! A [`Source`] maps *keys* (`/`-separated paths relative to the dataset root, e.g.
//! `2011_09_26/calib_cam_to_cam.txt`) to bytes. Datasets only ever talk to a `Source`, so the
//! same KITTI reader works on a disk and on S3, and worker pods on a cluster do not each need
//! a 180 GB copy.
//!
//! Locations accepted by [`open_source`]:
//! - a plain path or `file:///path`: [`LocalSource`];
//! - `s3://bucket/prefix`: S3 through object_store, configured from the usual AWS variables
//!   (`AWS_ENDPOINT`, `AWS_REGION`, `AWS_ACCESS_KEY_ID`, `AWS_SECRET_ACCESS_KEY`,
//!   `AWS_ALLOW_HTTP`, ... as read by `AmazonS3Builder::from_env`);
//! - `memory://name/prefix`: a process-wide in-memory store registered under `name`
//!   (see [`memory_store`]), for tests.
//!
//! Object stores are read through an optional on-disk cache: the first read of a key
//! downloads it, checks that the byte count equals the object's size, writes it to a
//! temporary file in the cache folder and renames it into place (atomic on one file system,
//! so concurrent readers and killed processes never leave a half-written file under the
//! final name). Later reads of the key are served from the cache without touching the store.
//! The cache is never invalidated: it assumes dataset objects are immutable.
//!
//! The API is synchronous (datasets are read from rayon worker threads); object-store calls
//! run on a small internal tokio runtime and the caller waits on a channel, which also works
//! when the caller is itself inside another tokio runtime (it blocks that thread).

use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex, OnceLock};

use object_store::memory::InMemory;
use object_store::path::Path as StorePath;
use object_store::ObjectStore;

use crate::error::{DataError, Result};

/// The names in one folder of a source, each sorted.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct Listing {
    /// File names (last path component only).
    pub files: Vec<String>,
    /// Sub-folder names (last path component only).
    pub dirs: Vec<String>,
}

/// Read access to a dataset's files by key (see the module doc).
pub trait Source: Send + Sync {
    /// All bytes of one file.
    fn read(&self, key: &str) -> Result<Vec<u8>>;
    /// The files and sub-folders directly inside folder `dir` (`""` = the root). A folder
    /// that does not exist lists as empty.
    fn list_dir(&self, dir: &str) -> Result<Listing>;
    /// Where `key` lives, for messages: a full local path or URL.
    fn location(&self, key: &str) -> String;
    /// One-line summary for logs.
    fn describe(&self) -> String;
}

/// Rejects keys that could escape the root (`..`, absolute paths) or are empty.
fn check_key(key: &str) -> Result<()> {
    if key.starts_with('/') || key.split('/').any(|p| p == ".." || p == ".") {
        return Err(DataError::Invalid(format!(
            "key `{key}` must be a relative path without `.` or `..`"
        )));
    }
    Ok(())
}

/// Joins a folder key and a name.
pub fn join_key(dir: &str, name: &str) -> String {
    if dir.is_empty() {
        name.to_string()
    } else {
        format!("{}/{}", dir.trim_end_matches('/'), name)
    }
}

/// A dataset in a local folder.
#[derive(Debug, Clone)]
pub struct LocalSource {
    root: PathBuf,
}

impl LocalSource {
    pub fn new(root: impl Into<PathBuf>) -> Self {
        LocalSource { root: root.into() }
    }

    pub fn root(&self) -> &Path {
        &self.root
    }

    fn path(&self, key: &str) -> PathBuf {
        if key.is_empty() {
            self.root.clone()
        } else {
            self.root.join(key)
        }
    }
}

impl Source for LocalSource {
    fn read(&self, key: &str) -> Result<Vec<u8>> {
        check_key(key)?;
        let path = self.path(key);
        std::fs::read(&path).map_err(|e| DataError::io(path, e))
    }

    fn list_dir(&self, dir: &str) -> Result<Listing> {
        check_key(dir)?;
        let path = self.path(dir);
        let entries = match std::fs::read_dir(&path) {
            Ok(e) => e,
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(Listing::default()),
            Err(e) => return Err(DataError::io(path, e)),
        };
        let mut out = Listing::default();
        for entry in entries {
            let entry = entry.map_err(|e| DataError::io(&path, e))?;
            let Some(name) = entry.file_name().to_str().map(str::to_string) else {
                continue; // not UTF-8: cannot be a key
            };
            // Follow symbolic links: users often link KITTI folders into place.
            match std::fs::metadata(entry.path()) {
                Ok(m) if m.is_dir() => out.dirs.push(name),
                Ok(m) if m.is_file() => out.files.push(name),
                _ => {}
            }
        }
        out.files.sort();
        out.dirs.sort();
        Ok(out)
    }

    fn location(&self, key: &str) -> String {
        self.path(key).display().to_string()
    }

    fn describe(&self) -> String {
        format!("local folder {}", self.root.display())
    }
}

/// Cache counters of an [`ObjectSource`].
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct CacheStats {
    /// Reads served from the on-disk cache.
    pub hits: u64,
    /// Reads that went to the object store.
    pub downloads: u64,
}

/// A dataset under a prefix of an object store, optionally cached on local disk.
pub struct ObjectSource {
    store: Arc<dyn ObjectStore>,
    /// URL of the root, e.g. `s3://bucket/kitti`, for messages.
    url: String,
    prefix: Vec<String>,
    /// `cache_dir/<host>/<prefix>`: where keys are cached, if caching.
    cache: Option<PathBuf>,
    /// Always `Some` until drop (taken there to shut down without blocking).
    runtime: Option<tokio::runtime::Runtime>,
    hits: AtomicU64,
    downloads: AtomicU64,
    tmp_counter: AtomicU64,
}

impl ObjectSource {
    /// A source over `store` under `prefix` (`/`-separated, may be empty). `url` names the
    /// root in messages; `cache_dir` (if any) holds the local copies, under a sub-folder
    /// named after the URL's host and prefix so several stores can share one cache folder.
    pub fn new(
        store: Arc<dyn ObjectStore>,
        url: &str,
        prefix: &str,
        cache_dir: Option<&Path>,
    ) -> Result<Self> {
        let runtime = tokio::runtime::Builder::new_multi_thread()
            .worker_threads(2)
            .thread_name("scipad-object-store")
            .enable_all()
            .build()
            .map_err(|e| DataError::Store {
                location: url.to_string(),
                message: format!("cannot start tokio runtime: {e}"),
            })?;
        let prefix: Vec<String> = prefix
            .split('/')
            .filter(|p| !p.is_empty())
            .map(str::to_string)
            .collect();
        let cache = cache_dir.map(|d| {
            let host = url::Url::parse(url)
                .ok()
                .and_then(|u| u.host_str().map(str::to_string))
                .unwrap_or_default();
            let mut p = d.join(if host.is_empty() {
                "_".to_string()
            } else {
                host
            });
            for part in &prefix {
                p.push(part);
            }
            p
        });
        Ok(ObjectSource {
            store,
            url: url.trim_end_matches('/').to_string(),
            prefix,
            cache,
            runtime: Some(runtime),
            hits: AtomicU64::new(0),
            downloads: AtomicU64::new(0),
            tmp_counter: AtomicU64::new(0),
        })
    }

    /// Reads served from the cache and downloads so far.
    pub fn cache_stats(&self) -> CacheStats {
        CacheStats {
            hits: self.hits.load(Ordering::Relaxed),
            downloads: self.downloads.load(Ordering::Relaxed),
        }
    }

    fn store_path(&self, key: &str) -> StorePath {
        StorePath::from_iter(
            self.prefix
                .iter()
                .map(String::as_str)
                .chain(key.split('/').filter(|p| !p.is_empty())),
        )
    }

    /// Runs `fut` on the internal runtime and waits for it.
    fn block<T: Send + 'static>(
        &self,
        fut: impl std::future::Future<Output = T> + Send + 'static,
    ) -> Result<T> {
        let (tx, rx) = std::sync::mpsc::sync_channel(1);
        let Some(runtime) = &self.runtime else {
            return Err(DataError::Store {
                location: self.url.clone(),
                message: "object source is shut down".into(),
            });
        };
        runtime.spawn(async move {
            let _ = tx.send(fut.await);
        });
        rx.recv().map_err(|_| DataError::Store {
            location: self.url.clone(),
            message: "object-store task was cancelled".into(),
        })
    }

    fn store_err(&self, key: &str, e: impl std::fmt::Display) -> DataError {
        DataError::Store {
            location: self.location(key),
            message: e.to_string(),
        }
    }

    /// Downloads `key`, checking the byte count against the object's size.
    fn download(&self, key: &str) -> Result<Vec<u8>> {
        let store = self.store.clone();
        let path = self.store_path(key);
        let result = self.block(async move {
            // `get_opts` (async_trait, boxed + Send) rather than `ObjectStoreExt::get`, whose
            // future is not declared Send.
            let got = store
                .get_opts(&path, object_store::GetOptions::default())
                .await?;
            let size = got.meta.size;
            let bytes = got.bytes().await?;
            Ok::<_, object_store::Error>((size, bytes))
        })?;
        let (size, bytes) = result.map_err(|e| self.store_err(key, e))?;
        if bytes.len() as u64 != size {
            return Err(self.store_err(
                key,
                format!("downloaded {} bytes, object size is {size}", bytes.len()),
            ));
        }
        self.downloads.fetch_add(1, Ordering::Relaxed);
        Ok(bytes.to_vec())
    }
}

impl Source for ObjectSource {
    fn read(&self, key: &str) -> Result<Vec<u8>> {
        check_key(key)?;
        let Some(cache) = &self.cache else {
            return self.download(key);
        };
        let cached = cache.join(key);
        match std::fs::read(&cached) {
            Ok(bytes) => {
                self.hits.fetch_add(1, Ordering::Relaxed);
                return Ok(bytes);
            }
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => {}
            Err(e) => return Err(DataError::io(cached, e)),
        }
        let bytes = self.download(key)?;
        let dir = cached.parent().unwrap_or(cache);
        std::fs::create_dir_all(dir).map_err(|e| DataError::io(dir, e))?;
        let tmp = dir.join(format!(
            ".{}.{}.{}.part",
            cached
                .file_name()
                .and_then(|n| n.to_str())
                .unwrap_or("object"),
            std::process::id(),
            self.tmp_counter.fetch_add(1, Ordering::Relaxed)
        ));
        std::fs::write(&tmp, &bytes).map_err(|e| DataError::io(&tmp, e))?;
        std::fs::rename(&tmp, &cached).map_err(|e| {
            let _ = std::fs::remove_file(&tmp);
            DataError::io(&cached, e)
        })?;
        Ok(bytes)
    }

    fn list_dir(&self, dir: &str) -> Result<Listing> {
        check_key(dir)?;
        let store = self.store.clone();
        let path = self.store_path(dir);
        let listed = self.block(async move { store.list_with_delimiter(Some(&path)).await })?;
        let listed = listed.map_err(|e| self.store_err(dir, e))?;
        let name = |p: &StorePath| p.filename().map(str::to_string);
        let mut out = Listing {
            files: listed
                .objects
                .iter()
                .filter_map(|m| name(&m.location))
                .collect(),
            dirs: listed.common_prefixes.iter().filter_map(name).collect(),
        };
        out.files.sort();
        out.dirs.sort();
        Ok(out)
    }

    fn location(&self, key: &str) -> String {
        join_key(&self.url, key)
    }

    fn describe(&self) -> String {
        match &self.cache {
            Some(c) => format!("object store {} (cached in {})", self.url, c.display()),
            None => format!("object store {} (no cache)", self.url),
        }
    }
}

impl Drop for ObjectSource {
    /// Dropping a tokio runtime inside an async context panics; shutting it down in the
    /// background does not.
    fn drop(&mut self) {
        if let Some(rt) = self.runtime.take() {
            rt.shutdown_background();
        }
    }
}

fn memory_registry() -> &'static Mutex<HashMap<String, Arc<InMemory>>> {
    static REGISTRY: OnceLock<Mutex<HashMap<String, Arc<InMemory>>>> = OnceLock::new();
    REGISTRY.get_or_init(|| Mutex::new(HashMap::new()))
}

/// The process-wide in-memory store called `name` (created empty on first use), which
/// `memory://name/...` locations read. Tests put objects into it.
pub fn memory_store(name: &str) -> Arc<InMemory> {
    let mut map = memory_registry().lock().unwrap_or_else(|p| p.into_inner());
    map.entry(name.to_string())
        .or_insert_with(|| Arc::new(InMemory::new()))
        .clone()
}

/// Opens a location (see the module doc). `cache_dir` applies to object stores only.
pub fn open_source(location: &str, cache_dir: Option<&Path>) -> Result<Arc<dyn Source>> {
    let Some((scheme, _)) = location.split_once("://") else {
        return Ok(Arc::new(LocalSource::new(location)));
    };
    let url =
        url::Url::parse(location).map_err(|e| DataError::Invalid(format!("`{location}`: {e}")))?;
    let host = url.host_str().unwrap_or("").to_string();
    let prefix = url.path().trim_matches('/').to_string();
    match scheme {
        "file" => {
            let path = url
                .to_file_path()
                .map_err(|_| DataError::Invalid(format!("`{location}` is not a local file URL")))?;
            Ok(Arc::new(LocalSource::new(path)))
        }
        "memory" => {
            if host.is_empty() {
                return Err(DataError::Invalid(format!(
                    "`{location}`: expected memory://NAME/prefix"
                )));
            }
            let store: Arc<dyn ObjectStore> = memory_store(&host);
            Ok(Arc::new(ObjectSource::new(
                store, location, &prefix, cache_dir,
            )?))
        }
        "s3" => {
            if host.is_empty() {
                return Err(DataError::Invalid(format!(
                    "`{location}`: expected s3://BUCKET/prefix"
                )));
            }
            let s3 = object_store::aws::AmazonS3Builder::from_env()
                .with_bucket_name(&host)
                .build()
                .map_err(|e| DataError::Store {
                    location: location.to_string(),
                    message: e.to_string(),
                })?;
            Ok(Arc::new(ObjectSource::new(
                Arc::new(s3),
                location,
                &prefix,
                cache_dir,
            )?))
        }
        other => Err(DataError::Invalid(format!(
            "`{location}`: unsupported scheme `{other}` (use a path, file://, s3:// or memory://)"
        ))),
    }
}
