//! Store URLs and opening them: a local folder, S3 (or an S3-compatible server), memory.

use std::collections::HashMap;
use std::path::PathBuf;
use std::sync::{Arc, Mutex, OnceLock};

use object_store::aws::AmazonS3Builder;
use object_store::local::LocalFileSystem;
use object_store::memory::InMemory;
use object_store::path::Path as StorePath;
use object_store::prefix::PrefixStore;
use object_store::ObjectStore;

use crate::error::{Result, StoreError};

/// Default size above which a part is uploaded as a multipart upload (8 MiB).
pub const DEFAULT_MULTIPART_THRESHOLD: u64 = 8 << 20;
/// Default multipart chunk size (8 MiB; S3 requires at least 5 MiB for all but the last).
pub const DEFAULT_MULTIPART_CHUNK: usize = 8 << 20;
/// Default number of multipart chunks in flight at once.
pub const DEFAULT_UPLOAD_CONCURRENCY: usize = 4;

/// Which kind of store a URL names.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum StoreKind {
    /// A local folder (a plain path or `file:///path`); created if absent.
    Local(PathBuf),
    /// `s3://bucket/prefix`.
    S3 { bucket: String },
    /// `memory://name/prefix`: the process-wide in-memory store `name` (see [`memory_store`]).
    Memory { name: String },
}

/// A parsed store URL: the kind of store and a `/`-separated key prefix inside it.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct StoreUrl {
    kind: StoreKind,
    /// Key prefix without leading or trailing `/` (always empty for local folders: the
    /// folder itself is the root).
    prefix: String,
    /// The URL as displayed in messages, without a trailing `/`.
    display: String,
}

impl StoreUrl {
    /// Parses a plain path, `file:///abs/path`, `s3://bucket[/prefix]` or
    /// `memory://name[/prefix]`.
    pub fn parse(url: &str) -> Result<Self> {
        let fail = |message: String| StoreError::Open {
            url: url.to_string(),
            message,
        };
        if url.trim().is_empty() {
            return Err(fail("empty store URL".into()));
        }
        let Some((scheme, _)) = url.split_once("://") else {
            let path = PathBuf::from(url);
            return Ok(StoreUrl {
                display: path.display().to_string(),
                kind: StoreKind::Local(path),
                prefix: String::new(),
            });
        };
        let parsed = url::Url::parse(url).map_err(|e| fail(e.to_string()))?;
        let host = parsed.host_str().unwrap_or("").to_string();
        let prefix = parsed.path().trim_matches('/').to_string();
        let display = url.trim_end_matches('/').to_string();
        let kind = match scheme {
            "file" => {
                let path = parsed
                    .to_file_path()
                    .map_err(|_| fail("not a local file URL (expected file:///abs/path)".into()))?;
                return Ok(StoreUrl {
                    kind: StoreKind::Local(path),
                    prefix: String::new(),
                    display,
                });
            }
            "s3" if host.is_empty() => return Err(fail("expected s3://BUCKET/prefix".into())),
            "s3" => StoreKind::S3 { bucket: host },
            "memory" if host.is_empty() => {
                return Err(fail("expected memory://NAME/prefix".into()))
            }
            "memory" => StoreKind::Memory { name: host },
            other => {
                return Err(fail(format!(
                    "unsupported scheme `{other}` (use a path, file://, s3:// or memory://)"
                )))
            }
        };
        // Checked on the text: `url::Url` silently resolves `..` away.
        let after_scheme = &url[scheme.len() + 3..];
        if after_scheme
            .split(['/', '?', '#'])
            .any(|p| p == "." || p == "..")
        {
            return Err(fail("prefix must not contain `.` or `..`".into()));
        }
        Ok(StoreUrl {
            kind,
            prefix,
            display,
        })
    }

    pub fn kind(&self) -> &StoreKind {
        &self.kind
    }

    /// The key prefix inside the store (`""` for none).
    pub fn prefix(&self) -> &str {
        &self.prefix
    }

    /// `url/key`, for messages.
    pub fn join(&self, key: &str) -> String {
        if key.is_empty() {
            self.display.clone()
        } else {
            format!("{}/{}", self.display, key.trim_start_matches('/'))
        }
    }
}

impl std::fmt::Display for StoreUrl {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(&self.display)
    }
}

/// Connection settings and upload tuning. For S3, every `None` falls back to the usual
/// environment variables (`AWS_ENDPOINT_URL`, `AWS_REGION`, `AWS_ACCESS_KEY_ID`,
/// `AWS_SECRET_ACCESS_KEY`, `AWS_SESSION_TOKEN`, `AWS_ALLOW_HTTP`, ... as read by
/// `AmazonS3Builder::from_env`); explicit values win over the environment. `Debug` shows
/// whether the secret key and session token are set, never their values.
#[derive(Clone)]
pub struct StoreOptions {
    /// S3 endpoint, e.g. `http://127.0.0.1:8333` for SeaweedFS or MinIO. When set,
    /// requests are path-style (`endpoint/bucket/key`), which S3-compatible servers expect.
    pub endpoint: Option<String>,
    pub region: Option<String>,
    pub access_key_id: Option<String>,
    pub secret_access_key: Option<String>,
    pub session_token: Option<String>,
    /// Allow `http://` endpoints (off by default in object_store).
    pub allow_http: Option<bool>,
    /// Send unsigned requests (public buckets; also used by the tests to check that a
    /// server refuses anonymous access).
    pub anonymous: bool,
    /// Parts larger than this many bytes go up as multipart uploads.
    pub multipart_threshold: u64,
    /// Size of each multipart chunk.
    pub multipart_chunk: usize,
    /// Multipart chunks uploaded concurrently.
    pub upload_concurrency: usize,
}

impl std::fmt::Debug for StoreOptions {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let hidden = |v: &Option<String>| v.as_ref().map(|_| "<redacted>");
        f.debug_struct("StoreOptions")
            .field("endpoint", &self.endpoint)
            .field("region", &self.region)
            .field("access_key_id", &self.access_key_id)
            .field("secret_access_key", &hidden(&self.secret_access_key))
            .field("session_token", &hidden(&self.session_token))
            .field("allow_http", &self.allow_http)
            .field("anonymous", &self.anonymous)
            .field("multipart_threshold", &self.multipart_threshold)
            .field("multipart_chunk", &self.multipart_chunk)
            .field("upload_concurrency", &self.upload_concurrency)
            .finish()
    }
}

impl Default for StoreOptions {
    fn default() -> Self {
        StoreOptions {
            endpoint: None,
            region: None,
            access_key_id: None,
            secret_access_key: None,
            session_token: None,
            allow_http: None,
            anonymous: false,
            multipart_threshold: DEFAULT_MULTIPART_THRESHOLD,
            multipart_chunk: DEFAULT_MULTIPART_CHUNK,
            upload_concurrency: DEFAULT_UPLOAD_CONCURRENCY,
        }
    }
}

fn memory_registry() -> &'static Mutex<HashMap<String, Arc<InMemory>>> {
    static REGISTRY: OnceLock<Mutex<HashMap<String, Arc<InMemory>>>> = OnceLock::new();
    REGISTRY.get_or_init(|| Mutex::new(HashMap::new()))
}

/// The process-wide in-memory store called `name` (created empty on first use), which
/// `memory://name/...` URLs open. Independent of scipad-data's registry.
pub fn memory_store(name: &str) -> Arc<InMemory> {
    let mut map = memory_registry().lock().unwrap_or_else(|p| p.into_inner());
    map.entry(name.to_string())
        .or_insert_with(|| Arc::new(InMemory::new()))
        .clone()
}

/// Opens the store a URL names and returns it with the key prefix the URL gives inside it
/// (the low-level form; [`open_store`] wraps both into a [`Store`](crate::Store)).
/// A local folder is created if absent, and its store is rooted at the folder (empty prefix).
pub fn open_object_store(
    url: &StoreUrl,
    options: &StoreOptions,
) -> Result<(Arc<dyn ObjectStore>, StorePath)> {
    let fail = |message: String| StoreError::Open {
        url: url.to_string(),
        message,
    };
    let prefix = StorePath::from(url.prefix());
    match url.kind() {
        StoreKind::Local(path) => {
            std::fs::create_dir_all(path)
                .map_err(|e| fail(format!("cannot create folder {}: {e}", path.display())))?;
            let fs = LocalFileSystem::new_with_prefix(path)
                .map_err(|e| fail(e.to_string()))?
                // Deleting a checkpoint's last object removes its (then empty) folders.
                .with_automatic_cleanup(true);
            Ok((Arc::new(fs), prefix))
        }
        StoreKind::Memory { name } => Ok((memory_store(name), prefix)),
        StoreKind::S3 { bucket } => {
            let mut b = AmazonS3Builder::from_env().with_bucket_name(bucket);
            if let Some(endpoint) = &options.endpoint {
                b = b
                    .with_endpoint(endpoint)
                    .with_virtual_hosted_style_request(false);
            }
            if let Some(region) = &options.region {
                b = b.with_region(region);
            }
            if let Some(key) = &options.access_key_id {
                b = b.with_access_key_id(key);
            }
            if let Some(secret) = &options.secret_access_key {
                b = b.with_secret_access_key(secret);
            }
            if let Some(token) = &options.session_token {
                b = b.with_token(token);
            }
            if let Some(allow) = options.allow_http {
                b = b.with_allow_http(allow);
            }
            if options.anonymous {
                b = b.with_skip_signature(true);
            }
            let s3 = b.build().map_err(|e| fail(e.to_string()))?;
            Ok((Arc::new(s3), prefix))
        }
    }
}

/// Opens `url` (see [`StoreUrl::parse`]) as a [`Store`](crate::Store) rooted at its prefix.
pub fn open_store(url: &str, options: &StoreOptions) -> Result<crate::Store> {
    let url = StoreUrl::parse(url)?;
    let (store, prefix) = open_object_store(&url, options)?;
    let rooted: Arc<dyn ObjectStore> = if prefix.as_ref().is_empty() {
        store
    } else {
        Arc::new(PrefixStore::new(store, prefix))
    };
    Ok(crate::Store::from_parts(rooted, url, options.clone()))
}

/// An opened store: an object store rooted at the URL's prefix, plus the URL (for messages)
/// and the upload options. Cheap to clone (the object store is shared).
///
/// Checkpoint operations are in [`crate::checkpoint`], retention in [`crate::retention`],
/// evaluation results in [`crate::eval`]; all are methods of this type.
#[derive(Clone)]
pub struct Store {
    inner: Arc<dyn ObjectStore>,
    url: Arc<StoreUrl>,
    options: Arc<StoreOptions>,
    /// Set once the store answered `PutMode::Update` with "not implemented" (local folders).
    pub(crate) no_conditional_update: Arc<std::sync::atomic::AtomicBool>,
}

impl std::fmt::Debug for Store {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Store")
            .field("url", &self.url.display)
            .finish()
    }
}

impl Store {
    /// Wraps an already-opened object store whose root is `url`'s root.
    pub fn from_parts(inner: Arc<dyn ObjectStore>, url: StoreUrl, options: StoreOptions) -> Self {
        Store {
            inner,
            url: Arc::new(url),
            options: Arc::new(options),
            no_conditional_update: Default::default(),
        }
    }

    /// The object store, rooted at the URL's prefix (keys as in [`crate::layout`]).
    pub fn object_store(&self) -> &Arc<dyn ObjectStore> {
        &self.inner
    }

    pub fn url(&self) -> &StoreUrl {
        &self.url
    }

    pub fn options(&self) -> &StoreOptions {
        &self.options
    }

    /// The full URL of `key`, for messages.
    pub fn location(&self, key: &str) -> String {
        self.url.join(key)
    }

    pub(crate) fn err(&self, key: &str, e: object_store::Error) -> StoreError {
        StoreError::request(self.location(key), e)
    }

    /// All bytes of `key` and its version, or `None` if it does not exist.
    pub(crate) async fn get_opt(
        &self,
        key: &str,
    ) -> Result<Option<(bytes::Bytes, object_store::UpdateVersion)>> {
        let got = match self
            .inner
            .get_opts(&StorePath::from(key), object_store::GetOptions::default())
            .await
        {
            Ok(g) => g,
            Err(object_store::Error::NotFound { .. }) => return Ok(None),
            Err(e) => return Err(self.err(key, e)),
        };
        let version = object_store::UpdateVersion {
            e_tag: got.meta.e_tag.clone(),
            version: got.meta.version.clone(),
        };
        let size = got.meta.size;
        let bytes = got.bytes().await.map_err(|e| self.err(key, e))?;
        if bytes.len() as u64 != size {
            return Err(StoreError::Invalid {
                location: self.location(key),
                message: format!("read {} bytes, object size is {size}", bytes.len()),
            });
        }
        Ok(Some((bytes, version)))
    }

    /// Whether `key` exists.
    pub(crate) async fn exists(&self, key: &str) -> Result<bool> {
        let head = object_store::GetOptions::new().with_head(true);
        match self.inner.get_opts(&StorePath::from(key), head).await {
            Ok(_) => Ok(true),
            Err(object_store::Error::NotFound { .. }) => Ok(false),
            Err(e) => Err(self.err(key, e)),
        }
    }

    pub(crate) async fn put(
        &self,
        key: &str,
        bytes: bytes::Bytes,
        mode: object_store::PutMode,
    ) -> Result<object_store::PutResult> {
        let opts = object_store::PutOptions {
            mode,
            ..Default::default()
        };
        self.inner
            .put_opts(&StorePath::from(key), bytes.into(), opts)
            .await
            .map_err(|e| self.err(key, e))
    }

    /// Deletes `key`; a missing object is not an error.
    pub(crate) async fn delete(&self, key: &str) -> Result<()> {
        use tokio_stream::StreamExt;
        let path = StorePath::from(key);
        let mut stream = self
            .inner
            .delete_stream(Box::pin(tokio_stream::once(Ok(path))));
        while let Some(r) = stream.next().await {
            match r {
                Ok(_) | Err(object_store::Error::NotFound { .. }) => {}
                Err(e) => return Err(self.err(key, e)),
            }
        }
        Ok(())
    }

    /// Every object under the folder `dir` (recursively).
    pub(crate) async fn list(&self, dir: &str) -> Result<Vec<object_store::ObjectMeta>> {
        use tokio_stream::StreamExt;
        let prefix = StorePath::from(dir);
        let mut stream = self.inner.list(Some(&prefix));
        let mut out = Vec::new();
        while let Some(r) = stream.next().await {
            match r {
                Ok(m) => out.push(m),
                Err(object_store::Error::NotFound { .. }) => {}
                Err(e) => return Err(self.err(dir, e)),
            }
        }
        Ok(out)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn debug_redacts_the_secret_key_and_session_token() {
        let o = StoreOptions {
            access_key_id: Some("AKIDEXAMPLE".into()),
            secret_access_key: Some("wJalrXUtnFEMI-secret".into()),
            session_token: Some("FwoGZX-session".into()),
            ..StoreOptions::default()
        };
        let shown = format!("{o:?} {o:#?}");
        assert!(
            !shown.contains("wJalrXUtnFEMI") && !shown.contains("FwoGZX"),
            "{shown}"
        );
        assert!(
            shown.contains("<redacted>") && shown.contains("AKIDEXAMPLE"),
            "{shown}"
        );
        let none = format!("{:?}", StoreOptions::default());
        assert!(none.contains("secret_access_key: None"), "{none}");
    }
}
