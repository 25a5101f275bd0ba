//! `scipad-eval`: KITTI depth and odometry evaluation as the reference scripts compute it.
//!
//! - `depth`: Monodepth2's `evaluate_depth.py` on a `disp.npy` and a `gt_depths.npz`
//!   (Eigen, improved ground truth) or a Make3D Test134 folder;
//! - `odom`: KITTI odometry metrics of one pose file against another;
//! - `export-gt`: Monodepth2's `export_gt_depth.py` (writes `gt_depths.npz`);
//! - `checkpoint`: runs a trained checkpoint over a split and scores depth and odometry
//!   (`--report`: also an HTML + Markdown report with pictures);
//! - `watch`: the evaluation service: evaluates every new checkpoint of a store once, writes
//!   its results and report next to it and the run's results index (best-N retention).
//!
//! Each prints a table and, with `--json FILE`, writes the full report. Bad input is an error
//! naming the file and exit status 1.

use std::path::{Path, PathBuf};

use anyhow::Context;
use clap::{Parser, Subcommand, ValueEnum};
use scipad_data::source::open_source;
use scipad_eval::npy::write_gt_depths_npz;
use scipad_eval::odometry::Alignment;
use scipad_eval::protocol::Protocol;
use scipad_eval::report::write_report;
use scipad_train::config::BackendKind;
use scipad_train::evaluate::{
    evaluate_checkpoint, evaluate_depth_files, evaluate_odometry_files, export_ground_truth,
    read_raw_split_file, resolve_split, CheckpointEvalOptions, GroundTruth, VeloDepth,
    DEFAULT_EVAL_BATCH,
};
use scipad_train::infer::checkpoint_report_inputs;
use scipad_train::model::DepthBranch;

/// Evaluate depth and odometry on KITTI (and the synthetic set) as the reference scripts do.
#[derive(Parser, Debug)]
#[command(name = "scipad-eval", version)]
struct Args {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand, Debug)]
enum Command {
    /// Score scaled disparities (Monodepth2's `disp.npy`, (N, h, w) float32) against ground truth.
    Depth {
        /// The predictions: an (N, h, w) float32 `.npy` of scaled disparities.
        #[arg(long)]
        pred: PathBuf,
        /// `gt_depths.npz` (eigen, benchmark), or for make3d the Test134 root / a folder of
        /// `depth*.mat` files (sorted by name).
        #[arg(long)]
        gt: PathBuf,
        /// eigen (Garg crop, 1e-3 < gt < 80), benchmark (improved GT, gt > 0) or make3d.
        #[arg(long, default_value = "eigen")]
        protocol: Protocol,
        /// No per-image median scaling (stereo or metric models).
        #[arg(long)]
        no_median: bool,
        /// Also write the report as JSON.
        #[arg(long)]
        json: Option<PathBuf>,
    },
    /// KITTI odometry metrics (devkit segment errors, ATE, RPE, snippet ATE) of a trajectory.
    Odom {
        /// Predicted KITTI pose file (12 numbers a line, camera-to-world).
        #[arg(long)]
        pred: PathBuf,
        /// Ground-truth KITTI pose file, frame for frame.
        #[arg(long)]
        gt: PathBuf,
        /// How the prediction is aligned first: 7dof, 6dof, scale or none.
        #[arg(long, default_value = "7dof")]
        align: Alignment,
        #[arg(long)]
        json: Option<PathBuf>,
    },
    /// Write `gt_depths.npz` for a KITTI Raw split, as Monodepth2's export_gt_depth.py.
    ExportGt {
        /// The KITTI Raw root (date folders).
        #[arg(long)]
        data: String,
        /// eigen (Velodyne projected by generate_depth_map) or eigen_benchmark (improved PNGs).
        #[arg(long, value_enum)]
        split: GtSplit,
        /// The split file (`DATE/DRIVE FRAME SIDE` lines).
        #[arg(long)]
        split_file: PathBuf,
        /// Output `.npz`.
        #[arg(long)]
        out: PathBuf,
        /// eigen: the value stored per point: velodyne-x (export_gt_depth.py's vel_depth=True)
        /// or camera-z.
        #[arg(long, default_value = "velodyne-x")]
        velo_depth: VeloDepth,
    },
    /// Run a checkpoint over a split and score depth (Eigen protocol) and odometry.
    Checkpoint {
        /// Checkpoint folder (model.bpk + config.toml; its manifest.json is verified when
        /// present), e.g. a local store's runs/RUN/checkpoints/STEP.
        #[arg(long, required_unless_present = "store")]
        ckpt: Option<PathBuf>,
        /// Or a checkpoint store (folder, file://, s3://bucket/prefix; S3 settings from the
        /// AWS_* variables) with --run and --step: the checkpoint is verified against its
        /// manifest (S3: downloaded to a temporary folder first).
        #[arg(long, conflicts_with = "ckpt", requires = "run")]
        store: Option<String>,
        /// Run name in --store.
        #[arg(long)]
        run: Option<String>,
        /// Step in --store, or `latest` (the newest that verifies).
        #[arg(long, default_value = "latest")]
        step: scipad_train::checkpoint::StepChoice,
        /// Dataset root: KITTI Raw, KITTI Odometry, or the synthetic set [default: the
        /// checkpoint's data.path].
        #[arg(long)]
        data: Option<String>,
        /// Split file to evaluate on.
        #[arg(long, conflicts_with = "split")]
        split_file: Option<PathBuf>,
        /// Split name: `<data>/splits/NAME/test_files.txt` (else `splits/NAME/...` here), or
        /// `make3d`: Make3D Test134 zero-shot (--data is its root).
        #[arg(long)]
        split: Option<String>,
        /// flex, ndarray, cuda or wgpu [default: the checkpoint's run.backend].
        #[arg(long)]
        backend: Option<String>,
        /// depth, odom or both.
        #[arg(long, value_enum, default_value = "both")]
        kind: Kind,
        /// Depth ground truth: eigen (Velodyne), benchmark (proj_depth PNGs) or make3d
        /// (--data is a Make3D root with Test134/ and Gridlaserdata/; same as --split make3d).
        #[arg(long, default_value = "eigen")]
        protocol: Protocol,
        #[arg(long)]
        no_median: bool,
        /// eigen: velodyne-x (as export_gt_depth.py) or camera-z.
        #[arg(long, default_value = "velodyne-x")]
        velo_depth: VeloDepth,
        /// Trajectory alignment: 7dof, 6dof, scale or none.
        #[arg(long, default_value = "7dof")]
        align: Alignment,
        /// Where disp.npy and the trajectories go [default: <ckpt>/eval].
        #[arg(long)]
        out: Option<PathBuf>,
        /// Frames per forward pass.
        #[arg(long, default_value_t = DEFAULT_EVAL_BATCH)]
        batch_size: usize,
        /// Score the single-frame DepthNet (the teacher) of a multi-frame checkpoint instead
        /// of its multi-frame student.
        #[arg(long)]
        teacher: bool,
        /// Skip the check of a wgpu/cuda backend against the CPU on a test pair before
        /// scoring (burn's fusion can compute wrong values without an error).
        #[arg(long)]
        no_backend_check: bool,
        #[arg(long)]
        json: Option<PathBuf>,
        /// Also write report.html + report.md (tables, depth samples beside their input and
        /// error map, trajectories over the ground truth) into the --out folder.
        #[arg(long)]
        report: bool,
        /// Depth samples shown in the report.
        #[arg(long, default_value_t = 4)]
        report_samples: usize,
    },
    /// The evaluation service: evaluate every committed checkpoint of a store once (results
    /// and report in its eval/ folder, the run's eval_index.json updated), then poll.
    Watch {
        /// Checkpoint store (folder, file://, s3://bucket/prefix with the AWS_* variables).
        #[arg(long)]
        store: String,
        /// Only this run [default: every run under runs/].
        #[arg(long)]
        run: Option<String>,
        /// Dataset root: KITTI Raw, KITTI Odometry, or the synthetic set.
        #[arg(long)]
        data: String,
        /// Split file to evaluate on.
        #[arg(long, conflicts_with = "split")]
        split_file: Option<PathBuf>,
        /// Split name: `<data>/splits/NAME/test_files.txt` (else `splits/NAME/...` here).
        #[arg(long)]
        split: Option<String>,
        /// depth, odom or both.
        #[arg(long, value_enum, default_value = "both")]
        kind: Kind,
        /// flex, ndarray, cuda or wgpu [default: each checkpoint's run.backend].
        #[arg(long)]
        backend: Option<String>,
        #[arg(long, default_value = "eigen")]
        protocol: Protocol,
        #[arg(long)]
        no_median: bool,
        #[arg(long, default_value = "velodyne-x")]
        velo_depth: VeloDepth,
        #[arg(long, default_value = "7dof")]
        align: Alignment,
        #[arg(long, default_value_t = DEFAULT_EVAL_BATCH)]
        batch_size: usize,
        /// Score the single-frame teacher of multi-frame checkpoints, not the student.
        #[arg(long)]
        teacher: bool,
        /// Skip the check of a wgpu/cuda backend against the CPU on a test pair before
        /// scoring (burn's fusion can compute wrong values without an error).
        #[arg(long)]
        no_backend_check: bool,
        /// Seconds between listings of the store.
        #[arg(long, default_value_t = 30.0)]
        poll_interval: f64,
        /// Evaluate what exists now, then exit.
        #[arg(long)]
        once: bool,
        /// Also write report.html + report.md with this many depth samples.
        #[arg(long)]
        report: bool,
        #[arg(long, default_value_t = 4)]
        report_samples: usize,
        /// Best-N retention: keep the N best checkpoints by --metric (and the newest).
        #[arg(long, requires = "metric")]
        keep_best: Option<usize>,
        /// Metric of --keep-best, as in results.json (e.g. eigen/abs_rel; a1..a3 are
        /// better high, others low).
        #[arg(long, requires = "keep_best")]
        metric: Option<String>,
        /// Serve Prometheus metrics on http://ADDR/metrics (e.g. 127.0.0.1:9402; port 0 =
        /// any free port; the address is printed on stdout) [default: off].
        #[arg(long, value_name = "ADDR")]
        metrics: Option<std::net::SocketAddr>,
        /// File holding the run's token: /metrics then needs it (`Authorization: Bearer
        /// TOKEN`, or as an HTTP Basic password). Without one, --metrics must be a loopback
        /// address.
        #[arg(long, env = "SCIPAD_AUTH_TOKEN_FILE", value_name = "PATH")]
        auth_token_file: Option<PathBuf>,
        /// Log format on stderr: human or json; levels from RUST_LOG (default info).
        #[arg(long, default_value = "human")]
        log_format: String,
    },
}

#[derive(Clone, Copy, Debug, ValueEnum)]
enum GtSplit {
    Eigen,
    #[value(name = "eigen_benchmark", alias = "benchmark")]
    EigenBenchmark,
}

#[derive(Clone, Copy, Debug, PartialEq, ValueEnum)]
enum Kind {
    Depth,
    Odom,
    Both,
}

fn write_json(path: &Option<PathBuf>, json: &str) -> anyhow::Result<()> {
    if let Some(p) = path {
        std::fs::write(p, json).with_context(|| format!("cannot write {}", p.display()))?;
        eprintln!("report written to {}", p.display());
    }
    Ok(())
}

fn run(args: Args) -> anyhow::Result<()> {
    match args.command {
        Command::Depth {
            pred,
            gt,
            protocol,
            no_median,
            json,
        } => {
            let report = evaluate_depth_files(&pred, &gt, protocol, !no_median)?;
            println!(
                "{} images, protocol {protocol}{}",
                report.images,
                if no_median { "" } else { ", median scaling" }
            );
            print!("{}", report.format_table());
            write_json(&json, &report.to_json())
        }
        Command::Odom {
            pred,
            gt,
            align,
            json,
        } => {
            let report = evaluate_odometry_files(&pred, &gt, align)?;
            print!("{}", report.format_table());
            write_json(
                &json,
                &serde_json::to_string_pretty(&report).expect("a report serialises"),
            )
        }
        Command::ExportGt {
            data,
            split,
            split_file,
            out,
            velo_depth,
        } => {
            let lines = read_raw_split_file(&split_file)?;
            let kind = match split {
                GtSplit::Eigen => GroundTruth::Velodyne(velo_depth),
                GtSplit::EigenBenchmark => GroundTruth::Improved,
            };
            let source = open_source(&data, None)?;
            let maps = export_ground_truth(source.as_ref(), &lines, kind)?;
            write_gt_depths_npz(&out, &maps)?;
            let valid: usize = maps
                .iter()
                .map(|m| m.data.iter().filter(|&&d| d > 0.0).count())
                .sum();
            let sizes = match (maps.first(), maps.last()) {
                (Some(a), Some(b)) => {
                    format!("{}x{} .. {}x{}", a.height, a.width, b.height, b.width)
                }
                _ => "-".into(),
            };
            println!(
                "{} ground-truth maps ({sizes}), {valid} valid pixels, written to {}",
                maps.len(),
                out.display()
            );
            Ok(())
        }
        Command::Checkpoint {
            ckpt,
            store,
            run,
            step,
            data,
            split_file,
            split,
            backend,
            kind,
            protocol,
            no_median,
            velo_depth,
            align,
            out,
            batch_size,
            teacher,
            no_backend_check,
            json,
            report: with_report,
            report_samples,
        } => {
            let ckpt = match (ckpt, store) {
                (Some(dir), _) => dir,
                (None, Some(url)) => {
                    let run = run.context("--store needs --run")?;
                    let scratch =
                        std::env::temp_dir().join(format!("scipad-eval-{}", std::process::id()));
                    let options = scipad_store::StoreOptions::default();
                    let (dir, step) = scipad_train::checkpoint::checkpoint_folder(
                        &url, &options, &run, &step, &scratch,
                    )?;
                    eprintln!("checkpoint {url} run {run} step {step}: {}", dir.display());
                    dir
                }
                (None, None) => anyhow::bail!("give --ckpt DIR or --store URL --run NAME"),
            };
            let data = match data {
                Some(d) => d,
                None => checkpoint_data_path(&ckpt)?,
            };
            // `--split make3d` (or `--protocol make3d`): a Make3D root, no KITTI split file.
            let make3d = protocol == Protocol::Make3d || split.as_deref() == Some("make3d");
            let (split, protocol, kind) = if make3d {
                if kind == Kind::Odom {
                    anyhow::bail!("--split make3d: Make3D has depth only, not --kind odom");
                }
                if split_file.is_some() {
                    anyhow::bail!("--split make3d reads <data>/Test134; drop --split-file");
                }
                (
                    Path::new(&data).join("Test134"),
                    Protocol::Make3d,
                    Kind::Depth,
                )
            } else {
                let split = resolve_split(&data, split_file.as_deref(), split.as_deref())?;
                (split, protocol, kind)
            };
            let backend = backend.as_deref().map(BackendKind::parse).transpose()?;
            let opts = CheckpointEvalOptions {
                out: out.unwrap_or_else(|| ckpt.join("eval")),
                checkpoint: ckpt,
                data,
                split,
                backend,
                depth: kind != Kind::Odom,
                odometry: kind != Kind::Depth,
                protocol,
                median_scaling: !no_median,
                velo_depth,
                align,
                batch_size,
                depth_branch: depth_branch(teacher),
                backend_check: !no_backend_check,
            };
            let report = evaluate_checkpoint(&opts, &mut |m| eprintln!("{m}"))?;
            print!("{}", report.format_table());
            write_json(&json, &report.to_json())?;
            if with_report {
                let inputs = checkpoint_report_inputs(&opts, &report, report_samples)?;
                let path = write_report(&opts.out, &inputs)?;
                println!("report written to {}", path.display());
            }
            Ok(())
        }
        Command::Watch {
            store,
            run,
            data,
            split_file,
            split,
            kind,
            backend,
            protocol,
            no_median,
            velo_depth,
            align,
            batch_size,
            teacher,
            no_backend_check,
            poll_interval,
            once,
            report,
            report_samples,
            keep_best,
            metric,
            metrics,
            auth_token_file,
            log_format,
        } => {
            let format: scipad_telemetry::LogFormat =
                log_format.parse().map_err(anyhow::Error::msg)?;
            scipad_telemetry::init_logging(format);
            // Registered before serving, so the first scrape lists every family.
            let _ = scipad_telemetry::metrics::eval();
            let _server = match metrics {
                Some(a) => {
                    let access = match &auth_token_file {
                        Some(p) => scipad_dist::security::AuthToken::from_file(p)?.http_access(),
                        None => scipad_telemetry::HttpAccess::Open,
                    };
                    let s = scipad_telemetry::BackgroundServer::start(a, &access)?;
                    println!("scipad-eval: metrics on http://{}/metrics", s.address);
                    Some(s)
                }
                None => None,
            };
            let split = resolve_split(&data, split_file.as_deref(), split.as_deref())?;
            let backend = backend.as_deref().map(BackendKind::parse).transpose()?;
            anyhow::ensure!(
                poll_interval.is_finite() && poll_interval >= 0.0,
                "--poll-interval must be a number of seconds"
            );
            let keep_best = match (keep_best, metric) {
                (Some(n), Some(metric)) => Some(scipad_store::KeepBest {
                    n,
                    goal: scipad_train::watch::metric_goal(&metric),
                    metric,
                }),
                _ => None,
            };
            let opts = scipad_train::watch::WatchOptions {
                store,
                store_options: scipad_store::StoreOptions::default(),
                run,
                data,
                split,
                depth: kind != Kind::Odom,
                odometry: kind != Kind::Depth,
                backend,
                protocol,
                median_scaling: !no_median,
                velo_depth,
                align,
                batch_size,
                depth_branch: depth_branch(teacher),
                backend_check: !no_backend_check,
                report_samples: report.then_some(report_samples),
                poll_interval: std::time::Duration::from_secs_f64(poll_interval),
                once,
                keep_best,
                scratch: std::env::temp_dir().join("scipad-eval-watch"),
            };
            let s = scipad_train::watch::watch(&opts)?;
            for k in &s.skipped {
                println!("skipped {} (step {}): {}", k.location, k.step, k.reason);
            }
            println!(
                "{} evaluated, {} already evaluated, {} skipped, {} deleted by retention",
                s.evaluated.len(),
                s.already_evaluated,
                s.skipped.len(),
                s.deleted.len()
            );
            Ok(())
        }
    }
}

/// The checkpoint's `data.path`, for a run without `--data`.
fn checkpoint_data_path(ckpt: &Path) -> anyhow::Result<String> {
    let path = ckpt.join("config.toml");
    let text = std::fs::read_to_string(&path)
        .with_context(|| format!("cannot read {}", path.display()))?;
    let config = scipad_train::TrainConfig::from_toml_str(&text, &path.display().to_string())?;
    anyhow::ensure!(
        !config.data.path.is_empty(),
        "{}: data.path is empty; give --data DIR",
        path.display()
    );
    Ok(config.data.path)
}

/// The error and its causes, each cause only where the message does not already hold it.
fn message(e: &anyhow::Error) -> String {
    let mut msg = e.to_string();
    for cause in e.chain().skip(1) {
        let c = cause.to_string();
        if !msg.contains(&c) {
            msg.push_str(": ");
            msg.push_str(&c);
        }
    }
    msg
}

fn main() -> std::process::ExitCode {
    let args = Args::parse();
    match run(args) {
        Ok(()) => std::process::ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("scipad-eval: error: {}", message(&e));
            std::process::ExitCode::FAILURE
        }
    }
}

/// `--teacher`: the single-frame DepthNet of a multi-frame checkpoint.
fn depth_branch(teacher: bool) -> DepthBranch {
    if teacher {
        DepthBranch::Teacher
    } else {
        DepthBranch::Student
    }
}
