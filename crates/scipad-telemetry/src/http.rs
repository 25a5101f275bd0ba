//! The small HTTP server behind `--metrics ADDR`: `GET /metrics` (the Prometheus text
//! format) and `GET /healthz`; the coordinator adds its status page to the same router.
//!
//! axum over the hyper that tonic already uses. Async services bind and serve on their own
//! runtime ([`bind`], [`serve`]); synchronous ones (a worker, the evaluation service) start
//! [`BackgroundServer`], a thread with a one-thread runtime.

use std::future::Future;
use std::net::SocketAddr;

use axum::http::header::CONTENT_TYPE;
use axum::response::{IntoResponse, Response};
use axum::routing::get;
use axum::Router;

/// The address could not be bound, or the server could not start.
#[derive(Debug, thiserror::Error)]
pub enum HttpError {
    #[error("--metrics {address}: cannot listen: {message}")]
    Bind { address: String, message: String },
    #[error("metrics server: {0}")]
    Io(String),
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
    /// Binds `address` (an error names it) and starts serving [`metrics_router`].
    pub fn start(address: SocketAddr) -> Result<Self, HttpError> {
        Self::start_with(address, metrics_router())
    }

    /// Binds `address` and serves `router`.
    pub fn start_with(address: SocketAddr, router: Router) -> Result<Self, HttpError> {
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
        let mut s = std::net::TcpStream::connect(address).unwrap();
        write!(
            s,
            "GET {path} HTTP/1.1\r\nHost: x\r\nConnection: close\r\n\r\n"
        )
        .unwrap();
        let mut out = String::new();
        s.read_to_string(&mut out).unwrap();
        out
    }

    #[test]
    fn serves_metrics_in_the_text_format_and_stops_when_dropped() {
        crate::metrics::eval().polls.inc();
        let server = BackgroundServer::start("127.0.0.1:0".parse().unwrap()).unwrap();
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
        let e = BackgroundServer::start(a).err().unwrap().to_string();
        assert!(
            e.contains(&a.to_string()) && e.contains("cannot listen"),
            "{e}"
        );
    }
}
