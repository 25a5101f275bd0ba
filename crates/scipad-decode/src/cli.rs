//! The decoder's command line, shared by the `scipad-decode` binary and `scipad-worker
//! decode` (so a trainer binary can start its own decoders without a second executable).

use std::ffi::OsString;
use std::path::PathBuf;
use std::process::ExitCode;
use std::time::Duration;

use clap::Parser;

use crate::{run_decoder, DecodeConfig, DecodeError, DecoderArgs, Exit};

/// Decodes training snippets into shared memory for a scipad trainer.
#[derive(Parser, Debug)]
#[command(name = "scipad-decode", version)]
pub struct Cli {
    /// Pool name (the prefix of the shared-memory services).
    #[arg(long)]
    pub pool: String,
    /// This decoder's slot, 0..K.
    #[arg(long)]
    pub slot: u32,
    /// Incarnation in the slot (the pool counts restarts; 0 = the process id).
    #[arg(long, default_value_t = 0)]
    pub generation: u32,
    /// Shared-memory chunks (samples) to preallocate; must exceed the pool's window.
    #[arg(long, default_value_t = 8)]
    pub chunks: usize,
    /// The DecodeConfig as a JSON file (`scipad-worker --print-decode-config` writes it).
    #[arg(long, conflicts_with = "config_json")]
    pub config: Option<PathBuf>,
    /// The DecodeConfig as JSON text.
    #[arg(long)]
    pub config_json: Option<String>,
    /// Give up when no pool appears within this many seconds (0 = wait forever).
    #[arg(long, default_value_t = 0.0)]
    pub wait_pool_s: f64,
    /// Sleep this long before each snippet (tests).
    #[arg(long, default_value_t = 0, hide = true)]
    pub throttle_ms: u64,
}

/// Parses `args` (the first is the program name), runs one decoder and maps the outcome to
/// an exit code; errors are printed as `scipad-decode: error: ...`.
pub fn main_with_args<I, T>(args: I) -> ExitCode
where
    I: IntoIterator<Item = T>,
    T: Into<OsString> + Clone,
{
    tracing_subscriber::fmt()
        .with_writer(std::io::stderr)
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_default_env()
                .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new("warn")),
        )
        .init();
    let cli = Cli::parse_from(args);
    match run(&cli) {
        Ok(Exit::Shutdown) => ExitCode::SUCCESS,
        Ok(Exit::PoolGone) => {
            eprintln!("scipad-decode: pool `{}` went away; exiting", cli.pool);
            ExitCode::SUCCESS
        }
        Err(e) => {
            eprintln!("scipad-decode: error: {e}");
            ExitCode::FAILURE
        }
    }
}

fn run(cli: &Cli) -> Result<Exit, DecodeError> {
    let config: DecodeConfig = match (&cli.config, &cli.config_json) {
        (Some(path), _) => {
            let text = std::fs::read_to_string(path).map_err(|source| DecodeError::Io {
                path: path.clone(),
                source,
            })?;
            serde_json::from_str(&text)
                .map_err(|e| DecodeError::Config(format!("{}: {e}", path.display())))?
        }
        (None, Some(json)) => serde_json::from_str(json)
            .map_err(|e| DecodeError::Config(format!("--config-json: {e}")))?,
        (None, None) => {
            return Err(DecodeError::Config(
                "--config FILE or --config-json TEXT is required".into(),
            ))
        }
    };
    run_decoder(&DecoderArgs {
        pool: cli.pool.clone(),
        slot: cli.slot,
        generation: cli.generation,
        config,
        chunks: cli.chunks,
        wait_pool: (cli.wait_pool_s > 0.0).then(|| Duration::from_secs_f64(cli.wait_pool_s)),
        throttle: Duration::from_millis(cli.throttle_ms),
    })
}
