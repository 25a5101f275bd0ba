//! `scipad quickstart`: the whole product on one machine.
//!
//! Renders the synthetic KITTI-layout dataset (or takes a KITTI Raw folder), then starts the
//! services as separate processes on loopback, exactly as a cluster runs them: the
//! coordinator (`scipad-coord`, on a free port it reports back), `--workers` trainers
//! (`scipad-worker --coord`), and the evaluation service (`scipad-eval watch`) on the
//! checkpoint store `<out>/store`. When the last step is committed it waits for the
//! evaluation service's result of the final checkpoint, stops the service and prints the
//! metrics table and the HTML report's path.
//!
//! `--status ADDR` (default: a free loopback port) is the coordinator's `--metrics`: its
//! status page and Prometheus metrics, printed as a URL once it is up; each worker and the
//! evaluation service serve their own `/metrics` on a free port of the same host. The
//! coordinator then keeps serving after the run ends (its `--linger`) until the quickstart
//! has printed the table and waited `--linger SECS`, and stops it with SIGINT, which ends a
//! coordinator's linger cleanly.
//!
//! Every child runs in its own process group (a terminal's Ctrl-C reaches only this
//! process, which then stops each group in order) and dies with this process
//! (`PR_SET_PDEATHSIG`). Their output goes, whole lines, into `<out>/logs/<name>.log`; the
//! terminal shows a progress bar and the notable lines prefixed with `[name]`. A child that
//! fails stops everything, and its last log lines are printed.
//!
//! A second run resumes: the coordinator runs with `run.resume = "auto"`, so the run
//! `quickstart` continues from its newest valid checkpoint, and a run that already reached
//! `--steps` only prints its metrics again.

use std::collections::{BTreeMap, BTreeSet, VecDeque};
use std::fs::File;
use std::io::{BufRead, BufReader, IsTerminal, Read, Write};
use std::net::SocketAddr;
use std::os::unix::process::CommandExt;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, ExitStatus, Stdio};
use std::sync::atomic::{AtomicI32, Ordering};
use std::sync::mpsc::{channel, Receiver, RecvTimeoutError, Sender};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use anyhow::{bail, Context, Result};
use indicatif::{ProgressBar, ProgressDrawTarget, ProgressStyle};
use scipad_store::{BlockingStore, EvalResult, StoreOptions};
use scipad_synth::{Preset, SynthOptions};
use scipad_train::TrainConfig;

/// The run's name in the store.
pub const RUN: &str = "quickstart";
/// Lines of a failed child's log shown on the terminal.
const TAIL_LINES: usize = 25;
/// Exit status after Ctrl-C (128 + SIGINT, the shell's convention).
pub const EXIT_INTERRUPTED: u8 = 130;
/// The coordinator's `--linger` with `--status`: longer than any run, since the quickstart
/// ends it (SIGINT) once the evaluation is printed and its own `--linger` is over.
const COORD_LINGER_SECS: u64 = 7 * 24 * 3600;

/// `scipad quickstart`: train and evaluate on one machine with every service as its own
/// process.
#[derive(clap::Args, Debug, Clone)]
pub struct QuickstartArgs {
    /// Output folder: the dataset (`data/`), the checkpoint store (`store/`), the services'
    /// logs (`logs/`). Run again with the same folder to resume.
    #[arg(long, default_value = "scipad-quickstart")]
    pub out: PathBuf,
    /// Train on this KITTI Raw folder instead of rendering the synthetic set (nothing is
    /// downloaded; needs --train-split and --eval-split or their default files below it).
    #[arg(long, value_name = "PATH")]
    pub kitti: Option<PathBuf>,
    /// With --kitti: the training split file [default: <kitti>/splits/eigen_zhou/train_files.txt].
    #[arg(long, requires = "kitti")]
    pub train_split: Option<PathBuf>,
    /// With --kitti: the evaluation split file (Eigen depth) [default:
    /// <kitti>/splits/eigen/test_files.txt].
    #[arg(long, requires = "kitti")]
    pub eval_split: Option<PathBuf>,
    /// Synthetic image size: tiny (160x48), small (320x96), medium (640x192), kitti
    /// (1242x375). It also sets the training size (see --size).
    #[arg(long, default_value = "small")]
    pub preset: String,
    /// Training size HEIGHTxWIDTH [default: the preset's size with the height rounded to a
    /// multiple of 32 (at least 64) and the width rounded down to one].
    #[arg(long)]
    pub size: Option<String>,
    /// Synthetic drives (the last one is the test drive).
    #[arg(long, default_value_t = 3)]
    pub drives: usize,
    /// Frames per synthetic drive.
    #[arg(long, default_value_t = 40)]
    pub frames: usize,
    /// Seed of the synthetic scenes and of the run.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Training steps of the run (a later run with more steps continues it).
    #[arg(long, default_value_t = 60)]
    pub steps: u64,
    /// Number of trainers (`scipad-worker` processes).
    #[arg(long, default_value_t = 2)]
    pub workers: usize,
    /// Backend of the trainers and the evaluator: flex (fast CPU), ndarray, wgpu, cuda, or cpu (diagnostics).
    #[arg(long, default_value = "flex")]
    pub backend: String,
    /// Decode workers per trainer, passed on as `scipad-worker --decoders K|auto` (shared
    /// memory; 0 = decode in the trainer) [default: the worker's own].
    #[arg(long, value_name = "K|auto")]
    pub decoders: Option<String>,
    /// Snippets per step and worker.
    #[arg(long, default_value_t = 2)]
    pub batch_size: usize,
    /// Write a checkpoint every N steps (each one is evaluated by the evaluation service);
    /// epoch ends and the last step are always checkpointed.
    #[arg(long, default_value_t = 20)]
    pub checkpoint_every: u64,
    /// Network width: tiny (a quarter of the paper's channels) or full.
    #[arg(long, default_value = "tiny")]
    pub model_size: String,
    /// Any configuration key for the coordinator, e.g. `--set optim.learning_rate=0.001`
    /// (repeatable; `scipad-worker --print-config` lists them).
    #[arg(long = "set", value_name = "KEY=VALUE")]
    pub set: Vec<String>,
    /// Serve the coordinator's status page on http://ADDR/ and its Prometheus metrics on
    /// http://ADDR/metrics (port 0 = a free port; the URL is printed); each worker and the
    /// evaluation service also serve /metrics on a free port of the same host. `off`: no
    /// HTTP servers.
    #[arg(long, default_value = "127.0.0.1:0", value_name = "ADDR|off")]
    pub status: String,
    /// Keep the status page up this many seconds after the metrics table is printed
    /// (Ctrl-C ends it early, with exit status 0).
    #[arg(long, default_value_t = 0, value_name = "SECS")]
    pub linger: u64,
    /// Show every line the services log (they are always in <out>/logs/).
    #[arg(long, short)]
    pub verbose: bool,
}

/// `--status`: an address, or `off`.
fn parse_status(s: &str) -> Result<Option<SocketAddr>> {
    if s.eq_ignore_ascii_case("off") {
        return Ok(None);
    }
    s.parse().map(Some).map_err(|_| {
        anyhow::anyhow!(
            "--status `{s}`: expected HOST:PORT (e.g. 127.0.0.1:8787; port 0 = any free port) or off"
        )
    })
}

/// The four binaries of the `scipad` package, next to each other.
struct Bins {
    coord: PathBuf,
    worker: PathBuf,
    eval: PathBuf,
}

/// Where the service binaries are: `$SCIPAD_BIN_DIR`, else the folder of this executable.
/// Under `cargo run` (which builds only `scipad`), builds the others first with the same
/// profile and features, so the README's first command works on a fresh clone.
fn find_binaries() -> Result<Bins> {
    let exe = std::env::current_exe().context("cannot find the current executable")?;
    let dir = match std::env::var_os("SCIPAD_BIN_DIR") {
        Some(d) => PathBuf::from(d),
        None => {
            let dir = exe.parent().map(Path::to_path_buf).unwrap_or_default();
            if let (Some(cargo), Some(manifest)) = (
                std::env::var_os("CARGO"),
                std::env::var_os("CARGO_MANIFEST_DIR"),
            ) {
                cargo_build_bins(Path::new(&cargo), Path::new(&manifest), &dir)?;
            }
            dir
        }
    };
    let bin = |name: &str| -> Result<PathBuf> {
        let p = dir.join(name);
        if p.is_file() {
            Ok(p)
        } else {
            bail!(
                "{} is missing: the quickstart starts the service binaries from the folder of \
                 {}; build them with `cargo build -p scipad --bins` (the same profile, e.g. \
                 --release, as this scipad), or point SCIPAD_BIN_DIR at them",
                p.display(),
                exe.display()
            )
        }
    };
    Ok(Bins {
        coord: bin("scipad-coord")?,
        worker: bin("scipad-worker")?,
        eval: bin("scipad-eval")?,
    })
}

/// `cargo build --bins` of this package with the profile of the running executable's
/// folder (`debug`, `release` or a custom profile) and the features it was built with.
fn cargo_build_bins(cargo: &Path, manifest_dir: &Path, exe_dir: &Path) -> Result<()> {
    let mut cmd = Command::new(cargo);
    cmd.arg("build")
        .arg("--manifest-path")
        .arg(manifest_dir.join("Cargo.toml"))
        .args(["-p", "scipad", "--bins"]);
    match exe_dir.file_name().and_then(|n| n.to_str()) {
        Some("debug") | None => {}
        Some("release") => {
            cmd.arg("--release");
        }
        Some(profile) => {
            cmd.args(["--profile", profile]);
        }
    }
    let mut features = Vec::new();
    if cfg!(feature = "cuda") {
        features.push("cuda");
    }
    if cfg!(feature = "wgpu") {
        features.push("wgpu");
    }
    if cfg!(feature = "cpu") {
        features.push("cpu");
    }
    if !features.is_empty() {
        cmd.args(["--features", &features.join(",")]);
    }
    eprintln!("[quickstart] building the service binaries: {cmd:?}");
    let status = cmd
        .status()
        .with_context(|| format!("cannot run {}", cargo.display()))?;
    if !status.success() {
        bail!("building the service binaries failed ({status}): run `cargo build -p scipad --bins` to see why");
    }
    Ok(())
}

/// The training size for a preset: the height rounded to the nearest multiple of 32 (at
/// least 64, the encoders' smallest input), the width rounded down to one.
pub fn training_size(preset: Preset) -> (u32, u32) {
    let (w, h) = preset.size();
    let h = (((h as u32 + 16) / 32) * 32).max(64);
    let w = ((w as u32 / 32) * 32).max(64);
    (h, w)
}

fn parse_size(s: &str) -> Result<(u32, u32)> {
    let (h, w) = s
        .split_once('x')
        .with_context(|| format!("--size `{s}`: expected HEIGHTxWIDTH, e.g. 96x320"))?;
    let parse = |v: &str| {
        v.trim()
            .parse::<u32>()
            .with_context(|| format!("--size `{s}`: `{v}` is not a number"))
    };
    Ok((parse(h)?, parse(w)?))
}

/// A TOML basic string (for `--set key="value"`).
fn toml_str(s: &str) -> String {
    toml::Value::String(s.to_string()).to_string()
}

/// What the run trains and evaluates on, relative to the output folder (the services run
/// there, so the folder can be moved and still resume).
struct DataPlan {
    /// `data.path` (relative `data`, or the absolute KITTI root).
    path: String,
    /// Training split file.
    train_split: String,
    /// `scipad-eval --split NAME` or `--split-file FILE`.
    eval_split: Vec<String>,
    /// `scipad-eval --kind`.
    eval_kind: &'static str,
    synthetic: bool,
}

const MARKER: &str = "quickstart-synth.json";

/// Renders the synthetic set into `data/` (via `data.partial/`, renamed when complete), or
/// reuses it when an earlier run rendered it with the same options.
fn prepare_synthetic(args: &QuickstartArgs, preset: Preset) -> Result<()> {
    // The marker that `data/` is complete, and with which options.
    let marker = serde_json::json!({
        "preset": preset.to_string(),
        "seed": args.seed,
        "drives": args.drives,
        "frames": args.frames,
    });
    let data = Path::new("data");
    let marker_path = data.join(MARKER);
    if data.exists() {
        let found: Option<serde_json::Value> = std::fs::read(&marker_path)
            .ok()
            .and_then(|b| serde_json::from_slice(&b).ok());
        match found {
            Some(m) if m == marker => {
                eprintln!(
                    "[quickstart] dataset: reusing {} ({marker})",
                    abs(data).display()
                );
                return Ok(());
            }
            Some(m) => bail!(
                "{} holds a synthetic set rendered with other options ({m}, asked {marker}); \
                 use another --out, or the same --preset/--seed/--drives/--frames",
                abs(data).display()
            ),
            None => bail!(
                "{} exists but is not a dataset this quickstart rendered (no {MARKER}); use \
                 another --out",
                abs(data).display()
            ),
        }
    }
    if args.drives < 2 {
        bail!("--drives must be at least 2 (the last drive is the test drive)");
    }
    let partial = Path::new("data.partial");
    let _ = std::fs::remove_dir_all(partial);
    let opts = SynthOptions {
        preset,
        seed: args.seed,
        drives: args.drives,
        frames_per_drive: args.frames,
        ..SynthOptions::new(partial)
    };
    let total = (opts.drives * opts.frames_per_drive) as u64;
    let bar = ProgressBar::with_draw_target(Some(total), ProgressDrawTarget::stderr()).with_style(
        ProgressStyle::with_template(
            "[quickstart] rendering the synthetic dataset {bar:30} {pos}/{len} frames [{elapsed_precise} eta {eta}]",
        )
        .expect("static template"),
    );
    eprintln!(
        "[quickstart] dataset: rendering {} drives x {} frames ({preset}) in the KITTI Raw and Odometry layouts",
        opts.drives, opts.frames_per_drive
    );
    let started = Instant::now();
    let summary = scipad_synth::generate(&opts, &|done, _| bar.set_position(done as u64))
        .with_context(|| {
            format!(
                "rendering the synthetic dataset into {}",
                abs(partial).display()
            )
        })?;
    bar.finish_and_clear();
    std::fs::write(
        partial.join(MARKER),
        serde_json::to_vec_pretty(&marker).expect("marker serialises"),
    )
    .with_context(|| format!("cannot write {}", abs(&partial.join(MARKER)).display()))?;
    std::fs::rename(partial, data).with_context(|| {
        format!(
            "cannot rename {} to {}",
            abs(partial).display(),
            abs(data).display()
        )
    })?;
    let splits: Vec<String> = summary
        .splits
        .iter()
        .map(|(n, tr, va, te)| format!("{n}: train {tr}, val {va}, test {te}"))
        .collect();
    eprintln!(
        "[quickstart] dataset: {} frames in {:.1} s at {} ({})",
        total,
        started.elapsed().as_secs_f64(),
        abs(data).display(),
        splits.join("; ")
    );
    Ok(())
}

fn plan_data(args: &QuickstartArgs, preset: Preset) -> Result<DataPlan> {
    match &args.kitti {
        None => {
            prepare_synthetic(args, preset)?;
            Ok(DataPlan {
                path: "data".into(),
                train_split: "data/splits/synth/train_files.txt".into(),
                eval_split: vec!["--split".into(), "synth".into()],
                eval_kind: "both",
                synthetic: true,
            })
        }
        Some(root) => {
            let root = std::fs::canonicalize(root)
                .with_context(|| format!("--kitti {}: no such folder", root.display()))?;
            let file = |given: &Option<PathBuf>, default: &str, flag: &str| -> Result<String> {
                let p = match given {
                    Some(p) => std::fs::canonicalize(p)
                        .with_context(|| format!("{flag} {}: no such file", p.display()))?,
                    None => root.join(default),
                };
                if !p.is_file() {
                    bail!(
                        "{}: no such split file; give {flag} FILE (Monodepth2's splits/ folder \
                         has them)",
                        p.display()
                    );
                }
                Ok(p.to_string_lossy().into_owned())
            };
            let train = file(
                &args.train_split,
                "splits/eigen_zhou/train_files.txt",
                "--train-split",
            )?;
            let test = file(
                &args.eval_split,
                "splits/eigen/test_files.txt",
                "--eval-split",
            )?;
            Ok(DataPlan {
                path: root.to_string_lossy().into_owned(),
                train_split: train,
                eval_split: vec!["--split-file".into(), test],
                // KITTI Raw's Eigen split has no ground-truth poses; odometry needs the
                // Odometry layout.
                eval_kind: "depth",
                synthetic: false,
            })
        }
    }
}

/// The absolute form of a path relative to the output folder (for messages).
fn abs(p: &Path) -> PathBuf {
    std::env::current_dir()
        .map(|d| d.join(p))
        .unwrap_or_else(|_| p.to_path_buf())
}

// ---------------------------------------------------------------------------------------
// Signals

/// The signal that asked us to stop (0 = none).
static STOP_SIGNAL: AtomicI32 = AtomicI32::new(0);

extern "C" fn on_signal(sig: libc::c_int) {
    // Only an atomic store: async-signal-safe.
    STOP_SIGNAL.store(sig, Ordering::SeqCst);
}

fn install_signal_handlers() {
    for sig in [libc::SIGINT, libc::SIGTERM, libc::SIGHUP] {
        // SAFETY: the handler only stores to an atomic.
        unsafe {
            libc::signal(
                sig,
                on_signal as extern "C" fn(libc::c_int) as libc::sighandler_t,
            );
        }
    }
}

fn stop_requested() -> Option<i32> {
    match STOP_SIGNAL.load(Ordering::SeqCst) {
        0 => None,
        s => Some(s),
    }
}

// ---------------------------------------------------------------------------------------
// Supervised children

enum Event {
    Line {
        child: usize,
        stdout: bool,
        text: String,
    },
    Eof {
        child: usize,
    },
}

/// A service process: its own process group, output into its log file.
struct Service {
    name: String,
    child: Child,
    log: PathBuf,
    /// The last lines of this run's output.
    tail: Arc<Mutex<VecDeque<String>>>,
    /// Readers still open (stdout, stderr).
    open_streams: usize,
    status: Option<ExitStatus>,
}

impl Service {
    fn pid(&self) -> u32 {
        self.child.id()
    }

    fn tail_text(&self) -> String {
        let t = self.tail.lock().unwrap();
        t.iter().map(|l| format!("    {l}\n")).collect()
    }
}

/// The run's token file in the output folder.
const TOKEN_FILE: &str = "auth-token";

/// Writes 32 random bytes (hex) to `path`, readable by its owner only; returns its absolute path.
fn write_token_file(path: &Path) -> Result<PathBuf> {
    use std::os::unix::fs::{OpenOptionsExt, PermissionsExt};
    let mut bytes = [0u8; 32];
    File::open("/dev/urandom")
        .and_then(|mut f| f.read_exact(&mut bytes))
        .context("cannot read /dev/urandom for the run's token")?;
    let hex: String = bytes.iter().map(|b| format!("{b:02x}")).collect();
    let shown = abs(path);
    let mut file = std::fs::OpenOptions::new()
        .create(true)
        .write(true)
        .truncate(true)
        .mode(0o600)
        .open(path)
        .with_context(|| format!("cannot write {}", shown.display()))?;
    // An older file keeps its mode through open(): set it.
    file.set_permissions(std::fs::Permissions::from_mode(0o600))
        .and_then(|()| file.write_all(hex.as_bytes()))
        .with_context(|| format!("cannot write {}", shown.display()))?;
    Ok(shown)
}

/// Starts one service. `RUST_LOG` and `RAYON_NUM_THREADS` pass through; colour is off so
/// the log files stay plain text.
fn spawn(
    name: &str,
    program: &Path,
    args: &[String],
    logs: &Path,
    index: usize,
    events: &Sender<Event>,
) -> Result<Service> {
    let log = logs.join(format!("{name}.log"));
    let mut file = std::fs::OpenOptions::new()
        .create(true)
        .append(true)
        .open(&log)
        .with_context(|| format!("cannot open {}", abs(&log).display()))?;
    writeln!(
        file,
        "===== scipad quickstart: {} {}",
        program.display(),
        args.join(" ")
    )
    .with_context(|| format!("cannot write {}", abs(&log).display()))?;
    let file = Arc::new(Mutex::new(file));
    let parent = std::process::id() as libc::pid_t;
    let mut cmd = Command::new(program);
    cmd.args(args)
        .env("NO_COLOR", "1")
        .env("TMPDIR", abs(Path::new("tmp")))
        .stdin(Stdio::null())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        // Its own process group: the terminal's Ctrl-C reaches only the quickstart, which
        // stops the services in order.
        .process_group(0);
    if std::env::var_os("RUST_LOG").is_none() {
        cmd.env("RUST_LOG", scipad_telemetry::logging::DEFAULT_FILTER);
    }
    // SAFETY: prctl and getppid are async-signal-safe; nothing else runs between fork and exec.
    unsafe {
        cmd.pre_exec(move || {
            // Die with the quickstart, even if it is killed without a chance to clean up.
            if libc::prctl(libc::PR_SET_PDEATHSIG, libc::SIGTERM) != 0 {
                return Err(std::io::Error::last_os_error());
            }
            if libc::getppid() != parent {
                libc::_exit(1);
            }
            Ok(())
        });
    }
    let mut child = cmd
        .spawn()
        .with_context(|| format!("cannot start {}", program.display()))?;
    let tail = Arc::new(Mutex::new(VecDeque::new()));
    let stdout = child.stdout.take().expect("piped");
    let stderr = child.stderr.take().expect("piped");
    read_lines(
        stdout,
        true,
        index,
        file.clone(),
        tail.clone(),
        events.clone(),
    );
    read_lines(stderr, false, index, file, tail.clone(), events.clone());
    Ok(Service {
        name: name.to_string(),
        child,
        log,
        tail,
        open_streams: 2,
        status: None,
    })
}

/// Copies a child's stream line by line into its log and the event channel (whole lines
/// only, so nothing interleaves mid-line).
fn read_lines(
    stream: impl Read + Send + 'static,
    stdout: bool,
    child: usize,
    log: Arc<Mutex<File>>,
    tail: Arc<Mutex<VecDeque<String>>>,
    events: Sender<Event>,
) {
    std::thread::spawn(move || {
        let mut reader = BufReader::new(stream);
        let mut buf = Vec::new();
        loop {
            buf.clear();
            match reader.read_until(b'\n', &mut buf) {
                Ok(0) | Err(_) => break,
                Ok(_) => {}
            }
            let text = String::from_utf8_lossy(&buf).trim_end().to_string();
            {
                let mut f = log.lock().unwrap();
                let _ = writeln!(f, "{text}");
            }
            {
                let mut t = tail.lock().unwrap();
                if t.len() == TAIL_LINES {
                    t.pop_front();
                }
                t.push_back(text.clone());
            }
            let _ = events.send(Event::Line {
                child,
                stdout,
                text,
            });
        }
        let _ = events.send(Event::Eof { child });
    });
}

/// Sends `sig` to a service's process group (the service and anything it started, e.g.
/// decode workers).
fn signal_group(s: &Service, sig: libc::c_int) {
    // SAFETY: plain kill(2) on the group we created for this child.
    unsafe {
        libc::kill(-(s.pid() as libc::pid_t), sig);
    }
}

/// The supervisor: children, their events, the terminal.
struct Supervisor {
    services: Vec<Service>,
    events: Sender<Event>,
    rx: Receiver<Event>,
    logs: PathBuf,
    bar: ProgressBar,
    tty: bool,
    verbose: bool,
}

/// Why supervision stopped early.
enum Stop {
    Interrupted(i32),
    Failed(usize),
}

impl Supervisor {
    fn new(logs: PathBuf, verbose: bool) -> Supervisor {
        let (events, rx) = channel();
        let tty = std::io::stderr().is_terminal();
        let bar = ProgressBar::with_draw_target(None, ProgressDrawTarget::stderr());
        Supervisor {
            services: Vec::new(),
            events,
            rx,
            logs,
            bar,
            tty,
            verbose,
        }
    }

    fn start(&mut self, name: &str, program: &Path, args: &[String]) -> Result<usize> {
        let index = self.services.len();
        let s = spawn(name, program, args, &self.logs, index, &self.events)?;
        self.say(&format!(
            "[quickstart] started {name} (pid {}), log {}",
            s.pid(),
            abs(&s.log).display()
        ));
        self.services.push(s);
        Ok(index)
    }

    /// A line above the progress bar.
    fn say(&self, line: &str) {
        self.bar.suspend(|| eprintln!("{line}"));
    }

    /// Waits for the next event, at most `timeout`; checks for exits and signals.
    /// `Ok(Some(event))`, `Ok(None)` on timeout, `Err(stop)` when something ended the run.
    /// `expected_exit` says which services may exit now (with status 0).
    fn next(
        &mut self,
        timeout: Duration,
        expected_exit: &dyn Fn(usize) -> bool,
    ) -> Result<Option<Event>, Stop> {
        if let Some(sig) = stop_requested() {
            return Err(Stop::Interrupted(sig));
        }
        for i in 0..self.services.len() {
            let s = &mut self.services[i];
            if s.status.is_none() {
                if let Ok(Some(status)) = s.child.try_wait() {
                    s.status = Some(status);
                    if !(status.success() && expected_exit(i)) {
                        return Err(Stop::Failed(i));
                    }
                }
            }
        }
        match self.rx.recv_timeout(timeout) {
            Ok(e) => {
                if let Event::Eof { child } = &e {
                    self.services[*child].open_streams -= 1;
                }
                Ok(Some(e))
            }
            Err(RecvTimeoutError::Timeout) => Ok(None),
            Err(RecvTimeoutError::Disconnected) => Ok(None),
        }
    }

    /// Echoes a child's line when it is worth showing (always with --verbose).
    fn echo(&self, child: usize, text: &str) {
        let line = strip_timestamp(text);
        if self.verbose || notable(line) {
            self.say(&format!("[{}] {line}", self.services[child].name));
        }
    }

    /// Waits up to `limit` for services to exit on their own (with status 0).
    fn wait_exit(&mut self, which: &[usize], limit: Duration) -> Result<(), Stop> {
        let until = Instant::now() + limit;
        loop {
            if which.iter().all(|&i| self.services[i].status.is_some()) {
                return Ok(());
            }
            if Instant::now() > until {
                return Err(Stop::Failed(
                    *which
                        .iter()
                        .find(|&&i| self.services[i].status.is_none())
                        .unwrap(),
                ));
            }
            let set: BTreeSet<usize> = which.iter().copied().collect();
            if let Some(Event::Line { child, text, .. }) =
                self.next(Duration::from_millis(100), &|i| set.contains(&i))?
            {
                self.echo(child, &text);
            }
        }
    }

    /// Lets the readers of exited services drain what the pipes still hold.
    fn drain(&mut self, limit: Duration) {
        let until = Instant::now() + limit;
        while Instant::now() < until
            && self
                .services
                .iter()
                .any(|s| s.status.is_some() && s.open_streams > 0)
        {
            match self.rx.recv_timeout(Duration::from_millis(50)) {
                Ok(Event::Eof { child }) => self.services[child].open_streams -= 1,
                Ok(Event::Line { .. }) | Err(_) => {}
            }
        }
    }

    /// Stops every service still running: SIGTERM to its process group, SIGKILL after a
    /// grace period, then reaps it. Later services first (evaluator, workers, coordinator).
    fn stop_all(&mut self) {
        let all: Vec<usize> = (0..self.services.len()).collect();
        self.stop(&all);
        self.bar.finish_and_clear();
    }

    /// Stops the services `which` (indices in start order) as `stop_all` does.
    fn stop(&mut self, which: &[usize]) {
        let running: Vec<usize> = which
            .iter()
            .rev()
            .copied()
            .filter(|&i| self.services[i].status.is_none())
            .collect();
        for &i in &running {
            signal_group(&self.services[i], libc::SIGTERM);
        }
        let until = Instant::now() + Duration::from_secs(5);
        for &i in &running {
            let s = &mut self.services[i];
            loop {
                if let Ok(Some(st)) = s.child.try_wait() {
                    s.status = Some(st);
                    break;
                }
                if Instant::now() > until {
                    signal_group(s, libc::SIGKILL);
                    s.status = s.child.wait().ok();
                    break;
                }
                std::thread::sleep(Duration::from_millis(20));
            }
        }
        // Anything a service started in its group (decode workers) goes with it.
        for &i in which {
            signal_group(&self.services[i], libc::SIGKILL);
        }
        self.drain(Duration::from_secs(2));
    }

    /// Ends the coordinator's linger (SIGINT: it stops serving and exits 0), waits for it
    /// briefly, then stops whatever is left as `stop_all` does.
    fn stop_coordinator(&mut self, coord: usize) {
        signal_group(&self.services[coord], libc::SIGINT);
        let until = Instant::now() + Duration::from_secs(10);
        while Instant::now() < until {
            if let Ok(Some(st)) = self.services[coord].child.try_wait() {
                self.services[coord].status = Some(st);
                break;
            }
            match self.rx.recv_timeout(Duration::from_millis(50)) {
                Ok(Event::Line { child, text, .. }) => self.echo(child, &text),
                Ok(Event::Eof { child }) => self.services[child].open_streams -= 1,
                Err(_) => {}
            }
        }
        self.stop_all();
    }

    /// Stops everything and turns `stop` into the error (or interruption) to report.
    fn fail(&mut self, stop: Stop, resume_hint: &str) -> anyhow::Error {
        match stop {
            Stop::Interrupted(sig) => {
                self.stop_all();
                let name = if sig == libc::SIGINT {
                    "Ctrl-C"
                } else {
                    "a signal"
                };
                eprintln!(
                    "[quickstart] interrupted by {name}: stopped {}. {resume_hint}",
                    self.services
                        .iter()
                        .map(|s| format!("{} (pid {})", s.name, s.pid()))
                        .collect::<Vec<_>>()
                        .join(", ")
                );
                anyhow::Error::new(Interrupted)
            }
            Stop::Failed(i) => {
                // Its last output first, then the others go.
                self.drain(Duration::from_secs(2));
                let status = self.services[i].status;
                self.stop_all();
                let s = &self.services[i];
                let how = match status {
                    Some(st) => format!("exited with {st}"),
                    None => "did not exit when its work was done".to_string(),
                };
                eprintln!(
                    "[quickstart] {} (pid {}) {how}; its last lines ({}):\n{}",
                    s.name,
                    s.pid(),
                    abs(&s.log).display(),
                    s.tail_text()
                );
                anyhow::anyhow!(
                    "{} {how}; every service was stopped (logs in {})",
                    s.name,
                    abs(&self.logs).display()
                )
            }
        }
    }
}

impl Drop for Supervisor {
    fn drop(&mut self) {
        // On any early return: no service outlives the quickstart.
        if self.services.iter().any(|s| s.status.is_none()) {
            self.stop_all();
        }
    }
}

/// The error `main` turns into exit status 130.
#[derive(Debug)]
pub struct Interrupted;

impl std::fmt::Display for Interrupted {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str("interrupted")
    }
}

impl std::error::Error for Interrupted {}

/// `2026-12-15T08:10:02.509898Z  INFO x: msg` → `INFO x: msg`.
fn strip_timestamp(line: &str) -> &str {
    match line.split_once(' ') {
        Some((first, rest))
            if first.len() > 20 && first.ends_with('Z') && first.as_bytes()[0].is_ascii_digit() =>
        {
            rest.trim_start()
        }
        _ => line,
    }
}

/// The lines shown without --verbose: warnings, errors and the services' milestones.
fn notable(line: &str) -> bool {
    const MILESTONES: [&str; 11] = [
        "coordinator listening",
        "metrics on http://",
        "worker joined",
        "rendezvous complete",
        "resum",
        "checkpoint written",
        "run complete",
        "evaluated ",
        "skipping",
        "error",
        "panicked",
    ];
    // The configuration dump is one long JSON line (it is in the log).
    if line.contains("effective configuration") {
        return false;
    }
    line.starts_with("WARN")
        || line.starts_with("ERROR")
        || MILESTONES.iter().any(|m| line.contains(m))
}

/// `key=value` of a tracing line (`step=12`, `loss=0.09`).
fn field<'a>(line: &'a str, key: &str) -> Option<&'a str> {
    let pat = format!(" {key}=");
    let at = line.find(&pat)? + pat.len();
    let rest = &line[at..];
    Some(rest.split(' ').next().unwrap_or(rest).trim_matches('"'))
}

// ---------------------------------------------------------------------------------------
// The run

/// The store's view of the run: the newest valid checkpoint's step.
fn latest_step(store: &BlockingStore) -> Result<Option<u64>> {
    let latest = store
        .latest_valid(RUN)
        .with_context(|| format!("reading the checkpoints of run {RUN}"))?;
    Ok(latest.checkpoint.map(|c| c.info.step))
}

fn eval_result(store: &BlockingStore, step: u64) -> Result<Option<EvalResult>> {
    store
        .read_eval_result(RUN, step)
        .with_context(|| format!("reading the evaluation of step {step}"))
}

/// Runs the quickstart; returns the exit status (0, or 130 after Ctrl-C).
pub fn run(args: &QuickstartArgs) -> Result<()> {
    install_signal_handlers();
    if args.workers == 0 {
        bail!("--workers must be at least 1");
    }
    if args.steps == 0 {
        bail!("--steps must be at least 1");
    }
    let status = parse_status(&args.status)?;
    if status.is_none() && args.linger > 0 {
        bail!("--linger keeps the status page up, which --status off turns off");
    }
    let preset: Preset = args
        .preset
        .parse()
        .map_err(|e| anyhow::anyhow!("--preset: {e}"))?;
    let (height, width) = match &args.size {
        Some(s) => parse_size(s)?,
        None => training_size(preset),
    };
    // Resolve paths given relative to where we were started before moving into the output
    // folder; the services then run there and every path in the run is relative to it.
    let mut args = args.clone();
    if let Some(k) = &args.kitti {
        args.kitti = Some(
            std::fs::canonicalize(k)
                .with_context(|| format!("--kitti {}: no such folder", k.display()))?,
        );
    }
    for p in [&mut args.train_split, &mut args.eval_split]
        .into_iter()
        .flatten()
    {
        *p =
            std::fs::canonicalize(&*p).with_context(|| format!("{}: no such file", p.display()))?;
    }
    std::fs::create_dir_all(&args.out)
        .with_context(|| format!("cannot create {}", args.out.display()))?;
    let out = std::fs::canonicalize(&args.out)?;
    std::env::set_current_dir(&out).with_context(|| format!("cannot enter {}", out.display()))?;
    for d in ["logs", "tmp", "store"] {
        std::fs::create_dir_all(d)
            .with_context(|| format!("cannot create {}", abs(Path::new(d)).display()))?;
    }
    let bins = find_binaries()?;
    let data = plan_data(&args, preset)?;
    if stop_requested().is_some() {
        return Err(Interrupted.into());
    }

    // The coordinator's configuration; the quickstart reads the same to plan the run.
    let mut overrides = vec![
        format!("data.path={}", toml_str(&data.path)),
        format!("data.split={}", toml_str(&data.train_split)),
        format!("data.height={height}"),
        format!("data.width={width}"),
        format!("model.size={}", toml_str(&args.model_size)),
        format!("optim.batch_size={}", args.batch_size),
        format!("run.name={}", toml_str(RUN)),
        format!("run.store={}", toml_str("store")),
        format!("run.max_steps={}", args.steps),
        format!("run.seed={}", args.seed),
        format!("run.backend={}", toml_str(&args.backend)),
        format!("run.checkpoint_every={}", args.checkpoint_every),
        // Keep every checkpoint of a default run: the evaluation service reads them while
        // training goes on.
        "run.keep_last=10".to_string(),
        "run.log_every=1".to_string(),
        "run.resume=\"auto\"".to_string(),
    ];
    if data.synthetic {
        // The synthetic cameras are not KITTI's: train with the calibration's intrinsics.
        overrides.push("data.intrinsics=\"calibration\"".into());
    }
    overrides.extend(args.set.iter().cloned());
    let config = TrainConfig::load(None, &overrides)
        .context("the quickstart's configuration (check --set)")?;
    scipad_train::config::BackendKind::parse(&args.backend)?;
    let snippets = scipad_train::trainer::open_training_data(&config)
        .context("opening the training data")?
        .len();
    let per_epoch = scipad_train::sampler::steps_per_epoch(snippets, args.workers, args.batch_size);
    if per_epoch == 0 {
        bail!(
            "{} workers x batch {} is more than the {snippets} training snippets: lower \
             --workers or --batch-size",
            args.workers,
            args.batch_size
        );
    }
    let total = config
        .run
        .max_steps
        .min(per_epoch * config.optim.epochs as u64);
    if total < args.steps {
        eprintln!(
            "[quickstart] {} epochs of {per_epoch} steps cap the run at {total} steps (optim.epochs)",
            config.optim.epochs
        );
    }

    let store = BlockingStore::open("store", &StoreOptions::default())?;
    let resumed = latest_step(&store)?;
    let eval_args = |once: bool| -> Vec<String> {
        let mut a: Vec<String> = vec![
            "watch".into(),
            "--store".into(),
            "store".into(),
            "--run".into(),
            RUN.into(),
            "--data".into(),
            data.path.clone(),
        ];
        a.extend(data.eval_split.iter().cloned());
        a.extend(
            [
                "--kind",
                data.eval_kind,
                "--backend",
                args.backend.as_str(),
                "--report",
                "--poll-interval",
                "2",
            ]
            .map(String::from),
        );
        if let Some(s) = status {
            a.extend(["--metrics".into(), SocketAddr::new(s.ip(), 0).to_string()]);
            if !s.ip().is_loopback() {
                a.extend(["--auth-token-file".into(), TOKEN_FILE.into()]);
            }
        }
        if once {
            a.push("--once".into());
        }
        a
    };

    let mut sup = Supervisor::new(PathBuf::from("logs"), args.verbose);
    // The coordinator while it still serves the status page, and the page's URL.
    let mut serving: Option<(usize, String)> = None;
    let final_step = match resumed {
        Some(step) if step >= total => {
            eprintln!(
                "[quickstart] already done: run {RUN} is at step {step} of {total} ({})",
                abs(Path::new("store")).display()
            );
            if eval_result(&store, step)?.is_none() {
                eprintln!("[quickstart] the final checkpoint has no evaluation yet: running the evaluation service once");
                let e = sup.start("eval", &bins.eval, &eval_args(true))?;
                sup.wait_exit(&[e], Duration::from_secs(24 * 3600))
                    .map_err(|stop| sup.fail(stop, "Run the same command again to evaluate."))?;
            }
            step
        }
        _ => {
            match resumed {
                Some(step) => eprintln!("[quickstart] resuming run {RUN} from its checkpoint at step {step} (of {total})"),
                None => eprintln!("[quickstart] training run {RUN}: {total} steps, {} workers x batch {} at {height}x{width}, {snippets} snippets ({per_epoch} steps per epoch), backend {}", args.workers, args.batch_size, args.backend),
            }
            serving = train(
                &mut sup,
                &bins,
                &args,
                status,
                &data,
                &overrides,
                &store,
                total,
                resumed,
                &eval_args(false),
            )?;
            total
        }
    };
    sup.bar.finish_and_clear();
    let result = eval_result(&store, final_step)?
        .with_context(|| format!("step {final_step} has no evaluation result in the store"))?;
    print_metrics(&result, &data);
    let report = Path::new("store")
        .join("runs")
        .join(RUN)
        .join("checkpoints")
        .join(format!("{final_step:010}"))
        .join("eval")
        .join("report.html");
    if report.is_file() {
        println!("report: {}", abs(&report).display());
    } else {
        bail!(
            "the evaluation of step {final_step} wrote no report ({} is missing)",
            abs(&report).display()
        );
    }
    println!("logs: {}", abs(Path::new("logs")).display());
    match serving {
        Some((coord, url)) => {
            linger(&mut sup, coord, &url, args.linger)?;
            sup.stop_coordinator(coord);
            eprintln!("[quickstart] the status page is down (coordinator stopped)");
        }
        None if args.linger > 0 => {
            eprintln!("[quickstart] --linger: no status page to keep up (the run was already done, so no coordinator ran)");
        }
        None => {}
    }
    Ok(())
}

/// `--linger`: the coordinator keeps serving the status page for `secs` seconds, or until
/// Ctrl-C (which here ends only the wait: the run is done, so the exit status stays 0).
fn linger(sup: &mut Supervisor, coord: usize, url: &str, secs: u64) -> Result<()> {
    if secs == 0 {
        return Ok(());
    }
    eprintln!(
        "[quickstart] lingering: the status page stays up at {url} for {secs} s (Ctrl-C ends it)"
    );
    let until = Instant::now() + Duration::from_secs(secs);
    while Instant::now() < until && sup.services[coord].status.is_none() {
        match sup.next(Duration::from_millis(100), &|i| i == coord) {
            Err(Stop::Interrupted(_)) => {
                STOP_SIGNAL.store(0, Ordering::SeqCst);
                eprintln!("[quickstart] interrupted: ending the linger early");
                break;
            }
            Err(stop) => return Err(sup.fail(stop, "The run and its evaluation are complete.")),
            Ok(Some(Event::Line { child, text, .. })) => sup.echo(child, &text),
            Ok(_) => {}
        }
    }
    Ok(())
}

/// Coordinator, workers, evaluation service: trains to `total` and waits for the final
/// checkpoint's evaluation. With `status`, the coordinator is left serving its status page:
/// returns its index and the page's URL.
#[allow(clippy::too_many_arguments)]
fn train(
    sup: &mut Supervisor,
    bins: &Bins,
    args: &QuickstartArgs,
    status: Option<SocketAddr>,
    data: &DataPlan,
    overrides: &[String],
    store: &BlockingStore,
    total: u64,
    resumed: Option<u64>,
    eval_args: &[String],
) -> Result<Option<(usize, String)>> {
    let hint = format!(
        "Run the same command again to resume from the last checkpoint ({}).",
        abs(Path::new("store")).display()
    );
    // A fresh random token for this run's coordinator and workers (mode 0600): every RPC
    // between them carries it, so nothing else on the machine can join or read the run.
    let token = write_token_file(Path::new(TOKEN_FILE))?;
    let token = token.to_string_lossy().into_owned();
    let mut coord_args: Vec<String> = vec![
        "--workers".into(),
        args.workers.to_string(),
        "--listen".into(),
        "127.0.0.1:0".into(),
        "--auth-token-file".into(),
        token.clone(),
    ];
    // A status page on loopback is the local demo's and is open to the browser; on another
    // address it needs the run's token like the gRPC services (--metrics-open is refused
    // there).
    let status_open = status.is_some_and(|s| s.ip().is_loopback());
    if let Some(s) = status {
        coord_args.extend([
            "--metrics".into(),
            s.to_string(),
            "--linger".into(),
            COORD_LINGER_SECS.to_string(),
        ]);
        if status_open {
            coord_args.push("--metrics-open".into());
        }
    }
    for o in overrides {
        coord_args.push("--set".into());
        coord_args.push(o.clone());
    }
    let coord = sup.start("coord", &bins.coord, &coord_args)?;
    let bar_style = ProgressStyle::with_template(
        "[quickstart] {msg:.bold} {bar:30} {pos}/{len} steps [{elapsed_precise} eta {eta}]",
    )
    .expect("static template");
    sup.bar.set_style(
        ProgressStyle::with_template("[quickstart] {spinner} {msg} [{elapsed_precise}]")
            .expect("static template"),
    );
    sup.bar
        .set_message("coordinator: indexing the dataset, building the initial weights");
    sup.bar.enable_steady_tick(Duration::from_millis(200));

    // The coordinator prints its bound address once it is ready for workers, then (with
    // --metrics) its status page's.
    let mut address: Option<String> = None;
    let mut status_url: Option<String> = None;
    while address.is_none() || (status.is_some() && status_url.is_none()) {
        match sup.next(Duration::from_millis(100), &|_| false) {
            Err(stop) => return Err(sup.fail(stop, &hint)),
            Ok(Some(Event::Line {
                child,
                stdout,
                text,
            })) => {
                if child == coord && stdout {
                    if let Some(a) = text.strip_prefix("scipad-coord: listening on ") {
                        address = Some(a.trim().to_string());
                        continue;
                    }
                    if let Some(rest) = text.strip_prefix("scipad-coord: status page on ") {
                        let url = rest.split_whitespace().next().unwrap_or(rest).to_string();
                        sup.say(&format!(
                            "[quickstart] status page: {url} (metrics: {url}metrics){}",
                            if status_open {
                                String::new()
                            } else {
                                format!(
                                    "; log in with any user name and the token in {} as the \
                                     password",
                                    token
                                )
                            }
                        ));
                        status_url = Some(url);
                        continue;
                    }
                }
                sup.echo(child, &text);
            }
            Ok(_) => {}
        }
    }
    let address = address.expect("the loop ends with an address");
    let mut workers = Vec::new();
    for rank in 0..args.workers {
        let w: Vec<String> = [
            "--coord",
            address.as_str(),
            "--backend",
            args.backend.as_str(),
            "--data",
            data.path.as_str(),
            "--store",
            "store",
            "--no-progress",
            "--auth-token-file",
            token.as_str(),
        ]
        .map(String::from)
        .to_vec();
        let mut w = w;
        if let Some(k) = &args.decoders {
            w.extend(["--decoders".to_string(), k.clone()]);
        }
        if let Some(s) = status {
            w.extend([
                "--metrics".to_string(),
                SocketAddr::new(s.ip(), 0).to_string(),
            ]);
            if status_open {
                w.push("--metrics-open".into());
            }
        }
        workers.push(sup.start(&format!("worker{rank}"), &bins.worker, &w)?);
    }
    let eval = sup.start("eval", &bins.eval, eval_args)?;
    sup.bar.set_message(format!(
        "waiting for {} workers to join {address}",
        args.workers
    ));

    let start_step = resumed.unwrap_or(0);
    let mut training = false;
    let mut last_plain = Instant::now();
    // Training: until the coordinator exits 0 (it does once the last step is committed).
    // Workers leave right after the last commit, possibly before the coordinator; one that
    // left early would be reported by the coordinator (missed heartbeats).
    let not_eval = |i: usize| i != eval;
    // With --status the coordinator lingers after the run: its `run complete` line ends
    // training (it is logged after coordinator.json is written).
    let mut run_complete = false;
    loop {
        match sup.next(Duration::from_millis(100), &not_eval) {
            Err(stop) => return Err(sup.fail(stop, &hint)),
            Ok(Some(Event::Line { child, text, .. })) => {
                if child == coord && status.is_some() {
                    if text.contains(" run complete") {
                        run_complete = true;
                    } else if text.contains(" run failed") {
                        // It would linger with the failure: SIGINT ends that, it exits
                        // non-zero, and the next round reports it with its log.
                        signal_group(&sup.services[coord], libc::SIGINT);
                    }
                }
                // The fields after the message (the span before it has its own `step=`).
                if let (true, Some((_, fields))) =
                    (child == coord, text.split_once("step committed"))
                {
                    let text = format!(" {fields}");
                    if let Some(step) = field(&text, "step").and_then(|s| s.parse::<u64>().ok()) {
                        if !training {
                            training = true;
                            sup.bar.disable_steady_tick();
                            sup.bar.set_style(bar_style.clone());
                            sup.bar.set_length(total);
                        }
                        sup.bar.set_position(step);
                        let loss = field(&text, "loss")
                            .and_then(|v| v.parse::<f64>().ok())
                            .unwrap_or(f64::NAN);
                        let ips = field(&text, "images_per_second")
                            .and_then(|v| v.parse::<f64>().ok())
                            .unwrap_or(f64::NAN);
                        sup.bar
                            .set_message(format!("training: loss {loss:.4}, {ips:.2} img/s"));
                        if !sup.tty
                            && (step == total
                                || step == start_step + 1
                                || last_plain.elapsed() > Duration::from_secs(10))
                        {
                            last_plain = Instant::now();
                            eprintln!(
                                "[quickstart] step {step}/{total}: loss {loss:.4}, {ips:.2} img/s"
                            );
                        }
                    }
                }
                sup.echo(child, &text);
            }
            Ok(_) => {}
        }
        if run_complete || sup.services[coord].status.is_some() {
            break;
        }
    }
    // The workers leave after the last commit.
    let both: Vec<usize> = workers.clone();
    sup.wait_exit(&both, Duration::from_secs(120))
        .map_err(|stop| sup.fail(stop, &hint))?;
    let final_step = store
        .list_checkpoints(RUN)?
        .last()
        .map(|c| c.step)
        .context("the run ended without a checkpoint")?;
    if final_step != total {
        bail!("the run ended at checkpoint {final_step}, expected {total}");
    }
    sup.bar.set_style(
        ProgressStyle::with_template("[quickstart] {spinner} {msg} [{elapsed_precise}]")
            .expect("static template"),
    );
    sup.bar.set_message(format!(
        "evaluation service: evaluating the final checkpoint (step {final_step})"
    ));
    sup.bar.enable_steady_tick(Duration::from_millis(200));
    if !sup.tty {
        eprintln!("[quickstart] training done; waiting for the evaluation service's result for step {final_step}");
    }
    let mut last_check = Instant::now() - Duration::from_secs(1);
    loop {
        if last_check.elapsed() >= Duration::from_millis(500) {
            last_check = Instant::now();
            if eval_result(store, final_step)?.is_some() {
                break;
            }
        }
        let done: BTreeSet<usize> = workers.iter().copied().chain([coord]).collect();
        match sup.next(Duration::from_millis(100), &|i| done.contains(&i)) {
            Err(stop) => return Err(sup.fail(stop, &hint)),
            Ok(Some(Event::Line { child, text, .. })) => sup.echo(child, &text),
            Ok(_) => {}
        }
    }
    // The evaluation service has nothing left to do: stop it (and with --status, leave the
    // coordinator serving the page).
    if status.is_some() && sup.services[coord].status.is_none() {
        sup.stop(&[eval]);
        sup.bar.finish_and_clear();
        Ok(status_url.map(|url| (coord, url)))
    } else {
        sup.stop_all();
        Ok(None)
    }
}

// ---------------------------------------------------------------------------------------
// The metrics table

/// Monodepth2's column order, then anything else.
const DEPTH_ORDER: [&str; 7] = ["abs_rel", "sq_rel", "rmse", "rmse_log", "a1", "a2", "a3"];
const ODOM_ORDER: [&str; 6] = [
    "ate_m",
    "rpe_trans_m",
    "rpe_rot_deg",
    "t_err_percent",
    "r_err_deg_per_100m",
    "snippet_ate_m",
];

fn ordered(keys: BTreeSet<String>, order: &[&str]) -> Vec<String> {
    let mut out: Vec<String> = order
        .iter()
        .filter(|k| keys.contains(**k))
        .map(|k| k.to_string())
        .collect();
    out.extend(keys.into_iter().filter(|k| !order.contains(&k.as_str())));
    out
}

/// A metric's value as the table prints it (4 decimals).
pub fn format_value(v: f64) -> String {
    format!("{v:.4}")
}

/// The table of `results.json`'s metrics: one row per depth protocol (`<protocol>/<metric>`),
/// one per odometry sequence (`odom/<seq>/<metric>`) and their mean (`odom/<metric>`).
pub fn metrics_table(result: &EvalResult) -> String {
    let mut depth: BTreeMap<String, BTreeMap<String, f64>> = BTreeMap::new();
    let mut odom: BTreeMap<String, BTreeMap<String, f64>> = BTreeMap::new();
    for (k, &v) in &result.metrics {
        let parts: Vec<&str> = k.split('/').collect();
        match parts.as_slice() {
            ["odom", m] => {
                odom.entry("mean".into())
                    .or_default()
                    .insert(m.to_string(), v);
            }
            ["odom", seq, m] => {
                odom.entry(seq.to_string())
                    .or_default()
                    .insert(m.to_string(), v);
            }
            [proto, m] => {
                depth
                    .entry(proto.to_string())
                    .or_default()
                    .insert(m.to_string(), v);
            }
            _ => {}
        }
    }
    let mut s = String::new();
    let mut table = |title: &str,
                     label: &str,
                     rows: &BTreeMap<String, BTreeMap<String, f64>>,
                     order: &[&str],
                     mean_last: bool| {
        if rows.is_empty() {
            return;
        }
        let keys: BTreeSet<String> = rows.values().flat_map(|r| r.keys().cloned()).collect();
        let cols = ordered(keys, order);
        s.push_str(title);
        s.push('\n');
        let width = |c: &str| c.len().max(10);
        s.push_str(&format!("  {label:<10}"));
        for c in &cols {
            s.push_str(&format!(" {c:>w$}", w = width(c.as_str())));
        }
        s.push('\n');
        let mut names: Vec<&String> = rows
            .keys()
            .filter(|n| !mean_last || n.as_str() != "mean")
            .collect();
        if mean_last && rows.contains_key("mean") {
            names.push(rows.keys().find(|n| n.as_str() == "mean").unwrap());
        }
        for n in names {
            s.push_str(&format!("  {n:<10}"));
            for c in &cols {
                let v = rows[n]
                    .get(c)
                    .map(|&v| format_value(v))
                    .unwrap_or_else(|| "-".into());
                s.push_str(&format!(" {v:>w$}", w = width(c.as_str())));
            }
            s.push('\n');
        }
    };
    table(
        "depth (median-scaled)",
        "protocol",
        &depth,
        &DEPTH_ORDER,
        false,
    );
    table(
        "odometry (aligned trajectories)",
        "sequence",
        &odom,
        &ODOM_ORDER,
        true,
    );
    s
}

fn print_metrics(result: &EvalResult, data: &DataPlan) {
    println!();
    println!(
        "== evaluation of run {} at step {} (scipad-eval watch, {}; {})",
        result.run,
        result.step,
        data.eval_split.join(" "),
        abs(&Path::new("store")
            .join("runs")
            .join(RUN)
            .join("checkpoints")
            .join(format!("{:010}", result.step))
            .join("eval")
            .join("results.json"))
        .display()
    );
    print!("{}", metrics_table(result));
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn training_sizes_are_multiples_of_32_and_at_least_64() {
        assert_eq!(training_size(Preset::Tiny), (64, 160));
        assert_eq!(training_size(Preset::Small), (96, 320));
        assert_eq!(training_size(Preset::Medium), (192, 640));
        assert_eq!(training_size(Preset::Kitti), (384, 1216));
    }

    #[test]
    fn log_lines_lose_only_their_timestamp() {
        let l = "2026-12-15T08:10:02.509898Z  INFO scipad_dist::coordinator: step committed step=3 total=10 loss=0.09";
        let s = strip_timestamp(l);
        assert_eq!(
            s,
            "INFO scipad_dist::coordinator: step committed step=3 total=10 loss=0.09"
        );
        assert_eq!(field(s, "step"), Some("3"));
        assert_eq!(field(s, "loss"), Some("0.09"));
        assert_eq!(field(s, "total"), Some("10"));
        assert_eq!(
            strip_timestamp("scipad-coord: listening on 1"),
            "scipad-coord: listening on 1"
        );
    }
}
