//! Observability shared by the scipad services (issue 9).
//!
//! - [`metrics`]: the process-wide Prometheus registry (prometheus-client) and the metric
//!   sets of the coordinator, the workers and the evaluation service;
//! - [`http`]: the `--metrics ADDR` server (axum): `/metrics`, `/healthz`, and the
//!   coordinator's status page on the same router;
//! - [`logging`]: tracing on stderr, human or JSON (`--log-format`), levels from `RUST_LOG`;
//! - [`status`]: the status page (server-side HTML, inline SVG charts, stable ids);
//! - [`exposition`]: a strict parser of the Prometheus text format, for tests and tools.

pub mod exposition;
pub mod http;
pub mod logging;
pub mod metrics;
pub mod status;

pub use http::{BackgroundServer, HttpAccess, HttpError};
pub use logging::{init_logging, init_logging_with, LogFormat};

/// The `--metrics` flag's help, shared by every binary.
pub const METRICS_FLAG_HELP: &str = "Serve Prometheus metrics on http://ADDR/metrics (e.g. 127.0.0.1:9401; port 0 = any free port, printed on stdout) [default: off]";
