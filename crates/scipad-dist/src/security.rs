//! Who may call scipad's gRPC services: a shared secret checked on every RPC, mutual TLS, or
//! (asked for explicitly, and on a loopback address only) neither.
//!
//! The secret travels as `authorization: Bearer <token>` metadata; servers compare it in
//! constant time (SHA-256 of both sides, then a branch-free comparison of the digests) and
//! answer `Unauthenticated` naming neither the expected nor the given value. With TLS, servers
//! require a client certificate signed by the run's CA and clients verify the server's.
//! Both can be on at once; then both are checked. The token never appears in a log line or a
//! `Debug` print.

use std::fmt;
use std::net::SocketAddr;
use std::path::{Path, PathBuf};
use std::sync::Arc;

use sha2::{Digest, Sha256};
use tonic::metadata::{Ascii, MetadataValue};
use tonic::service::interceptor::InterceptedService;
use tonic::service::Interceptor;
use tonic::transport::{Certificate, Channel, ClientTlsConfig, Endpoint, ServerTlsConfig};
use tonic::{Request, Status};

use crate::error::{DistError, Result};

/// A channel whose every request carries the run's token (when there is one).
pub type AuthChannel = InterceptedService<Channel, AttachToken>;

/// The flags every scipad gRPC service and client takes (flatten into a clap `Args`).
#[derive(clap::Args, Debug, Clone, Default)]
pub struct SecurityArgs {
    /// File holding the run's shared secret: every RPC carries it and every server checks it
    /// (`openssl rand -hex 32 > token && chmod 600 token`). The file must not be readable by
    /// group or others, and not empty.
    #[arg(long, env = "SCIPAD_AUTH_TOKEN_FILE", value_name = "PATH")]
    pub auth_token_file: Option<PathBuf>,
    /// Mutual TLS: this service's certificate (PEM), signed by --tls-ca
    /// (scripts/dev-ca.sh makes a development CA). Needs --tls-key and --tls-ca.
    #[arg(long, env = "SCIPAD_TLS_CERT", value_name = "PEM", requires_all = ["tls_key", "tls_ca"])]
    pub tls_cert: Option<PathBuf>,
    /// Mutual TLS: the private key (PEM) of --tls-cert.
    #[arg(long, env = "SCIPAD_TLS_KEY", value_name = "PEM", requires_all = ["tls_cert", "tls_ca"])]
    pub tls_key: Option<PathBuf>,
    /// Mutual TLS: the CA (PEM) that signs every service's and client's certificate; peers
    /// without one it signed are refused.
    #[arg(long, env = "SCIPAD_TLS_CA", value_name = "PEM", requires_all = ["tls_cert", "tls_key"])]
    pub tls_ca: Option<PathBuf>,
    /// Serve and call in plaintext with no authentication; allowed only when the service
    /// binds a loopback address (127.0.0.1, ::1).
    #[arg(long)]
    pub insecure: bool,
    /// Serve the HTTP status page and /metrics (--metrics) without the token; allowed only on
    /// a loopback address. Without this, a run with a token needs it on every HTTP route but
    /// /healthz (`Authorization: Bearer TOKEN`, or as the password of HTTP Basic).
    #[arg(long)]
    pub metrics_open: bool,
}

/// The run's shared secret. `Debug` prints no part of it.
#[derive(Clone)]
pub struct AuthToken {
    header: MetadataValue<Ascii>,
    digest: [u8; 32],
}

impl fmt::Debug for AuthToken {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str("AuthToken(<redacted>)")
    }
}

fn digest(bytes: &[u8]) -> [u8; 32] {
    Sha256::digest(bytes).into()
}

/// Equal digests, in time independent of where they differ.
fn same_digest(a: &[u8; 32], b: &[u8; 32]) -> bool {
    let diff = a.iter().zip(b).fold(0u8, |acc, (x, y)| acc | (x ^ y));
    std::hint::black_box(diff) == 0
}

impl AuthToken {
    /// A token from its text (surrounding whitespace removed).
    ///
    /// # Errors
    /// Empty, or not printable ASCII (it must fit a gRPC metadata value).
    pub fn new(secret: &str) -> Result<Self> {
        let secret = secret.trim();
        if secret.is_empty() {
            return Err(DistError::Security("the token is empty".into()));
        }
        if !secret.bytes().all(|b| b.is_ascii_graphic()) {
            return Err(DistError::Security(
                "the token must be printable ASCII without spaces (e.g. `openssl rand -hex 32`)"
                    .into(),
            ));
        }
        let header = MetadataValue::try_from(format!("Bearer {secret}"))
            .map_err(|_| DistError::Security("the token is not a valid metadata value".into()))?;
        Ok(AuthToken {
            header,
            digest: digest(secret.as_bytes()),
        })
    }

    /// Reads the token from `path`, which must be readable by its owner only.
    ///
    /// # Errors
    /// The file cannot be read, is readable by group or others, or holds no token; the
    /// message names the file (never its content).
    pub fn from_file(path: &Path) -> Result<Self> {
        let shown = path.display();
        let meta = std::fs::metadata(path)
            .map_err(|e| DistError::Security(format!("cannot read the token file {shown}: {e}")))?;
        #[cfg(unix)]
        {
            use std::os::unix::fs::{MetadataExt, PermissionsExt};
            let mode = meta.permissions().mode();
            if mode & 0o077 != 0 && !shared_by_fs_group(mode, meta.uid(), meta.gid()) {
                return Err(DistError::Security(format!(
                    "the token file {shown} is readable by others (mode {:03o}): `chmod 600 {shown}`",
                    mode & 0o777
                )));
            }
        }
        #[cfg(not(unix))]
        let _ = meta;
        let text = std::fs::read_to_string(path)
            .map_err(|e| DistError::Security(format!("cannot read the token file {shown}: {e}")))?;
        AuthToken::new(&text).map_err(|e| match e {
            DistError::Security(m) => DistError::Security(format!("the token file {shown}: {m}")),
            other => other,
        })
    }

    /// Whether an `authorization` header value carries this token.
    fn accepts(&self, value: &[u8]) -> bool {
        self.accepts_secret(value.strip_prefix(b"Bearer ").unwrap_or(b""))
    }

    /// Whether `given` is this token.
    pub fn accepts_secret(&self, given: &[u8]) -> bool {
        // Digest both sides: the comparison takes the same time whatever the lengths.
        same_digest(&self.digest, &digest(given)) && !given.is_empty()
    }

    /// The HTTP endpoints' access: this token on every route but `/healthz`.
    pub fn http_access(&self) -> scipad_telemetry::HttpAccess {
        let token = self.clone();
        scipad_telemetry::HttpAccess::Token(Arc::new(move |given| token.accepts_secret(given)))
    }
}

/// Kubernetes mounts a Secret owned by root, group the pod's `fsGroup`, mode 0440 whatever
/// `defaultMode` says: accept exactly that (read-only for the group, nothing for others, the
/// file owned by another user and its group one of this process's). A file of this user's
/// own that its group can read is still refused.
#[cfg(unix)]
fn shared_by_fs_group(mode: u32, uid: u32, gid: u32) -> bool {
    // SAFETY: plain system calls; getgroups writes at most `n` entries into the buffer.
    unsafe {
        if mode & 0o077 != 0o040 || uid == libc::geteuid() {
            return false;
        }
        if libc::getegid() == gid {
            return true;
        }
        let n = libc::getgroups(0, std::ptr::null_mut());
        if n <= 0 {
            return false;
        }
        let mut groups = vec![0 as libc::gid_t; n as usize];
        let n = libc::getgroups(n, groups.as_mut_ptr());
        n > 0 && groups[..n as usize].contains(&gid)
    }
}

/// Client side: puts the token on every request.
#[derive(Clone, Debug, Default)]
pub struct AttachToken {
    token: Option<AuthToken>,
}

impl Interceptor for AttachToken {
    fn call(&mut self, mut request: Request<()>) -> std::result::Result<Request<()>, Status> {
        if let Some(t) = &self.token {
            request
                .metadata_mut()
                .insert("authorization", t.header.clone());
        }
        Ok(request)
    }
}

/// Server side: refuses every request without the run's token (passes all when there is no
/// token, i.e. TLS alone or `--insecure`).
#[derive(Clone, Debug, Default)]
pub struct CheckToken {
    token: Option<AuthToken>,
}

impl Interceptor for CheckToken {
    fn call(&mut self, request: Request<()>) -> std::result::Result<Request<()>, Status> {
        let Some(token) = &self.token else {
            return Ok(request);
        };
        match request.metadata().get("authorization") {
            Some(v) if token.accepts(v.as_bytes()) => Ok(request),
            Some(_) => Err(Status::unauthenticated(
                "the request's token is not this run's (check --auth-token-file)",
            )),
            None => Err(Status::unauthenticated(
                "the request carries no token; this run requires one (--auth-token-file)",
            )),
        }
    }
}

/// TLS material, read and checked once.
struct Tls {
    identity: tonic::transport::Identity,
    ca: Certificate,
}

impl fmt::Debug for Tls {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str("Tls(<certificates>)")
    }
}

fn read_pem(path: &Path, what: &str, marker: &[&str]) -> Result<Vec<u8>> {
    let shown = path.display();
    let bytes = std::fs::read(path)
        .map_err(|e| DistError::Security(format!("cannot read the {what} {shown}: {e}")))?;
    let text = String::from_utf8_lossy(&bytes);
    if !marker
        .iter()
        .any(|m| text.contains(&format!("-----BEGIN {m}-----")))
    {
        return Err(DistError::Security(format!(
            "the {what} {shown} is not PEM (no -----BEGIN {}----- block)",
            marker[0]
        )));
    }
    Ok(bytes)
}

/// How a service or client authenticates: built once from [`SecurityArgs`], cloned freely.
#[derive(Clone, Debug, Default)]
pub struct Security {
    token: Option<AuthToken>,
    tls: Option<Arc<Tls>>,
    /// Paths of the TLS files, for error messages.
    tls_files: String,
    insecure: bool,
    metrics_open: bool,
}

impl Security {
    /// Plaintext, no authentication (servers still refuse a non-loopback bind).
    pub fn insecure() -> Self {
        Security {
            insecure: true,
            ..Security::default()
        }
    }

    /// A shared secret on every RPC.
    pub fn with_token(token: AuthToken) -> Self {
        Security {
            token: Some(token),
            ..Security::default()
        }
    }

    /// Reads the token file and the TLS files the flags name.
    ///
    /// # Errors
    /// A file is unreadable, too open (the token) or not PEM; the message names the file.
    pub fn from_args(args: &SecurityArgs) -> Result<Self> {
        let token = args
            .auth_token_file
            .as_deref()
            .map(AuthToken::from_file)
            .transpose()?;
        let (tls, tls_files) = match (&args.tls_cert, &args.tls_key, &args.tls_ca) {
            (Some(cert), Some(key), Some(ca)) => {
                // rustls has both ring and aws-lc-rs here, so it picks no provider by itself
                // (tonic's client asks for ring explicitly, its server does not). The same
                // provider as tonic's client (deprecated in rustls 0.23.48 for lacking
                // post-quantum key exchange; tonic 0.14's tls-ring uses it too).
                #[allow(deprecated)]
                let _ = rustls::crypto::ring::default_provider().install_default();
                let cert_pem = read_pem(cert, "certificate (--tls-cert)", &["CERTIFICATE"])?;
                let key_pem = read_pem(
                    key,
                    "private key (--tls-key)",
                    &["PRIVATE KEY", "RSA PRIVATE KEY", "EC PRIVATE KEY"],
                )?;
                let ca_pem = read_pem(ca, "CA certificate (--tls-ca)", &["CERTIFICATE"])?;
                let files = format!(
                    "--tls-cert {}, --tls-key {}, --tls-ca {}",
                    cert.display(),
                    key.display(),
                    ca.display()
                );
                let tls = Tls {
                    identity: tonic::transport::Identity::from_pem(cert_pem, key_pem),
                    ca: Certificate::from_pem(ca_pem),
                };
                let security = Security {
                    tls: Some(Arc::new(tls)),
                    tls_files: files.clone(),
                    ..Security::default()
                };
                // Parse now, so a bad key or certificate fails at start, naming the files.
                security.server_tls()?;
                security.client_tls(Endpoint::from_static("https://localhost"))?;
                (security.tls, files)
            }
            (None, None, None) => (None, String::new()),
            _ => {
                return Err(DistError::Security(
                    "--tls-cert, --tls-key and --tls-ca go together".into(),
                ))
            }
        };
        Ok(Security {
            token,
            tls,
            tls_files,
            insecure: args.insecure,
            metrics_open: args.metrics_open,
        })
    }

    /// Who may read the HTTP status page and /metrics: the token's holders, or anyone with
    /// `--metrics-open` or without a token (then only a loopback address may be served:
    /// [`scipad_telemetry::HttpAccess::check_bind`]).
    pub fn http_access(&self) -> scipad_telemetry::HttpAccess {
        match &self.token {
            Some(t) if !self.metrics_open => t.http_access(),
            _ => scipad_telemetry::HttpAccess::Open,
        }
    }

    /// Whether calls are authenticated (a token, TLS or both).
    pub fn authenticated(&self) -> bool {
        self.token.is_some() || self.tls.is_some()
    }

    /// Whether connections use TLS.
    pub fn tls(&self) -> bool {
        self.tls.is_some()
    }

    /// Refuses to serve on `addr` without authentication, unless `--insecure` was given and
    /// `addr` is a loopback address. `flag` names the option that set the address.
    ///
    /// # Errors
    /// Neither a token nor TLS, and not (`--insecure` and loopback).
    pub fn check_listen(&self, addr: SocketAddr, flag: &str) -> Result<()> {
        if self.authenticated() {
            return Ok(());
        }
        if !self.insecure {
            return Err(DistError::Security(format!(
                "no authentication for the gRPC service on {addr} ({flag}): give \
                 --auth-token-file PATH (or SCIPAD_AUTH_TOKEN_FILE) or --tls-cert/--tls-key/--tls-ca; \
                 --insecure allows plaintext without authentication on a loopback address only"
            )));
        }
        if !addr.ip().is_loopback() {
            return Err(DistError::Security(format!(
                "--insecure (no authentication) is allowed only on a loopback address, not on \
                 {addr} ({flag}): bind 127.0.0.1, or give --auth-token-file PATH or TLS"
            )));
        }
        Ok(())
    }

    fn server_tls(&self) -> Result<Option<ServerTlsConfig>> {
        Ok(self.tls.as_ref().map(|t| {
            ServerTlsConfig::new()
                .identity(t.identity.clone())
                .client_ca_root(t.ca.clone())
        }))
    }

    fn client_tls(&self, endpoint: Endpoint) -> Result<Endpoint> {
        match &self.tls {
            None => Ok(endpoint),
            Some(t) => endpoint
                .tls_config(
                    ClientTlsConfig::new()
                        .ca_certificate(t.ca.clone())
                        .identity(t.identity.clone()),
                )
                .map_err(|e| DistError::Security(format!("TLS files ({}): {e}", self.tls_files))),
        }
    }

    /// A tonic server builder with scipad's HTTP/2 settings and, with TLS, the server
    /// certificate and the client CA (client certificates required).
    ///
    /// # Errors
    /// The TLS files do not make a valid configuration.
    pub fn server_builder(&self) -> Result<tonic::transport::Server> {
        let builder = crate::ring::server_builder();
        match self.server_tls()? {
            None => Ok(builder),
            Some(cfg) => builder
                .tls_config(cfg)
                .map_err(|e| DistError::Security(format!("TLS files ({}): {e}", self.tls_files))),
        }
    }

    /// Wraps a service so that every RPC is checked for the token.
    pub fn guard<S>(&self, service: S) -> InterceptedService<S, CheckToken> {
        InterceptedService::new(
            service,
            CheckToken {
                token: self.token.clone(),
            },
        )
    }

    /// The interceptor that puts the token on a client's requests.
    pub fn attach(&self) -> AttachToken {
        AttachToken {
            token: self.token.clone(),
        }
    }

    /// The URL of `address` (`host:port`), https with TLS.
    pub fn url(&self, address: &str) -> String {
        if address.starts_with("http://") || address.starts_with("https://") {
            address.to_string()
        } else if self.tls.is_some() {
            format!("https://{address}")
        } else {
            format!("http://{address}")
        }
    }

    /// `endpoint` with the client's TLS settings (its certificate, the CA to verify with).
    ///
    /// # Errors
    /// The TLS files do not make a valid configuration.
    pub fn endpoint(&self, endpoint: Endpoint) -> Result<Endpoint> {
        self.client_tls(endpoint)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn debug_never_shows_the_token() {
        let t = AuthToken::new("s3cr3t-value").unwrap();
        let s = Security::with_token(t.clone());
        assert!(!format!("{t:?} {s:?} {:?}", s.attach()).contains("s3cr3t"));
    }

    #[test]
    fn check_accepts_only_the_token() {
        let s = Security::with_token(AuthToken::new("abc123\n").unwrap());
        let mut check = CheckToken {
            token: s.token.clone(),
        };
        let mut attach = s.attach();
        let good = attach.call(Request::new(())).unwrap();
        assert!(check.call(good).is_ok());
        let none = check.call(Request::new(())).unwrap_err();
        assert_eq!(none.code(), tonic::Code::Unauthenticated);
        for bad in ["Bearer abc124", "Bearer ", "abc123", "Bearer abc1234"] {
            let mut r = Request::new(());
            r.metadata_mut()
                .insert("authorization", bad.parse().unwrap());
            let e = check.call(r).unwrap_err();
            assert_eq!(e.code(), tonic::Code::Unauthenticated);
            assert!(!e.message().contains("abc"), "{}", e.message());
        }
    }

    #[test]
    fn bad_tokens_and_files_are_refused() {
        assert!(AuthToken::new("  \n").is_err());
        assert!(AuthToken::new("has space").is_err());
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("token");
        std::fs::write(&path, "secret\n").unwrap();
        #[cfg(unix)]
        {
            use std::os::unix::fs::PermissionsExt;
            std::fs::set_permissions(&path, std::fs::Permissions::from_mode(0o644)).unwrap();
            let e = AuthToken::from_file(&path).unwrap_err().to_string();
            assert!(
                e.contains(&path.display().to_string()) && e.contains("644"),
                "{e}"
            );
            assert!(!e.contains("secret\n"), "{e}");
            std::fs::set_permissions(&path, std::fs::Permissions::from_mode(0o600)).unwrap();
        }
        assert!(AuthToken::from_file(&path).is_ok());
        std::fs::write(&path, "").unwrap();
        let e = AuthToken::from_file(&path).unwrap_err().to_string();
        assert!(e.contains("empty") && e.contains("token"), "{e}");
    }

    #[test]
    fn insecure_only_on_loopback() {
        let lo: SocketAddr = "127.0.0.1:1".parse().unwrap();
        let any: SocketAddr = "0.0.0.0:1".parse().unwrap();
        assert!(Security::default().check_listen(lo, "--listen").is_err());
        assert!(Security::insecure().check_listen(lo, "--listen").is_ok());
        let e = Security::insecure()
            .check_listen(any, "--listen")
            .unwrap_err()
            .to_string();
        assert!(e.contains("--insecure") && e.contains("0.0.0.0:1"), "{e}");
        let s = Security::with_token(AuthToken::new("t").unwrap());
        assert!(s.check_listen(any, "--listen").is_ok());
    }

    #[test]
    fn malformed_pem_names_the_file() {
        let dir = tempfile::tempdir().unwrap();
        let junk = dir.path().join("cert.pem");
        std::fs::write(&junk, "not a certificate").unwrap();
        let args = SecurityArgs {
            tls_cert: Some(junk.clone()),
            tls_key: Some(junk.clone()),
            tls_ca: Some(junk.clone()),
            ..SecurityArgs::default()
        };
        let e = Security::from_args(&args).unwrap_err().to_string();
        assert!(e.contains(&junk.display().to_string()), "{e}");
    }
}
