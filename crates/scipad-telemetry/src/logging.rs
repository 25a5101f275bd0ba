//! The tracing set-up every scipad service shares: events on stderr as human-readable lines
//! or one JSON object per line, levels from `RUST_LOG` (default `info`).
//!
//! Spans carry context into every event inside them: `step{step=12 rank=0}` around a
//! worker's step, `rpc{method=Commit rank=1}` around a coordinator handler. In JSON the
//! current span is the `span` field and the enclosing ones the `spans` list.

use std::fmt;
use std::str::FromStr;

use tracing_subscriber::fmt::MakeWriter;
use tracing_subscriber::EnvFilter;

/// `--log-format`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum LogFormat {
    #[default]
    Human,
    Json,
}

impl FromStr for LogFormat {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "human" => Ok(LogFormat::Human),
            "json" => Ok(LogFormat::Json),
            other => Err(format!(
                "--log-format: unknown format `{other}` (expected human or json)"
            )),
        }
    }
}

impl fmt::Display for LogFormat {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(match self {
            LogFormat::Human => "human",
            LogFormat::Json => "json",
        })
    }
}

/// The filter when `RUST_LOG` is unset: `info`, except pliron (the IR library of CubeCL's
/// CUDA compiler), which logs every kernel's IR at `info`: 4.5 GB in a 4-minute worker run
/// on an H200 (session 17).
pub const DEFAULT_FILTER: &str = "info,pliron=warn";

/// The filter: `RUST_LOG` if set and valid, else [`DEFAULT_FILTER`].
pub fn env_filter() -> EnvFilter {
    EnvFilter::try_from_default_env().unwrap_or_else(|_| EnvFilter::new(DEFAULT_FILTER))
}

/// Installs the global subscriber writing to `writer` (e.g. stderr, or a writer that
/// suspends a progress bar around each line). A second call in one process does nothing.
pub fn init_logging_with<W>(format: LogFormat, writer: W)
where
    W: for<'a> MakeWriter<'a> + Send + Sync + 'static,
{
    let builder = tracing_subscriber::fmt()
        .with_env_filter(env_filter())
        .with_writer(writer);
    let _ = match format {
        LogFormat::Human => builder.try_init(),
        LogFormat::Json => builder
            .json()
            .with_current_span(true)
            .with_span_list(true)
            .try_init(),
    };
}

/// [`init_logging_with`] on stderr.
pub fn init_logging(format: LogFormat) {
    init_logging_with(format, std::io::stderr);
}
