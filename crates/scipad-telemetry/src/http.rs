//! The small HTTP server behind `--metrics ADDR`: `GET /metrics` (the Prometheus text
//! format) and `GET /healthz`; the coordinator adds its status page to the same router.
//!
//! axum over the hyper that tonic already uses. Async services bind and serve on their own
//! runtime ([`bind`], [`serve`]); synchronous ones (a worker, the evaluation service) start
//! [`BackgroundServer`], a thread with a one-thread runtime.
//!
//! Who may read: [`HttpAccess`]. With the run's token every route but `/healthz` (which says
//! nothing but "ok", for probes) needs it, as `Authorization: Bearer TOKEN` (Prometheus'
//! `authorization.credentials_file`) or HTTP Basic with the token as the password (a browser's
//! login prompt; Prometheus' `basic_auth.password_file`). Without one, only a loopback address
//! may be served.

use std::future::Future;
use std::net::SocketAddr;
use std::sync::Arc;

use axum::extract::Request;
use axum::http::header::{AUTHORIZATION, CONTENT_TYPE, WWW_AUTHENTICATE};
use axum::http::StatusCode;
use axum::middleware::Next;
use axum::response::{IntoResponse, Response};
use axum::routing::get;
use axum::Router;
use base64::Engine;

/// The address could not be bound, or the server could not start.
#[derive(Debug, thiserror::Error)]
pub enum HttpError {
    #[error("--metrics {address}: cannot listen: {message}")]
    Bind { address: String, message: String },
    #[error(
        "--metrics {address}: the HTTP endpoint would serve anyone on a non-loopback address \
         without authentication: give --auth-token-file (every route but /healthz then needs the \
         token), or bind 127.0.0.1"
    )]
    Unauthenticated { address: String },
    #[error("metrics server: {0}")]
    Io(String),
}

/// Whether the HTTP routes need the run's token.
#[derive(Clone)]
pub enum HttpAccess {
    /// Anyone who reaches the address (loopback only: see [`HttpAccess::check_bind`]).
    Open,
    /// The presented secret must pass this check (the run's token, compared in constant time).
    Token(Arc<dyn Fn(&[u8]) -> bool + Send + Sync>),
}

impl std::fmt::Debug for HttpAccess {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(match self {
            HttpAccess::Open => "HttpAccess::Open",
            HttpAccess::Token(_) => "HttpAccess::Token(<redacted>)",
        })
    }
}

impl HttpAccess {
    /// Refuses to serve `address` to anyone unless it is a loopback address.
    ///
    /// # Errors
    /// [`HttpError::Unauthenticated`] naming the address.
    pub fn check_bind(&self, address: SocketAddr) -> Result<(), HttpError> {
        match self {
            HttpAccess::Open if !address.ip().is_loopback() => Err(HttpError::Unauthenticated {
                address: address.to_string(),
            }),
            _ => Ok(()),
        }
    }

    /// `router` with every route but `/healthz` behind the token (unchanged when open).
    pub fn guard(&self, router: Router) -> Router {
        match self {
            HttpAccess::Open => router,
            HttpAccess::Token(check) => {
                let check = check.clone();
                router.layer(axum::middleware::from_fn(
                    move |request: Request, next: Next| {
                        let check = check.clone();
                        async move {
                            let allowed = request.uri().path() == "/healthz"
                                || request
                                    .headers()
                                    .get(AUTHORIZATION)
                                    .and_then(|v| presented_secret(v.as_bytes()))
                                    .is_some_and(|secret| check(&secret));
                            if allowed {
                                next.run(request).await
                            } else {
                                unauthorized()
                            }
                        }
                    },
                ))
            }
        }
    }
}

/// The secret of an `Authorization` value: `Bearer SECRET`, or `Basic base64(USER:SECRET)`
/// (any user name).
fn presented_secret(value: &[u8]) -> Option<Vec<u8>> {
    if let Some(secret) = value.strip_prefix(b"Bearer ") {
        return Some(secret.to_vec());
    }
    let encoded = value.strip_prefix(b"Basic ")?;
    let decoded = base64::engine::general_purpose::STANDARD
        .decode(encoded)
        .ok()?;
    let colon = decoded.iter().position(|&b| b == b':')?;
    Some(decoded[colon + 1..].to_vec())
}

/// 401 with a Basic challenge, so a browser asks for the token (as the password).
fn unauthorized() -> Response {
    (
        StatusCode::UNAUTHORIZED,
        [(
            WWW_AUTHENTICATE,
            "Basic realm=\"scipad\", charset=\"UTF-8\"",
        )],
        "unauthenticated: this run's status page and /metrics need its token, as \
         `Authorization: Bearer TOKEN` or as the password of HTTP Basic (any user name)\n",
    )
        .into_response()
}

/// The process registry as a `/metrics` response.
pub fn metrics_response() -> Response {
    (
        [(CONTENT_TYPE, crate::metrics::CONTENT_TYPE)],
        crate::metrics::encode(),
    )
        .into_response()
}

/// `/metrics` and `/healthz`.
pub fn metrics_router() -> Router {
    Router::new()
        .route("/metrics", get(|| async { metrics_response() }))
        .route("/healthz", get(|| async { "ok\n" }))
}

/// Binds the listener (port 0: any free port; read it back with `local_addr`).
pub async fn bind(address: SocketAddr) -> Result<tokio::net::TcpListener, HttpError> {
    tokio::net::TcpListener::bind(address)
        .await
        .map_err(|e| HttpError::Bind {
            address: address.to_string(),
            message: e.to_string(),
        })
}

/// Serves `router` on `listener` until `shutdown` completes.
pub async fn serve(
    listener: tokio::net::TcpListener,
    router: Router,
    shutdown: impl Future<Output = ()> + Send + 'static,
) -> Result<(), HttpError> {
    axum::serve(listener, router)
        .with_graceful_shutdown(shutdown)
        .await
        .map_err(|e| HttpError::Io(e.to_string()))
}

/// `/metrics` served from a thread of its own until dropped.
pub struct BackgroundServer {
    pub address: SocketAddr,
    stop: Option<tokio::sync::oneshot::Sender<()>>,
    thread: Option<std::thread::JoinHandle<()>>,
}

impl BackgroundServer {
    /// Binds `address` (an error names it) and starts serving [`metrics_router`] to whom
    /// `access` lets in.
    pub fn start(address: SocketAddr, access: &HttpAccess) -> Result<Self, HttpError> {
        Self::start_with(address, metrics_router(), access)
    }

    /// Binds `address` and serves `router` to whom `access` lets in.
    ///
    /// # Errors
    /// An open server on a non-loopback address; the address cannot be bound.
    pub fn start_with(
        address: SocketAddr,
        router: Router,
        access: &HttpAccess,
    ) -> Result<Self, HttpError> {
        access.check_bind(address)?;
        let router = access.guard(router);
        let rt = tokio::runtime::Builder::new_current_thread()
            .enable_all()
            .build()
            .map_err(|e| HttpError::Io(format!("cannot start a runtime: {e}")))?;
        let listener = rt.block_on(bind(address))?;
        let bound = listener
            .local_addr()
            .map_err(|e| HttpError::Io(e.to_string()))?;
        let (stop, stopped) = tokio::sync::oneshot::channel::<()>();
        let thread = std::thread::Builder::new()
            .name("scipad-metrics".into())
            .spawn(move || {
                let r = rt.block_on(serve(listener, router, async {
                    let _ = stopped.await;
                }));
                if let Err(e) = r {
                    tracing::error!("{e}");
                }
            })
            .map_err(|e| HttpError::Io(format!("cannot start the metrics thread: {e}")))?;
        Ok(BackgroundServer {
            address: bound,
            stop: Some(stop),
            thread: Some(thread),
        })
    }
}

impl Drop for BackgroundServer {
    fn drop(&mut self) {
        if let Some(s) = self.stop.take() {
            let _ = s.send(());
        }
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::io::{Read, Write};

    /// A plain HTTP/1.1 GET, so the test does not share the server's HTTP stack.
    fn get(address: SocketAddr, path: &str) -> String {
        get_with(address, path, "")
    }

    /// The same with extra header lines (each ending in CRLF).
    fn get_with(address: SocketAddr, path: &str, headers: &str) -> String {
        let mut s = std::net::TcpStream::connect(address).unwrap();
        write!(
            s,
            "GET {path} HTTP/1.1\r\nHost: x\r\n{headers}Connection: close\r\n\r\n"
        )
        .unwrap();
        let mut out = String::new();
        s.read_to_string(&mut out).unwrap();
        out
    }

    #[test]
    fn serves_metrics_in_the_text_format_and_stops_when_dropped() {
        crate::metrics::eval().polls.inc();
        let server =
            BackgroundServer::start("127.0.0.1:0".parse().unwrap(), &HttpAccess::Open).unwrap();
        let reply = get(server.address, "/metrics");
        let (head, body) = reply.split_once("\r\n\r\n").unwrap();
        assert!(head.starts_with("HTTP/1.1 200"), "{head}");
        assert!(
            head.to_ascii_lowercase()
                .contains("content-type: text/plain; version=0.0.4"),
            "{head}"
        );
        let e = crate::exposition::parse(body).unwrap();
        assert!(e.value("scipad_eval_polls_total", &[]).unwrap() >= 1.0);
        assert!(get(server.address, "/healthz").ends_with("ok\n"));
        assert!(get(server.address, "/nothing").starts_with("HTTP/1.1 404"));
        let address = server.address;
        drop(server);
        assert!(std::net::TcpStream::connect(address).is_err());
    }

    #[test]
    fn a_taken_address_is_an_error_naming_it() {
        let taken = std::net::TcpListener::bind("127.0.0.1:0").unwrap();
        let a = taken.local_addr().unwrap();
        let e = BackgroundServer::start(a, &HttpAccess::Open)
            .err()
            .unwrap()
            .to_string();
        assert!(
            e.contains(&a.to_string()) && e.contains("cannot listen"),
            "{e}"
        );
    }

    #[test]
    fn an_open_server_is_refused_on_a_non_loopback_address() {
        let e = BackgroundServer::start("0.0.0.0:0".parse().unwrap(), &HttpAccess::Open)
            .err()
            .unwrap()
            .to_string();
        assert!(
            e.contains("0.0.0.0:0") && e.contains("--auth-token-file") && e.contains("127.0.0.1"),
            "{e}"
        );
    }

    #[test]
    fn with_a_token_every_route_but_healthz_needs_it_as_bearer_or_basic_password() {
        let access = HttpAccess::Token(Arc::new(|s: &[u8]| s == b"s3cret"));
        let server = BackgroundServer::start("0.0.0.0:0".parse().unwrap(), &access).unwrap();
        let at: SocketAddr = format!("127.0.0.1:{}", server.address.port())
            .parse()
            .unwrap();
        let status = |r: &str| r.split(' ').nth(1).unwrap_or_default().to_string();
        let refused = get(at, "/metrics");
        assert_eq!(status(&refused), "401", "{refused}");
        assert!(
            refused
                .to_ascii_lowercase()
                .contains("www-authenticate: basic realm=\"scipad\""),
            "{refused}"
        );
        assert!(
            !refused.contains("scipad_"),
            "a refused reply leaks metrics: {refused}"
        );
        assert_eq!(status(&get(at, "/nothing")), "401");
        assert!(get(at, "/healthz").ends_with("ok\n"));
        let b64 = |s: &str| base64::engine::general_purpose::STANDARD.encode(s);
        for (header, want) in [
            ("Authorization: Bearer s3cret\r\n".to_string(), "200"),
            (
                format!("Authorization: Basic {}\r\n", b64("anyone:s3cret")),
                "200",
            ),
            (
                format!("Authorization: Basic {}\r\n", b64(":s3cret")),
                "200",
            ),
            ("Authorization: Bearer wrong\r\n".to_string(), "401"),
            (
                format!("Authorization: Basic {}\r\n", b64("s3cret:wrong")),
                "401",
            ),
            (format!("Authorization: Basic {}\r\n", b64("s3cret")), "401"),
            ("Authorization: Basic !!!\r\n".to_string(), "401"),
            ("Authorization: s3cret\r\n".to_string(), "401"),
        ] {
            let r = get_with(at, "/metrics", &header);
            assert_eq!(status(&r), want, "{header}: {r}");
        }
    }
}
