//! `scipad-worker`: trains SCIPaD. With `--coord ADDR` (or a launcher's `MASTER_ADDR`) it
//! joins a data-parallel run; without, it trains on its own on a dataset path. Either way it
//! exits 0 when the run is done.
//!
//! `scipad-worker decode --pool NAME --slot I --config decode.json` runs one decode worker
//! (the `scipad-decode` command line): the trainer starts its `--decoders` that way, and a
//! sidecar can run the same image.

use std::io::Write;
use std::path::PathBuf;
use std::sync::OnceLock;

use anyhow::Context;
use clap::Parser;
use indicatif::{ProgressBar, ProgressDrawTarget, ProgressStyle};
use scipad_train::backend::{compiled_backends, open_device};
use scipad_train::batch_source::{decode_config, use_own_binary_for_decoders, Decoders};
use scipad_train::config::BackendKind;
use scipad_train::trainer::{train, RunInfo, StepReport, TrainObserver};
use scipad_train::TrainConfig;
use tracing_subscriber::fmt::MakeWriter;

/// Train SCIPaD (DepthNet + PoseNet) with the self-supervised Monodepth2 objective.
///
/// Every hyperparameter lives in the TOML configuration (`--print-config` shows them all with
/// their defaults and sources); flags below override it, and `--set section.key=value`
/// overrides any key.
#[derive(Parser, Debug)]
#[command(name = "scipad-worker", version)]
struct Args {
    /// Configuration file (TOML); keys it leaves out keep their defaults.
    #[arg(long, short)]
    config: Option<PathBuf>,
    /// Override one key, e.g. `--set optim.batch_size=12` (repeatable, applied in order).
    #[arg(long = "set", value_name = "KEY=VALUE")]
    set: Vec<String>,
    /// Backend: flex (fast CPU), ndarray, wgpu, cuda, or cpu (cubecl's JIT, for diagnostics) [config: run.backend].
    #[arg(long)]
    backend: Option<String>,
    /// Dataset: KITTI Raw, KITTI Odometry, own frames or the synthetic set [config: data.path].
    #[arg(long)]
    data: Option<String>,
    /// Stop after this many steps; 0 = all epochs [config: run.max_steps].
    #[arg(long)]
    max_steps: Option<u64>,
    /// Checkpoint store: a folder, file:///abs/path, s3://bucket/prefix or memory://name
    /// [config: run.store]. S3 settings: [store] and the AWS_* environment variables.
    #[arg(long)]
    store: Option<String>,
    /// Resume the run from its newest valid checkpoint (an error if it has none)
    /// [config: run.resume = "always"; "auto" resumes only if there is one].
    #[arg(long)]
    resume: bool,
    /// Snippets per step [config: optim.batch_size].
    #[arg(long)]
    batch_size: Option<usize>,
    /// Run name (folder under <store>/runs) [config: run.name].
    #[arg(long)]
    name: Option<String>,
    /// Print the effective configuration and exit.
    #[arg(long)]
    print_config: bool,
    /// Log format on stderr: human or json.
    #[arg(long, default_value = "human")]
    log_format: String,
    /// No progress bar (log lines only).
    #[arg(long)]
    no_progress: bool,
    /// Join the data-parallel run of the coordinator at HOST:PORT (default from the
    /// launcher: MASTER_ADDR:MASTER_PORT, PET_MASTER_ADDR:PET_MASTER_PORT). The coordinator
    /// sends the configuration; only --backend, --data and --store stay local.
    #[arg(long, value_name = "HOST:PORT")]
    coord: Option<String>,
    /// Where this worker's all-reduce service listens [default: 127.0.0.1:0, loopback only;
    /// with a coordinator on another host give e.g. --listen 0.0.0.0:29401 (peers must reach
    /// it) with a token or TLS; port 0 = any free port].
    #[arg(long, value_name = "ADDR")]
    listen: Option<std::net::SocketAddr>,
    /// The HOST:PORT peers use to reach this worker [default: the listen address, or the
    /// host name when listening on all interfaces].
    #[arg(long, value_name = "HOST:PORT")]
    advertise: Option<String>,
    /// This worker's rank [default from the launcher: RANK, PET_NODE_RANK, SLURM_PROCID,
    /// JOB_COMPLETION_INDEX; else the coordinator assigns one].
    #[arg(long)]
    rank: Option<u32>,
    /// Serve Prometheus metrics on http://ADDR/metrics (e.g. 127.0.0.1:9401; port 0 = any
    /// free port; the address is printed on stdout) [default: off].
    #[arg(long, value_name = "ADDR")]
    metrics: Option<std::net::SocketAddr>,
    /// Seconds to keep retrying an unreachable coordinator or peer (with back-off).
    #[arg(long, default_value_t = 60)]
    connect_timeout: u64,
    /// Seconds an all-reduce waits for the previous rank's data before the step is void and
    /// the world re-formed (a peer that is gone or stopped is found sooner, by heartbeats).
    #[arg(long, value_name = "SECS", value_parser = clap::value_parser!(u64).range(1..),
          default_value_t = scipad_dist::ring::RECEIVE_TIMEOUT.as_secs())]
    allreduce_timeout: u64,
    /// The same for each world's first all-reduce: it waits out every member's first step,
    /// in which a fresh GPU worker tunes and compiles its kernels (minutes on CUDA; kept in
    /// CubeCL's cache for the next start).
    #[arg(long, value_name = "SECS", value_parser = clap::value_parser!(u64).range(1..),
          default_value_t = scipad_dist::ring::FIRST_RECEIVE_TIMEOUT.as_secs())]
    first_allreduce_timeout: u64,
    /// Decode processes feeding the trainer through shared memory: K, or auto (the cores
    /// less two, at most 12; none on two cores); 0 = decode in-process [config: data.decoders].
    #[arg(long, value_name = "K|auto")]
    decoders: Option<String>,
    /// Connect to K decoders started separately (sidecars: `scipad-worker decode --pool NAME
    /// --slot I --config decode.json` for I in 0..K) instead of starting them
    /// [config: data.decoder_service].
    #[arg(long, value_name = "NAME")]
    decoder_service: Option<String>,
    /// Print the decoders' configuration (the JSON a sidecar's --config reads) and exit.
    #[arg(long)]
    print_decode_config: bool,
    #[command(flatten)]
    security: scipad_dist::security::SecurityArgs,
}

impl Args {
    /// The flags as `--set` overrides, after the user's own `--set`s.
    fn overrides(&self) -> anyhow::Result<Vec<String>> {
        let mut all = self.set.clone();
        let quote = toml_quote;
        if let Some(b) = &self.backend {
            BackendKind::parse(b)?;
            all.push(format!("run.backend={}", quote(b)));
        }
        if let Some(d) = &self.data {
            all.push(format!("data.path={}", quote(d)));
        }
        if let Some(n) = self.max_steps {
            all.push(format!("run.max_steps={n}"));
        }
        if let Some(s) = &self.store {
            all.push(format!("run.store={}", quote(s)));
        }
        if let Some(b) = self.batch_size {
            all.push(format!("optim.batch_size={b}"));
        }
        if let Some(n) = &self.name {
            all.push(format!("run.name={}", quote(n)));
        }
        if self.resume {
            all.push("run.resume=\"always\"".into());
        }
        if let Some(d) = self.decoders()? {
            all.push(format!("data.decoders={}", quote(&d.to_string())));
        }
        if let Some(s) = &self.decoder_service {
            all.push(format!("data.decoder_service={}", quote(s)));
        }
        Ok(all)
    }

    fn decoders(&self) -> anyhow::Result<Option<Decoders>> {
        self.decoders
            .as_deref()
            .map(|d| {
                d.parse::<Decoders>()
                    .map_err(|e| anyhow::anyhow!("--decoders: {e}"))
            })
            .transpose()
    }
}

/// A TOML basic string literal.
fn toml_quote(s: &str) -> String {
    let mut out = String::from("\"");
    for c in s.chars() {
        match c {
            '"' => out.push_str("\\\""),
            '\\' => out.push_str("\\\\"),
            c if c.is_control() => out.push_str(&format!("\\u{:04X}", c as u32)),
            c => out.push(c),
        }
    }
    out.push('"');
    out
}

/// The progress bar, shared with the log writer so log lines print above it.
static BAR: OnceLock<ProgressBar> = OnceLock::new();

/// stderr that suspends the progress bar around each write.
#[derive(Clone, Copy)]
struct BarAwareStderr;

impl Write for BarAwareStderr {
    fn write(&mut self, buf: &[u8]) -> std::io::Result<usize> {
        match BAR.get() {
            Some(bar) => bar.suspend(|| std::io::stderr().write(buf)),
            None => std::io::stderr().write(buf),
        }
    }
    fn flush(&mut self) -> std::io::Result<()> {
        std::io::stderr().flush()
    }
}

impl<'a> MakeWriter<'a> for BarAwareStderr {
    type Writer = BarAwareStderr;
    fn make_writer(&'a self) -> Self::Writer {
        *self
    }
}

/// The services' shared set-up (human or JSON, RUST_LOG), writing above the progress bar.
fn init_logging(format: &str) -> anyhow::Result<()> {
    let format: scipad_telemetry::LogFormat = format.parse().map_err(anyhow::Error::msg)?;
    scipad_telemetry::init_logging_with(format, BarAwareStderr);
    Ok(())
}

/// Progress bar and tracing events for the training loop.
struct Progress {
    show_bar: bool,
    log_every: u64,
}

impl TrainObserver for Progress {
    fn on_start(&mut self, info: &RunInfo) {
        tracing::info!(
            dataset = %info.dataset,
            snippets = info.snippets,
            steps_per_epoch = info.steps_per_epoch,
            total_steps = info.total_steps,
            run = %info.run_location,
            resumed_from = info.resumed_from.unwrap_or(0),
            data = %info.data_source,
            "training starts"
        );
        for line in &info.pretrained {
            tracing::info!(weights = %line, "pretrained weights loaded");
        }
        if info.pretrained.is_empty() {
            tracing::info!("no ImageNet weights given: every network starts from random weights");
        }
        if self.show_bar {
            let bar =
                ProgressBar::with_draw_target(Some(info.total_steps), ProgressDrawTarget::stderr())
                    .with_style(
                        ProgressStyle::with_template(
                            "{bar:30} step {pos}/{len} {msg} [{elapsed_precise} eta {eta}]",
                        )
                        .expect("static template"),
                    );
            let _ = BAR.set(bar);
        }
    }

    fn on_step(&mut self, r: &StepReport) {
        if let Some(bar) = BAR.get() {
            bar.set_position(r.step);
            bar.set_message(format!(
                "loss {:.4} | {:.1} img/s",
                r.metrics.loss, r.images_per_second
            ));
        }
        // Every step's wait for its batch (RUST_LOG=debug); the step lines below carry it too.
        tracing::debug!(
            step = r.step,
            data_wait_ms = format!("{:.2}", r.data_wait_seconds * 1e3),
            step_ms = format!("{:.1}", r.step_seconds * 1e3),
            "step timing"
        );
        if r.step.is_multiple_of(self.log_every) || r.step == r.total_steps {
            tracing::info!(
                step = r.step,
                epoch = r.epoch,
                lr = r.learning_rate,
                loss = r.metrics.loss,
                photometric = r.metrics.photometric,
                smoothness = r.metrics.smoothness,
                automask = r.metrics.automask_fraction,
                // The multi-frame framework's terms (0 in Monodepth2's objective).
                consistency = r.metrics.consistency,
                triplet = r.metrics.triplet,
                multi_frame = r.metrics.multi_frame_fraction,
                images_per_second = format!("{:.2}", r.images_per_second),
                data_wait_ms = format!("{:.1}", r.data_wait_seconds * 1e3),
                "step"
            );
        }
    }

    fn on_epoch_end(&mut self, epoch: u32, step: u64) {
        tracing::info!(epoch, step, "epoch ends");
    }

    fn on_checkpoint(&mut self, location: &str, step: u64) {
        tracing::info!(step, location, "checkpoint written");
    }
}

/// Joins the coordinator's run.
fn run_distributed(
    args: &Args,
    coordinator: String,
    launch: &scipad_dist::env::LaunchEnv,
    security: scipad_dist::security::Security,
) -> anyhow::Result<()> {
    if !args.set.is_empty()
        || args.max_steps.is_some()
        || args.batch_size.is_some()
        || args.name.is_some()
        || args.resume
        || args.print_decode_config
    {
        anyhow::bail!(
            "--set, --max-steps, --batch-size, --name, --resume and --print-decode-config belong to the \
             coordinator, which sends the run's configuration; give them to scipad-coord (for \
             --print-decode-config: scipad-worker --config RUN.toml --print-decode-config)"
        );
    }
    let backend = args
        .backend
        .as_deref()
        .map(BackendKind::parse)
        .transpose()?;
    // A configuration file given to a worker must be the run's: compare digests at join.
    let config_digest = match &args.config {
        Some(path) => Some(scipad_dist::config_digest(&TrainConfig::load(
            Some(path),
            &[],
        )?)),
        None => None,
    };
    let loopback = coordinator.starts_with("127.")
        || coordinator.starts_with("localhost")
        || coordinator.starts_with("[::1]");
    // Loopback unless told otherwise: with a coordinator elsewhere the peers could not reach
    // a loopback service, so the address must be given.
    let listen = match args.listen {
        Some(a) => a,
        None if loopback => "127.0.0.1:0".parse().unwrap(),
        None => anyhow::bail!(
            "the coordinator {coordinator} is not on loopback, so peers on other hosts must reach \
             this worker: give --listen (e.g. 0.0.0.0:29401) with --auth-token-file or TLS"
        ),
    };
    let options = scipad_dist::worker::WorkerOptions {
        coordinator,
        listen,
        advertise: args.advertise.clone(),
        backend,
        data: args.data.clone(),
        store: args.store.clone(),
        rank: args.rank.or(launch.rank),
        decoders: args.decoders()?,
        decoder_service: args.decoder_service.clone(),
        config_digest,
        connect_patience: std::time::Duration::from_secs(args.connect_timeout),
        allreduce_timeout: std::time::Duration::from_secs(args.allreduce_timeout),
        first_allreduce_timeout: std::time::Duration::from_secs(args.first_allreduce_timeout),
        security,
    };
    let mut progress = Progress {
        show_bar: !args.no_progress && std::io::IsTerminal::is_terminal(&std::io::stderr()),
        log_every: 10,
    };
    let summary = scipad_dist::worker::run_worker(options, &mut progress)?;
    if let Some(bar) = BAR.get() {
        bar.finish_and_clear();
    }
    tracing::info!(
        rank = summary.rank,
        world = summary.world_size,
        steps = summary.steps,
        checksum = %summary.last_checksum,
        data_wait_s = format!("{:.2}", summary.data_wait.total_seconds),
        data_wait_mean_ms = format!("{:.1}", summary.data_wait.mean_seconds() * 1e3),
        data_wait_max_ms = format!("{:.1}", summary.data_wait.max_seconds * 1e3),
        "run done"
    );
    Ok(())
}

/// `--metrics`, behind the run's token when `security` has one: the server lives until the
/// returned value is dropped.
fn serve_metrics(
    args: &Args,
    security: &scipad_dist::security::Security,
) -> anyhow::Result<Option<scipad_telemetry::BackgroundServer>> {
    let Some(address) = args.metrics else {
        return Ok(None);
    };
    // Registered before serving, so the first scrape lists every family.
    let _ = scipad_telemetry::metrics::worker();
    let access = security.http_access();
    let server = scipad_telemetry::BackgroundServer::start(address, &access)?;
    println!(
        "scipad-worker: metrics on http://{}/metrics",
        server.address
    );
    Ok(Some(server))
}

/// Training alone: the steps into `scipad_worker_*` (under a coordinator the distributed
/// loop records them, with its all-reduce and checkpoint times).
struct AloneMetrics<'a>(&'a mut dyn TrainObserver);

impl TrainObserver for AloneMetrics<'_> {
    fn on_start(&mut self, info: &RunInfo) {
        let m = scipad_telemetry::metrics::worker();
        m.rank.set(-1.0);
        m.world_size.set(1.0);
        m.total_steps.set(info.total_steps as f64);
        self.0.on_start(info);
    }
    fn on_step(&mut self, r: &StepReport) {
        let m = scipad_telemetry::metrics::worker();
        m.steps.inc();
        m.step.set(r.step as f64);
        m.images
            .inc_by((r.images_per_second * r.step_seconds).round() as u64);
        m.images_per_second.set(r.images_per_second);
        let l = &r.metrics;
        m.set_loss(l.loss as f64, l.photometric as f64, l.smoothness as f64);
        m.learning_rate.set(r.learning_rate);
        m.step_seconds.observe(r.step_seconds);
        m.data_wait_seconds.observe(r.data_wait_seconds);
        self.0.on_step(r);
    }
    fn on_epoch_end(&mut self, epoch: u32, step: u64) {
        self.0.on_epoch_end(epoch, step);
    }
    fn on_checkpoint(&mut self, location: &str, step: u64) {
        scipad_telemetry::metrics::worker().checkpoints.inc();
        self.0.on_checkpoint(location, step);
    }
}

fn run(args: Args) -> anyhow::Result<()> {
    let launch = scipad_dist::env::read_launch_env(|k| std::env::var(k).ok())?;
    if let Some(coordinator) = args.coord.clone().or(launch.coordinator.clone()) {
        init_logging(&args.log_format)?;
        let security = scipad_dist::security::Security::from_args(&args.security)?;
        let _metrics = serve_metrics(&args, &security)?;
        return run_distributed(&args, coordinator, &launch, security);
    }
    let overrides = args.overrides()?;
    let config = TrainConfig::load(args.config.as_deref(), &overrides)?;
    if args.print_config {
        print!("{}", config.to_toml());
        return Ok(());
    }
    if args.print_decode_config {
        let decode = decode_config(&config)?;
        println!(
            "{}",
            serde_json::to_string_pretty(&decode).expect("a DecodeConfig serialises")
        );
        return Ok(());
    }
    init_logging(&args.log_format)?;
    tracing::info!(config = %config.to_json(), "effective configuration");
    let compiled: Vec<&str> = compiled_backends().iter().map(|b| b.name()).collect();
    let device = open_device(config.run.backend).with_context(|| {
        format!(
            "backends compiled into this binary: {}",
            compiled.join(", ")
        )
    })?;
    tracing::info!(backend = config.run.backend.name(), ?device, "device ready");
    let mut progress = Progress {
        show_bar: !args.no_progress && std::io::IsTerminal::is_terminal(&std::io::stderr()),
        log_every: config.run.log_every,
    };
    let security = scipad_dist::security::Security::from_args(&args.security)?;
    let _metrics = serve_metrics(&args, &security)?;
    let summary = train(&config, &device, &mut AloneMetrics(&mut progress))?;
    if let Some(bar) = BAR.get() {
        bar.finish_and_clear();
    }
    tracing::info!(
        steps = summary.steps,
        first_loss = summary.first.loss,
        last_loss = summary.last.loss,
        seconds = format!("{:.1}", summary.seconds),
        data_wait_s = format!("{:.2}", summary.data_wait.total_seconds),
        data_wait_mean_ms = format!("{:.1}", summary.data_wait.mean_seconds() * 1e3),
        data_wait_max_ms = format!("{:.1}", summary.data_wait.max_seconds * 1e3),
        skipped_steps = summary.skipped_steps,
        checkpoint = summary.last_checkpoint.as_deref().unwrap_or_default(),
        "training done"
    );
    Ok(())
}

fn main() -> std::process::ExitCode {
    // `scipad-worker decode ...`: one decode worker, started by our own pool or as a sidecar.
    if std::env::args_os().nth(1).is_some_and(|a| a == "decode") {
        let args = std::iter::once(std::ffi::OsString::from("scipad-worker decode"))
            .chain(std::env::args_os().skip(2));
        return scipad_decode::cli::main_with_args(args);
    }
    // Our decoders are this binary (`SCIPAD_DECODE_BIN` picks another, e.g. scipad-decode).
    if std::env::var_os("SCIPAD_DECODE_BIN").is_none() {
        use_own_binary_for_decoders("decode");
    }
    let args = Args::parse();
    match run(args) {
        Ok(()) => std::process::ExitCode::SUCCESS,
        Err(e) => {
            if let Some(bar) = BAR.get() {
                bar.abandon();
            }
            eprintln!("scipad-worker: error: {e:#}");
            std::process::ExitCode::FAILURE
        }
    }
}
