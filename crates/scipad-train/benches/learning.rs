//! The learning benchmark: train on the synthetic KITTI-layout set and measure depth and pose
//! against its ground truth, for any PoseNet setting, everything else equal.
//!
//! ```text
//! cargo bench -p scipad-train --bench learning -- [--backend flex|cuda|...] \
//!     [--pose scipad|baseline] [--unfrozen] [--depth single|manydepth] [--size full|tiny] \
//!     [--height 64] [--width 192] \
//!     [--batch 8] [--steps 2000] [--lr 1e-4] [--eval-every 250] [--drives 4] [--frames 60] \
//!     [--seed 0] [--precision f32|bf16|f16] [--texture rich|smooth] [--eval-backend NAME] \
//!     [--json FILE] [--state DIR] [--sets DIR] [--set KEY=VALUE ...]
//! ```
//! `--set` overrides one configuration key after the bench's own (the same syntax as
//! scipad-worker's `--set`), e.g. `--set loss.triplet_weight=0` to switch off one part of
//! the framework's objective.
//! `--state DIR` saves the weights, Adam's state and the curve so far at every evaluation
//! and, when DIR holds them, goes on from there: one curve over several of the GPU
//! machine's 10-minute calls. The same arguments must be given again (the batches of the
//! steps done are skipped); the rendered set is kept in DIR/set-… and reused.
//! `--eval-backend` (default: the training backend) scores a copy of the weights on another
//! backend: `flex` while CUDA inference is in doubt (BENCHMARKS.md, session 13).
//! The dataset is rendered at the training size (no resize), with the synthetic set's default
//! rich textures (`--texture smooth` for the band-limited ones, which at 64x192 hardly
//! constrain depth per pixel: scipad-train's tests/depth_signal.rs), trained on
//! `splits/synth/train_files.txt` with augmentation, evaluated on `test_files.txt`:
//! - depth: Monodepth2's errors after per-image median scaling (no crop; 1e-3 < gt < 80 m);
//! - pose: for each test snippet the predicted 0 → +1 motion against the ground truth
//!   (`poses_cam2.txt`): translation error after a per-snippet least-squares scale (metres)
//!   and rotation error (degrees). This is not KITTI's odometry metric (issue 5 adds that).
//!
//! `--depth manydepth` trains SCIPaD's framework (ManyDepth's multi-frame student beside the
//! single-frame teacher, `loss.preset = scipad_release`, the triplet loss on the synthetic
//! set's semantic labels) and scores both networks at every
//! evaluation (`abs_rel` etc. for the student, `teacher_abs_rel` etc. for the teacher, on
//! the same test frames); `--depth single` trains the DepthNet alone with Monodepth2's
//! objective. The test frames are those with a frame −1 and a frame +1.
//!
//! Every network starts from random weights (no ImageNet file here): never compare the
//! numbers with the paper's.

use std::path::{Path, PathBuf};
use std::time::Instant;

use burn::module::Module;
use burn::tensor::{Tensor, TensorData};
use scipad_data::dataset::{open_dataset, DatasetOptions, IntrinsicsChoice, MissingNeighbour};
use scipad_data::snippet::{Sample, SnippetLoader, SnippetOptions};
use scipad_geometry::pose::transformation_from_parameters;
use scipad_model::pose_scipad::{ScipadPoseInput, SourceFrame};
use scipad_synth::output::poses_cam2_path;
use scipad_synth::{generate, SynthOptions, Texture};
use scipad_train::backend::open_device;
use scipad_train::batch::invert_4x4;
use scipad_train::batch_source::{BatchSource, SourcePlan};
use scipad_train::config::BackendKind;
use scipad_train::model::{build_model, copy_weights, DepthBranch, PoseNet, ScipadModel};
use scipad_train::probe::depth_errors;
use scipad_train::sampler::epoch_batches;
use scipad_train::trainer::{open_training_data, Trainer};
use scipad_train::{TrainConfig, TrainError};

type M4 = [[f32; 4]; 4];

/// Makes sure the rendered set `set` exists: renders it into `partial` and renames it when
/// whole, unless another process is rendering it already (its `partial` holds an `owner`
/// file with its pid), in which case this one waits for it. A partial whose owner is gone
/// (a call cut off mid-render) is removed and rendered again.
fn shared_set(set: &Path, partial: &Path, render: &dyn Fn(&Path)) {
    loop {
        if set.is_dir() {
            eprintln!("reusing the synthetic set in {}", set.display());
            return;
        }
        match std::fs::create_dir(partial) {
            Ok(()) => {
                std::fs::write(partial.join("owner"), std::process::id().to_string())
                    .expect("--sets: cannot write the render's owner file");
                render(partial);
                // The owner file goes with the rename, so a waiter never sees an ownerless
                // partial that is about to become the set.
                std::fs::rename(partial, set)
                    .expect("--sets: cannot move the rendered set into place");
                let _ = std::fs::remove_file(set.join("owner"));
                return;
            }
            Err(e) if e.kind() == std::io::ErrorKind::AlreadyExists => {
                // The owner file is written just after the folder: give it a moment.
                std::thread::sleep(std::time::Duration::from_secs(1));
                let owner = || std::fs::read_to_string(partial.join("owner")).ok();
                let alive = |pid: &str| Path::new("/proc").join(pid.trim()).exists();
                match owner() {
                    Some(pid) if alive(&pid) => {
                        eprintln!(
                            "waiting for process {} to render {}",
                            pid.trim(),
                            set.display()
                        );
                        while !set.is_dir() && owner().is_some_and(|p| alive(&p)) {
                            std::thread::sleep(std::time::Duration::from_secs(2));
                        }
                    }
                    // No owner file a second later, or a dead owner: a stale partial.
                    _ if !set.is_dir() => {
                        let _ = std::fs::remove_dir_all(partial);
                    }
                    _ => {}
                }
            }
            Err(e) => panic!("--sets: cannot create {}: {e}", partial.display()),
        }
    }
}

fn arg<T: std::str::FromStr>(name: &str, default: T) -> T {
    let args: Vec<String> = std::env::args().collect();
    args.iter()
        .position(|a| a == name)
        .and_then(|i| args.get(i + 1))
        .map(|v| {
            v.parse()
                .unwrap_or_else(|_| panic!("{name}: cannot parse {v}"))
        })
        .unwrap_or(default)
}

/// Every value of a repeatable option (`--set KEY=VALUE --set ...`).
fn args_all(name: &str) -> Vec<String> {
    let args: Vec<String> = std::env::args().collect();
    args.windows(2)
        .filter(|w| w[0] == name)
        .map(|w| w[1].clone())
        .collect()
}

fn flag(name: &str) -> bool {
    std::env::args().any(|a| a == name)
}

fn mul(a: &M4, b: &M4) -> M4 {
    let mut c = [[0f32; 4]; 4];
    for r in 0..4 {
        for k in 0..4 {
            c[r][k] = (0..4).map(|i| a[r][i] * b[i][k]).sum();
        }
    }
    c
}

fn read_poses(path: &Path) -> Vec<M4> {
    std::fs::read_to_string(path)
        .unwrap_or_else(|e| panic!("{}: {e}", path.display()))
        .lines()
        .map(|l| {
            let v: Vec<f32> = l
                .split_whitespace()
                .map(|x| x.parse().expect("pose value"))
                .collect();
            let mut m = [[0f32; 4]; 4];
            for r in 0..3 {
                m[r].copy_from_slice(&v[4 * r..4 * r + 4]);
            }
            m[3][3] = 1.0;
            m
        })
        .collect()
}

/// Mean translation error (m, after a least-squares scale) and rotation error (degrees) of
/// the predicted 0 → +1 transform.
fn pose_errors(
    model: &ScipadModel,
    samples: &[Sample],
    root: &Path,
    device: &burn::tensor::Device,
) -> (f64, f64) {
    let (mut t_err, mut r_err) = (0f64, 0f64);
    for s in samples {
        let mut parts = s.id.split_whitespace();
        let folder = parts.next().unwrap();
        let frame: usize = parts.next().unwrap().parse().unwrap();
        let drive: usize = folder.rsplit("drive_").next().unwrap()[..4]
            .parse()
            .unwrap();
        // Folders are numbered from 1 (`drive_0001`), `poses_cam2_path` takes the index.
        let poses = read_poses(&poses_cam2_path(root, drive - 1));
        // Ground truth: T_{+1 <- 0} = inv(T_w_{+1}) · T_w_0.
        let gt = mul(&invert_4x4(&poses[frame + 1]).unwrap(), &poses[frame]);

        let (h, w) = s.size();
        let (h, w) = (h as usize, w as usize);
        let image = |i: usize| {
            Tensor::<4>::from_data(
                TensorData::new(s.frames[i].to_chw_f32(), [1, 3, h, w]),
                device,
            )
        };
        let at = |o: i32| {
            s.offsets
                .iter()
                .position(|&x| x == o)
                .expect("offsets 0 and +1")
        };
        let (f0, f1) = (image(at(0)), image(at(1)));
        let inv = invert_4x4(&s.k).unwrap();
        let inv_k = Tensor::<3>::from_data(
            TensorData::new(
                inv.iter().flatten().copied().collect::<Vec<f32>>(),
                [1, 4, 4],
            ),
            device,
        );
        let pose = match &model.pose {
            PoseNet::Baseline(net) => net.forward_pair(f0, f1).unwrap(),
            PoseNet::Scipad(net) => {
                let disp = model.depth.forward(f0.clone()).unwrap().disp[0].clone();
                let depth0 = model.depth.depth(disp).depth;
                net.forward(ScipadPoseInput {
                    frame0: f0,
                    source: f1,
                    source_frame: SourceFrame::Next,
                    depth0,
                    inv_k,
                })
                .unwrap()
                .pose
            }
        };
        let t = transformation_from_parameters(
            pose.axisangle.reshape([1, 3]),
            pose.translation.reshape([1, 3]),
            false,
        );
        let p: Vec<f32> = t.into_data().iter::<f32>().collect();
        let tp = [p[3] as f64, p[7] as f64, p[11] as f64];
        let tg = [gt[0][3] as f64, gt[1][3] as f64, gt[2][3] as f64];
        let scale = (0..3).map(|i| tp[i] * tg[i]).sum::<f64>()
            / (0..3).map(|i| tp[i] * tp[i]).sum::<f64>().max(1e-12);
        t_err += (0..3)
            .map(|i| (tg[i] - scale * tp[i]).powi(2))
            .sum::<f64>()
            .sqrt();
        // Rotation error: angle of R_gt^T R_pred.
        let trace: f64 = (0..3)
            .map(|i| {
                (0..3)
                    .map(|k| gt[k][i] as f64 * p[4 * k + i] as f64)
                    .sum::<f64>()
            })
            .sum();
        r_err += ((trace - 1.0) / 2.0).clamp(-1.0, 1.0).acos().to_degrees();
    }
    let n = samples.len().max(1) as f64;
    (t_err / n, r_err / n)
}

/// `--state`'s files: the step, skipped steps and seconds; the curve's rows; the weights
/// and the optimiser state as [`Trainer::state_bytes`] gives them.
const STATE_FILE: &str = "state.txt";
const ROWS_FILE: &str = "rows.jsonl";
const MODEL_FILE: &str = "model.bpk";
const OPTIM_FILE: &str = "optim.bpk";
/// The arguments the state was made with: a resume with others is refused.
const ARGS_FILE: &str = "args.txt";

/// This process's arguments, without the program's path and without those a resumed run
/// may change (`--steps`, to go on further; `--log-every`).
fn arguments() -> String {
    let mut kept = Vec::new();
    let mut args = std::env::args().skip(1);
    while let Some(a) = args.next() {
        if a == "--steps" || a == "--log-every" {
            args.next();
        } else {
            kept.push(a);
        }
    }
    kept.join(" ")
}

/// Writes the run's state into `dir`, each file through a temporary name, the state file
/// last (a run cut off mid-save resumes from the previous evaluation).
fn save(trainer: &Trainer, dir: &Path, rows: &[String], seconds: f64) {
    std::fs::create_dir_all(dir).unwrap_or_else(|e| panic!("{}: {e}", dir.display()));
    let (model, optim) = trainer.state_bytes().unwrap_or_else(|e| panic!("{e}"));
    let write = |name: &str, bytes: &[u8]| {
        let tmp = dir.join(format!("{name}.tmp"));
        std::fs::write(&tmp, bytes).unwrap_or_else(|e| panic!("{}: {e}", tmp.display()));
        std::fs::rename(&tmp, dir.join(name)).unwrap_or_else(|e| panic!("{}: {e}", tmp.display()));
    };
    write(ARGS_FILE, arguments().as_bytes());
    write(MODEL_FILE, &model);
    write(OPTIM_FILE, &optim);
    write(ROWS_FILE, rows.join("\n").as_bytes());
    let line = format!("{} {} {seconds:.1}\n", trainer.step, trainer.skipped_steps);
    write(STATE_FILE, line.as_bytes());
}

/// Loads what [`save`] wrote; returns the seconds trained before.
fn resume(trainer: &mut Trainer, dir: &Path, rows: &mut Vec<String>) -> f64 {
    let read = |name: &str| {
        let path = dir.join(name);
        std::fs::read(&path).unwrap_or_else(|e| panic!("{}: {e}", path.display()))
    };
    let before = String::from_utf8(read(ARGS_FILE)).expect("args.txt is text");
    if before != arguments() {
        panic!(
            "{}: the state was made with `{before}`, not `{}`: resume with the same arguments or another --state",
            dir.join(ARGS_FILE).display(),
            arguments()
        );
    }
    let line = String::from_utf8(read(STATE_FILE)).expect("state.txt is text");
    let fields: Vec<&str> = line.split_whitespace().collect();
    let [step, skipped, seconds] = fields[..] else {
        panic!(
            "{}: expected `step skipped seconds`, found `{}`",
            dir.join(STATE_FILE).display(),
            line.trim()
        );
    };
    let parse = |v: &str| -> f64 {
        v.parse()
            .unwrap_or_else(|_| panic!("{}: `{v}` is not a number", dir.join(STATE_FILE).display()))
    };
    trainer
        .restore(
            &read(MODEL_FILE),
            &read(OPTIM_FILE),
            parse(step) as u64,
            &dir.display().to_string(),
        )
        .unwrap_or_else(|e| panic!("{e}"));
    trainer.skipped_steps = parse(skipped) as u64;
    rows.extend(
        String::from_utf8(read(ROWS_FILE))
            .expect("rows.jsonl is text")
            .lines()
            .map(str::to_string),
    );
    parse(seconds)
}

fn main() {
    // The curve's clock (`at N s`) starts after the set is rendered and loaded and the
    // networks are built; this one counts that too, so a log cut off by a time limit says
    // how far the process really got (session 19 misread ~100 s of rendering as a stall).
    let process_started = Instant::now();
    // The trainer's warnings (a skipped step names its non-finite parameters) go to stderr.
    scipad_telemetry::logging::init_logging(scipad_telemetry::logging::LogFormat::Human);
    let backend: String = arg("--backend", "flex".to_string());
    let pose: String = arg("--pose", "scipad".to_string());
    let size: String = arg("--size", "tiny".to_string());
    let (height, width): (u32, u32) = (arg("--height", 64), arg("--width", 192));
    let batch_size: usize = arg("--batch", 8);
    let steps: u64 = arg("--steps", 2000);
    let lr: f64 = arg("--lr", 1e-4);
    let eval_every: u64 = arg("--eval-every", 250);
    let drives: usize = arg("--drives", 4);
    let frames: usize = arg("--frames", 60);
    let seed: u64 = arg("--seed", 0);
    let json: String = arg("--json", String::new());
    let precision: String = arg("--precision", "f32".to_string());
    let unfrozen = flag("--unfrozen");
    let texture: Texture = arg("--texture", Texture::Rich);
    let depth_kind: String = arg("--depth", "single".to_string());
    let eval_backend: String = arg("--eval-backend", backend.clone());
    // A progress line every N steps: a run cut off before its next evaluation (the GPU
    // machine's per-call limit) still shows its step rate and loss.
    let log_every: u64 = arg("--log-every", 10);
    let state_dir: String = arg("--state", String::new());
    let preset = match depth_kind.as_str() {
        "single" => "monodepth2",
        "manydepth" => "scipad_release",
        other => panic!("--depth: `{other}` is not single or manydepth"),
    };

    let render = |root: &Path| {
        let mut synth = SynthOptions::new(root);
        synth.drives = drives;
        synth.frames_per_drive = frames;
        synth.size = Some((width as usize, height as usize));
        synth.seed = seed;
        synth.texture = texture;
        generate(&synth, &|_, _| {}).expect("synthetic set");
    };
    // With --state the set is kept in DIR/set-… and reused by a resumed run: the state pins
    // the arguments the set depends on, and rendering is deterministic, so it is the same
    // set; rendering it again cost ~100 s of every GPU call (session 19). It is rendered
    // into DIR/set-….partial and renamed when whole, so a cut-off render is not reused.
    let (_temp, root): (Option<tempfile::TempDir>, PathBuf) = if state_dir.is_empty() {
        let temp = tempfile::tempdir().expect("temp dir");
        render(temp.path());
        let root = temp.path().to_path_buf();
        (Some(temp), root)
    } else {
        // Named by what it depends on, so other arguments never reuse it. `--sets DIR`
        // (default: the state folder) is where sets are kept; runs started together with
        // the same one render a set once (the first to create its `.partial` folder) and
        // the others wait for it (four renders at once took 210 s of a GPU call, session 21).
        let sets = PathBuf::from(arg("--sets", state_dir.clone()));
        let name = format!("set-{drives}x{frames}-{width}x{height}-seed{seed}-{texture:?}");
        let set = sets.join(&name);
        std::fs::create_dir_all(&sets).expect("--sets: cannot create the folder");
        shared_set(&set, &sets.join(format!("{name}.partial")), &render);
        (None, set)
    };
    let root = root.as_path();

    let base = vec![
        format!("data.path={:?}", root.display().to_string()),
        "data.intrinsics=calibration".to_string(),
        format!("data.height={height}"),
        format!("data.width={width}"),
        format!("model.size={size:?}"),
        format!("model.pose_net={pose:?}"),
        format!("model.unfrozen_flow_backbone={unfrozen}"),
        format!("optim.batch_size={batch_size}"),
        format!("run.backend={backend:?}"),
        format!("run.seed={seed}"),
        format!("run.precision={precision:?}"),
        format!("model.depth={depth_kind:?}"),
        format!("loss.preset={preset:?}"),
        // The synthetic set's class ids feed the framework's triplet loss (SCIPaD's release
        // trains with it); Monodepth2's objective has none.
        format!("data.semantic_labels={}", depth_kind == "manydepth"),
    ];
    let mut train_cfg = base;
    train_cfg.extend(args_all("--set"));
    train_cfg.push(format!(
        "data.split={:?}",
        root.join("splits/synth/train_files.txt")
            .display()
            .to_string()
    ));
    let config = TrainConfig::load(None, &train_cfg).unwrap_or_else(|e| panic!("{e}"));
    let loader = open_training_data(&config).unwrap_or_else(|e| panic!("{e}"));
    // The test split has every frame of the last drive (like Eigen's): evaluate frames 0,
    // +1 (the pose error needs it) and -1 (the student's lookup), dropping the drive's
    // first and last frames.
    let test_dataset = open_dataset(
        &root.display().to_string(),
        &DatasetOptions {
            split: Some(root.join("splits/synth/test_files.txt")),
            offsets: vec![0, 1, -1],
            intrinsics: IntrinsicsChoice::Calibration,
            missing: MissingNeighbour::Skip,
            ..DatasetOptions::default()
        },
    )
    .unwrap_or_else(|e| panic!("{e}"));
    let test_loader = SnippetLoader::new(
        std::sync::Arc::from(test_dataset),
        SnippetOptions {
            height,
            width,
            augment: false,
            seed,
        },
    )
    .unwrap_or_else(|e| panic!("{e}"));
    let test: Vec<Sample> = (0..test_loader.len())
        .map(|i| test_loader.load(i).unwrap())
        .collect();
    let device =
        open_device(BackendKind::parse(&backend).unwrap()).unwrap_or_else(|e| panic!("{e}"));
    let (mut trainer, _) = Trainer::new(config.clone(), &device).unwrap_or_else(|e| panic!("{e}"));
    eprintln!("train {} snippets, test {} snippets, {depth_kind} depth, {pose} PoseNet (unfrozen flow backbone: {unfrozen}), {size}, {height}x{width}, batch {batch_size}, lr {lr}, {texture} textures", loader.len(), test.len());

    let mut rows = Vec::new();
    // Seconds of training before this process (a resumed run's curve goes on counting).
    let mut seconds_before = 0f64;
    let state = (!state_dir.is_empty()).then(|| Path::new(&state_dir).to_path_buf());
    if let Some(dir) = state.as_ref().filter(|d| d.join(STATE_FILE).exists()) {
        seconds_before = resume(&mut trainer, dir, &mut rows);
        eprintln!(
            "resumed from {} at step {} ({seconds_before:.0} s trained before)",
            dir.display(),
            trainer.step
        );
    }
    eprintln!(
        "ready after {:.1} s (synthetic set rendered and loaded, networks built); the curve's clock starts now",
        process_started.elapsed().as_secs_f64()
    );
    let started = Instant::now();
    #[allow(unused_assignments)] // every path through the loop assigns it
    let mut last_loss = f32::NAN;
    // The curve's loss: the mean since the previous evaluation.
    let (mut loss_sum, mut loss_n) = (0f64, 0u64);
    // Another scoring backend: a model built there once, given the trainer's weights at
    // every evaluation.
    let (eval_device, eval_model) = if eval_backend == backend {
        (device.clone(), None)
    } else {
        let d = open_device(BackendKind::parse(&eval_backend).unwrap())
            .unwrap_or_else(|e| panic!("{e}"));
        let (m, _) = build_model(&config.model, &d).unwrap_or_else(|e| panic!("{e}"));
        (d, Some(m))
    };
    let evaluate = |trainer: &Trainer, step: u64, loss: f32, secs: f64| {
        let valid = trainer.model().valid();
        let valid = match &eval_model {
            None => valid,
            Some(m) => copy_weights(&valid, m.clone()).unwrap_or_else(|e| panic!("{e}")),
        };
        let device = &eval_device;
        let errors = |branch| {
            depth_errors(&valid, &test, root, device, branch).unwrap_or_else(|e| panic!("{e}"))
        };
        let d = errors(DepthBranch::Student);
        let teacher = if valid.multi.is_some() {
            let e = errors(DepthBranch::Teacher);
            format!(
                ",\"teacher_abs_rel\":{:.4},\"teacher_sq_rel\":{:.4},\"teacher_rmse\":{:.3},\"teacher_a1\":{:.4}",
                e.abs_rel, e.sq_rel, e.rmse, e.a1
            )
        } else {
            String::new()
        };
        let (t, r) = pose_errors(&valid, &test, root, device);
        // JSON has no NaN: the first row (before any step) has no loss.
        let loss = if loss.is_finite() {
            format!("{loss:.5}")
        } else {
            "null".into()
        };
        let row = format!(
            "{{\"step\":{step},\"loss\":{loss},\"abs_rel\":{:.4},\"sq_rel\":{:.4},\"rmse\":{:.3},\"a1\":{:.4}{teacher},\"t_err_m\":{t:.4},\"r_err_deg\":{r:.4},\"seconds\":{secs:.0}}}",
            d.abs_rel, d.sq_rel, d.rmse, d.a1
        );
        eprintln!("{row}");
        row
    };
    if trainer.step == 0 {
        rows.push(evaluate(&trainer, 0, f32::NAN, 0.0));
    }
    // The trainer's own batch source: loaded on every core, two batches ahead of the step
    // (session 17: this loop, decoding in place, took ~370 ms a step on an H200 where
    // scipad-worker, fed ahead, took 233 ms).
    let n = loader.len();
    let groups = (0u64..)
        .flat_map(move |epoch| {
            epoch_batches(n, seed, epoch, 0, 1, batch_size)
                .into_iter()
                .map(move |g| Ok::<_, TrainError>((epoch, g)))
        })
        .skip(trainer.step as usize);
    let plan = SourcePlan::InProcess {
        loader: loader.clone(),
        threads: 0,
    };
    let mut source = BatchSource::start(plan, groups, 2).unwrap_or_else(|e| panic!("{e}"));
    while trainer.step < steps {
        let (item, _) = source.next_batch().expect("the epochs never end");
        let (_, batch) = item.unwrap_or_else(|e| panic!("{e}"));
        let m = trainer
            .train_step(batch, lr)
            .unwrap_or_else(|e| panic!("{e}"));
        last_loss = m.loss;
        loss_sum += last_loss as f64;
        loss_n += 1;
        if log_every > 0 && trainer.step % log_every == 0 {
            // The terms too: which one moves is what a diverging run needs to show.
            let terms = if let Some(multi) = &trainer.model().multi {
                // The cost volume's range follows the teacher's depth: where its scale goes.
                let bins = multi.depth_bin_tracker();
                format!(
                    " (photometric {:.4}, consistency {:.4}, triplet {:.4}, smoothness {:.4}, automasked {:.3}, multi-frame share {:.3}, depth bins {:.2}-{:.1} m, mean depth student {:.3} / teacher {:.3} m)",
                    m.photometric, m.consistency, m.triplet, m.smoothness, m.automask_fraction, m.multi_frame_fraction, bins.min_depth, bins.max_depth, m.student_depth_mean, m.teacher_depth_mean
                )
            } else {
                format!(
                    " (photometric {:.4}, smoothness {:.5}, automasked {:.3})",
                    m.photometric, m.smoothness, m.automask_fraction
                )
            };
            eprintln!(
                "step {} loss {last_loss:.5}{terms} at {:.1} s ({:.1} s since the process started)",
                trainer.step,
                started.elapsed().as_secs_f64(),
                process_started.elapsed().as_secs_f64()
            );
        }
        if trainer.step % eval_every == 0 || trainer.step == steps {
            let mean = (loss_sum / loss_n as f64) as f32;
            (loss_sum, loss_n) = (0.0, 0);
            let secs = seconds_before + started.elapsed().as_secs_f64();
            rows.push(evaluate(&trainer, trainer.step, mean, secs));
            if let Some(dir) = &state {
                save(&trainer, dir, &rows, secs);
            }
        }
    }
    let summary = format!(
        "{{\"pose\":\"{pose}\",\"depth\":\"{depth_kind}\",\"unfrozen\":{unfrozen},\"backend\":\"{backend}\",\"eval_backend\":\"{eval_backend}\",\"size\":\"{size}\",\"precision\":\"{precision}\",\"texture\":\"{texture}\",\"height\":{height},\"width\":{width},\"batch\":{batch_size},\"lr\":{lr},\"steps\":{steps},\"skipped_steps\":{},\"last_loss\":{last_loss:.5},\"curve\":[{}]}}",
        trainer.skipped_steps,
        rows.join(",")
    );
    println!("{summary}");
    if !json.is_empty() {
        std::fs::write(&json, format!("{summary}\n")).unwrap_or_else(|e| panic!("{json}: {e}"));
    }
}
