//! `scipad`: the command line. A thin layer of argument parsing over the crates.

use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::Instant;

use anyhow::{bail, Context, Result};
use clap::{Parser, Subcommand, ValueEnum};
use indicatif::{ProgressBar, ProgressStyle};
use scipad_data::dataset::{open_dataset, DatasetKind, DatasetOptions, IntrinsicsChoice};
use scipad_data::snippet::{SnippetLoader, SnippetOptions};
use scipad_synth::{Preset, SynthOptions, Trajectory};

mod quickstart;

#[derive(Parser)]
#[command(
    name = "scipad",
    version,
    about = "Train SCIPaD (self-supervised depth and pose) at scale"
)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// The whole product on one machine: renders the synthetic KITTI-layout dataset (or
    /// takes --kitti PATH), starts the coordinator, the workers and the evaluation service as
    /// separate processes on loopback, trains, evaluates the final checkpoint and prints the
    /// metrics table and the report's path. The coordinator's status page and metrics are
    /// served meanwhile on a printed URL (--status; --linger keeps them up after the table).
    /// Ctrl-C stops every service; running it again resumes the run.
    Quickstart(quickstart::QuickstartArgs),
    /// Render a synthetic dataset in the KITTI Raw and KITTI Odometry layouts.
    Synth(SynthArgs),
    /// Open a dataset (KITTI Raw, KITTI Odometry, own frames; a folder or an s3:// URL),
    /// load a few training snippets through the full pipeline and summarise it.
    Inspect {
        /// Dataset root folder or object-store URL.
        location: String,
        /// Split file (KITTI kinds); default: every frame with both neighbours.
        #[arg(long)]
        split: Option<PathBuf>,
        /// Dataset kind; default: detected from the folder's contents.
        #[arg(long, value_enum)]
        kind: Option<KindArg>,
        /// Use the calibration's intrinsics instead of Monodepth2's normalised K.
        #[arg(long)]
        calib_intrinsics: bool,
        /// Training size HEIGHTxWIDTH.
        #[arg(long, default_value = "192x640")]
        size: String,
        /// How many snippets to load through decode, resize and augmentation.
        #[arg(long, default_value_t = 4)]
        samples: usize,
        /// Local cache folder for object-store datasets.
        #[arg(long)]
        cache: Option<PathBuf>,
    },
    /// Parameter counts per network (trainable and frozen) next to the reference architecture's.
    Params {
        #[arg(long, value_enum, default_value = "full")]
        size: SizeArg,
    },
    /// Depth (and with --trajectory the camera path) of an image or a folder of frames with a
    /// trained checkpoint: `<out>/<name>_disp.png` (magma, as Monodepth2's test_simple.py),
    /// `<name>_disp.npy` with --npy, `<out>/trajectory.txt` (KITTI poses) with --trajectory.
    Infer(InferArgs),
}

#[derive(clap::Args)]
struct InferArgs {
    /// Checkpoint folder (model.bpk + config.toml).
    #[arg(long)]
    ckpt: PathBuf,
    /// An image file (PNG/JPEG) or a folder of frames (sorted by name, numbers as numbers).
    #[arg(long)]
    input: PathBuf,
    /// Output folder [default: the input's folder, or the input folder itself].
    #[arg(long)]
    out: Option<PathBuf>,
    /// Also write the scaled disparity as `<name>_disp.npy` ((1, H, W) float32, input size).
    #[arg(long)]
    npy: bool,
    /// flex, ndarray, cuda or wgpu [default: the checkpoint's run.backend].
    #[arg(long)]
    backend: Option<String>,
    /// Run the PoseNet over consecutive frames and write `<out>/trajectory.txt` (folder input;
    /// intrinsics from `<input>/intrinsics.json`, else Monodepth2's KITTI K).
    #[arg(long)]
    trajectory: bool,
    /// Frames per forward pass.
    #[arg(long, default_value_t = scipad_train::evaluate::DEFAULT_EVAL_BATCH)]
    batch_size: usize,
    /// Depth from the single-frame DepthNet (the teacher) of a multi-frame checkpoint; by
    /// default its multi-frame student matches each frame against the one before it.
    #[arg(long)]
    teacher: bool,
}

#[derive(clap::Args)]
struct SynthArgs {
    /// Output folder.
    #[arg(long)]
    out: PathBuf,
    /// Image size preset: tiny (160x48), small (320x96), medium (640x192), kitti (1242x375).
    #[arg(long, default_value = "tiny")]
    preset: String,
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Number of drives (each also written as one odometry sequence).
    #[arg(long, default_value_t = 2)]
    drives: usize,
    /// Frames per drive.
    #[arg(long, default_value_t = 20)]
    frames: usize,
    /// Follow a real KITTI Odometry trajectory: `DIR:SEQ[:START]` with DIR holding `NN.txt`
    /// pose files (e.g. ../shared/data/kitti/poses:9). Default: generated paths.
    #[arg(long)]
    kitti_poses: Option<String>,
    /// Rendering threads (default: all cores).
    #[arg(long)]
    threads: Option<usize>,
}

#[derive(Clone, Copy, ValueEnum)]
enum KindArg {
    Raw,
    Odometry,
    Own,
}

#[derive(Clone, Copy, ValueEnum)]
enum SizeArg {
    Full,
    Tiny,
}

fn main() -> std::process::ExitCode {
    tracing_subscriber::fmt()
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_default_env().unwrap_or_else(|_| {
                tracing_subscriber::EnvFilter::new(scipad_telemetry::logging::DEFAULT_FILTER)
            }),
        )
        .with_writer(std::io::stderr)
        .init();
    match run(Cli::parse()) {
        Ok(()) => std::process::ExitCode::SUCCESS,
        Err(e) if e.is::<quickstart::Interrupted>() => {
            std::process::ExitCode::from(quickstart::EXIT_INTERRUPTED)
        }
        Err(e) => {
            eprintln!("scipad: error: {e:#}");
            std::process::ExitCode::FAILURE
        }
    }
}

fn run(cli: Cli) -> Result<()> {
    match cli.command {
        Command::Quickstart(args) => quickstart::run(&args),
        Command::Synth(args) => synth(&args).map(|_| ()),
        Command::Inspect {
            location,
            split,
            kind,
            calib_intrinsics,
            size,
            samples,
            cache,
        } => {
            let options = DatasetOptions {
                kind: kind.map(|k| match k {
                    KindArg::Raw => DatasetKind::KittiRaw,
                    KindArg::Odometry => DatasetKind::KittiOdometry,
                    KindArg::Own => DatasetKind::OwnFrames,
                }),
                split,
                intrinsics: if calib_intrinsics {
                    IntrinsicsChoice::Calibration
                } else {
                    IntrinsicsChoice::Monodepth2
                },
                cache_dir: cache,
                ..DatasetOptions::default()
            };
            let (height, width) = parse_size(&size)?;
            inspect(&location, &options, height, width, samples)
        }
        Command::Params { size } => {
            let size = match size {
                SizeArg::Full => scipad_model::resnet::ModelSize::Full,
                SizeArg::Tiny => scipad_model::resnet::ModelSize::Tiny,
            };
            print!("{}", scipad_model::params::parameter_report(size));
            Ok(())
        }
        Command::Infer(args) => infer(args),
    }
}

fn infer(args: InferArgs) -> Result<()> {
    let out = match args.out {
        Some(o) => o,
        None if args.input.is_dir() => args.input.clone(),
        None => args
            .input
            .parent()
            .map(Path::to_path_buf)
            .unwrap_or_default(),
    };
    let backend = args
        .backend
        .as_deref()
        .map(scipad_train::config::BackendKind::parse)
        .transpose()?;
    let opts = scipad_train::infer::InferOptions {
        checkpoint: args.ckpt,
        input: args.input,
        out,
        npy: args.npy,
        backend,
        trajectory: args.trajectory,
        batch_size: args.batch_size,
        depth_branch: if args.teacher {
            scipad_train::model::DepthBranch::Teacher
        } else {
            scipad_train::model::DepthBranch::Student
        },
    };
    let summary = scipad_train::infer::run_infer(&opts, &mut |m| eprintln!("{m}"))?;
    for f in &summary.frames {
        println!(
            "{} ({}x{}) -> {}",
            f.input.display(),
            f.width,
            f.height,
            f.png.display()
        );
    }
    if let Some(t) = &summary.trajectory {
        println!(
            "trajectory: {} ({} poses)",
            t.display(),
            summary.frames.len()
        );
        if let Some(k) = &summary.intrinsics {
            println!("intrinsics: {k}");
        }
    }
    Ok(())
}

fn parse_size(s: &str) -> Result<(u32, u32)> {
    let (h, w) = s
        .split_once('x')
        .with_context(|| format!("--size `{s}`: expected HEIGHTxWIDTH, e.g. 192x640"))?;
    let parse = |v: &str| {
        v.trim()
            .parse::<u32>()
            .with_context(|| format!("--size `{s}`: `{v}` is not a number"))
    };
    Ok((parse(h)?, parse(w)?))
}

fn synth(args: &SynthArgs) -> Result<scipad_synth::SynthSummary> {
    let preset: Preset = args
        .preset
        .parse()
        .map_err(|e| anyhow::anyhow!("--preset: {e}"))?;
    let trajectory = match &args.kitti_poses {
        None => Trajectory::Generated,
        Some(spec) => {
            let mut parts = spec.rsplitn(3, ':').collect::<Vec<_>>();
            parts.reverse();
            let (dir, seq, start) = match parts.as_slice() {
                [dir, seq] => (*dir, *seq, "0"),
                [dir, seq, start] => (*dir, *seq, *start),
                _ => bail!("--kitti-poses `{spec}`: expected DIR:SEQ[:START]"),
            };
            Trajectory::Kitti {
                poses_dir: PathBuf::from(dir),
                sequence: seq
                    .parse()
                    .with_context(|| format!("--kitti-poses: bad sequence `{seq}`"))?,
                start: start
                    .parse()
                    .with_context(|| format!("--kitti-poses: bad start `{start}`"))?,
                step: 1,
            }
        }
    };
    let opts = SynthOptions {
        preset,
        seed: args.seed,
        drives: args.drives,
        frames_per_drive: args.frames,
        trajectory,
        threads: args.threads,
        ..SynthOptions::new(&args.out)
    };
    let total = opts.drives * opts.frames_per_drive;
    let bar = ProgressBar::new(total as u64).with_style(
        ProgressStyle::with_template(
            "rendering {bar:40} {pos}/{len} frames {elapsed_precise} eta {eta}",
        )
        .expect("static template"),
    );
    let summary = scipad_synth::generate(&opts, &|done, _| bar.set_position(done as u64))
        .with_context(|| format!("generating the synthetic dataset in {}", args.out.display()))?;
    bar.finish_and_clear();
    println!("{summary}");
    Ok(summary)
}

fn inspect(
    location: &str,
    options: &DatasetOptions,
    height: u32,
    width: u32,
    samples: usize,
) -> Result<()> {
    let dataset =
        open_dataset(location, options).with_context(|| format!("opening dataset {location}"))?;
    let dataset: Arc<dyn scipad_data::dataset::Dataset> = Arc::from(dataset);
    println!("{}", dataset.describe());
    println!("snippets: {}", dataset.len());
    if dataset.is_empty() {
        bail!("{location}: the dataset has no snippets");
    }
    let loader = SnippetLoader::new(
        dataset.clone(),
        SnippetOptions {
            height,
            width,
            augment: true,
            seed: 0,
        },
    )?;
    let n = samples.min(loader.len());
    let start = Instant::now();
    for i in 0..n {
        // Spread the probes over the dataset so every drive/sequence tends to be touched.
        let index = i * loader.len() / n;
        let s = loader.load(index)?;
        let k = s.k;
        println!(
            "  sample {index:>6} {:<48} frames {} x {}x{}  fx {:.1} fy {:.1} cx {:.1} cy {:.1}  flip {}  jitter {}",
            s.id,
            s.frames.len(),
            s.frames[0].width,
            s.frames[0].height,
            k[0][0],
            k[1][1],
            k[0][2],
            k[1][2],
            s.flipped,
            s.jitter.is_some()
        );
    }
    let secs = start.elapsed().as_secs_f64();
    println!(
        "loaded {n} snippets (read, decode, resize, augment) in {:.1} ms",
        secs * 1e3
    );
    Ok(())
}
