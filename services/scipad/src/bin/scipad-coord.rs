//! `scipad-coord`: the coordinator of a data-parallel run. Waits for `--workers` workers,
//! hands them the configuration, the initial weights and their peers, serves the data leases
//! and commits every step; exits 0 when the last step is committed.

use std::net::SocketAddr;
use std::path::PathBuf;
use std::time::Duration;

use clap::Parser;
use scipad_train::TrainConfig;

/// Coordinate a data-parallel SCIPaD training run over gRPC.
///
/// Workers join with `scipad-worker --coord HOST:PORT --backend B`. The run's configuration
/// is the same TOML as scipad-worker's (`scipad-worker --print-config` lists every key);
/// `optim.batch_size` is per worker.
#[derive(Parser, Debug)]
#[command(name = "scipad-coord", version)]
struct Args {
    /// Number of workers in the run [default from the launcher: WORLD_SIZE, PET_NNODES,
    /// SLURM_NTASKS; else 1].
    #[arg(long)]
    workers: Option<usize>,
    /// Dataset the run trains on (the workers need the same data at their --data) [config: data.path].
    #[arg(long)]
    data: Option<String>,
    /// Address to listen on [default: 127.0.0.1:MASTER_PORT, or 127.0.0.1:29400: loopback
    /// only; workers on other hosts need e.g. --listen 0.0.0.0:29400 with a token or TLS].
    #[arg(long)]
    listen: Option<SocketAddr>,
    /// Stop after this many steps; 0 = all epochs [config: run.max_steps].
    #[arg(long)]
    max_steps: Option<u64>,
    /// Checkpoint store (folder, file://, s3://bucket/prefix, memory://): where the report goes,
    /// and what a resume reads; rank 0 writes checkpoints to its own --store, normally the
    /// same [config: run.store].
    #[arg(long)]
    store: Option<String>,
    /// Resume the run from its newest valid checkpoint: the workers receive its weights,
    /// optimiser state and step, and leases continue where it stopped (an error if there is
    /// none) [config: run.resume = "always"; "auto" resumes only if there is one].
    #[arg(long)]
    resume: bool,
    /// Configuration file (TOML).
    #[arg(long, short)]
    config: Option<PathBuf>,
    /// Override one key, e.g. `--set optim.batch_size=4` (repeatable).
    #[arg(long = "set", value_name = "KEY=VALUE")]
    set: Vec<String>,
    /// Seconds without a heartbeat after which a worker counts as lost.
    #[arg(long, default_value_t = 30)]
    heartbeat_timeout: u64,
    /// When workers are lost, go on with the survivors while at least this many are left:
    /// the lost workers' shares of each step move to them, so the data order, the global
    /// batch and the learning rate stay as they were. Default 1; `--min-workers` equal to
    /// `--workers` makes any loss end the run.
    #[arg(long, default_value_t = 1)]
    min_workers: usize,
    /// Seconds to wait for all workers to join before giving up.
    #[arg(long, default_value_t = 600)]
    join_timeout: u64,
    /// HTTP/2 connections per ring link, each all-reducing its own stripe of the gradient at
    /// the same time (1-16). More connections use more cores: on 2 cores 4 were slower than
    /// 1 (BENCHMARKS.md).
    #[arg(long, default_value_t = 1)]
    ring_stripes: usize,
    /// Log format on stderr: human or json (one object per line, with the `rpc` span of
    /// each gRPC call); levels from RUST_LOG (default info).
    #[arg(long, default_value = "human")]
    log_format: String,
    /// Serve the status page on http://ADDR/ and Prometheus metrics on http://ADDR/metrics
    /// (e.g. 127.0.0.1:9400; port 0 = any free port; the address is printed on stdout)
    /// [default: off].
    #[arg(long, value_name = "ADDR")]
    metrics: Option<SocketAddr>,
    /// Seconds the status page and metrics stay up after the run ends (Ctrl-C ends it
    /// early), so the final state can be read.
    #[arg(long, default_value_t = 0.0, value_name = "SECS")]
    linger: f64,
    #[command(flatten)]
    security: scipad_dist::security::SecurityArgs,
}

fn run(args: Args) -> anyhow::Result<()> {
    let format: scipad_telemetry::LogFormat =
        args.log_format.parse().map_err(anyhow::Error::msg)?;
    scipad_telemetry::init_logging(format);
    anyhow::ensure!(
        args.linger.is_finite() && args.linger >= 0.0,
        "--linger must be a number of seconds"
    );
    let security = scipad_dist::security::Security::from_args(&args.security)?;
    let launch = scipad_dist::env::read_launch_env(|k| std::env::var(k).ok())?;
    let mut overrides = args.set.clone();
    if let Some(d) = &args.data {
        overrides.push(format!("data.path={}", toml::Value::String(d.clone())));
    }
    if let Some(s) = &args.store {
        overrides.push(format!("run.store={}", toml::Value::String(s.clone())));
    }
    if let Some(n) = args.max_steps {
        overrides.push(format!("run.max_steps={n}"));
    }
    if args.resume {
        overrides.push("run.resume=\"always\"".into());
    }
    let config = TrainConfig::load(args.config.as_deref(), &overrides)?;
    tracing::info!(config = %config.to_json(), "effective configuration");
    let workers = args
        .workers
        .or(launch.world_size.map(|w| w as usize))
        .unwrap_or(1);
    let listen = match args.listen {
        Some(a) => a,
        None => {
            let port = std::env::var("MASTER_PORT")
                .ok()
                .and_then(|p| p.parse().ok())
                .unwrap_or(scipad_dist::DEFAULT_PORT);
            SocketAddr::from(([127, 0, 0, 1], port))
        }
    };
    let options = scipad_dist::coordinator::CoordinatorOptions {
        workers,
        config,
        listen,
        heartbeat_timeout: Duration::from_secs(args.heartbeat_timeout),
        join_timeout: Duration::from_secs(args.join_timeout),
        min_workers: args.min_workers,
        metrics: args.metrics,
        linger: Duration::from_secs_f64(args.linger),
        security,
        ring_stripes: args.ring_stripes,
    };
    let rt = tokio::runtime::Runtime::new()?;
    let report = rt.block_on(scipad_dist::coordinator::run_coordinator(options))?;
    let last = report.steps.last();
    tracing::info!(
        steps = report.committed_steps,
        workers = report.world_size,
        seconds = format!("{:.1}", report.seconds),
        last_loss = last.map(|s| s.loss).unwrap_or(f64::NAN),
        "run done"
    );
    Ok(())
}

fn main() -> std::process::ExitCode {
    match run(Args::parse()) {
        Ok(()) => std::process::ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("scipad-coord: error: {e:#}");
            std::process::ExitCode::FAILURE
        }
    }
}
