//! Resume: a run stopped and resumed from its checkpoints ends with the same weights, bit for
//! bit, as one that never stopped (Adam's state, the step, the schedule, the data order and the
//! augmentation and auto-mask noise draws all continue), and a corrupt newest checkpoint is skipped.
//!
//! The tests of this file hold one lock: the flex backend's random generator is process-wide,
//! so a model built or trained on another thread meanwhile would take draws from it.

use std::path::Path;
use std::sync::{Mutex, MutexGuard, OnceLock};

use burn::module::{Module, ModuleVisitor, Param};
use burn::tensor::Tensor;
use scipad_synth::{generate, SynthOptions};
use scipad_train::backend::open_device;
use scipad_train::checkpoint::{find_resume, open_run_store};
use scipad_train::config::{BackendKind, ResumeMode};
use scipad_train::probe::load_checkpoint;
use scipad_train::trainer::{train, RunInfo, StepReport, TrainObserver};
use scipad_train::{TrainConfig, TrainError};

fn lock() -> MutexGuard<'static, ()> {
    static LOCK: Mutex<()> = Mutex::new(());
    LOCK.lock().unwrap_or_else(|p| p.into_inner())
}

/// 8 frames make 6 snippets: batch 2 → 3 steps per epoch, 2 epochs → 6 steps.
fn config(dir: &Path, name: &str, max_steps: u64) -> TrainConfig {
    let synth = dir.join("synth");
    if !synth.exists() {
        let mut o = SynthOptions::new(&synth);
        o.drives = 1;
        o.frames_per_drive = 8;
        o.size = Some((192, 64));
        generate(&o, &|_, _| {}).unwrap();
    }
    TrainConfig::load(
        None,
        &[
            "model.size=tiny".into(),
            "data.height=64".into(),
            "data.width=192".into(),
            "data.intrinsics=calibration".into(),
            "data.augment=true".into(),
            format!("data.path={:?}", synth.display().to_string()),
            format!("run.store={:?}", dir.join("store").display().to_string()),
            format!("run.name={name:?}"),
            format!("run.max_steps={max_steps}"),
            "optim.batch_size=2".into(),
            "optim.epochs=2".into(),
            "optim.lr_milestones=[1]".into(),
            "run.checkpoint_every=2".into(),
            "run.keep_last=10".into(),
        ],
    )
    .unwrap()
}

fn parameters(dir: &Path, name: &str, step: u64) -> Vec<f32> {
    struct Values(Vec<f32>);
    impl ModuleVisitor for Values {
        fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
            self.0.extend(param.val().into_data().iter::<f32>());
        }
    }
    let ck = dir.join(format!("store/runs/{name}/checkpoints/{step:010}"));
    let (_, model) = load_checkpoint(&ck, &burn::tensor::Device::flex()).unwrap();
    let mut v = Values(Vec::new());
    model.visit(&mut v);
    v.0
}

#[derive(Default)]
struct Recorder {
    resumed_from: Option<u64>,
    steps: Vec<(u64, u32, f64)>,
}
impl TrainObserver for Recorder {
    fn on_start(&mut self, info: &RunInfo) {
        self.resumed_from = info.resumed_from;
    }
    fn on_step(&mut self, r: &StepReport) {
        self.steps.push((r.step, r.epoch, r.learning_rate));
    }
}

/// The uninterrupted run: its steps and final parameters (computed once).
fn uninterrupted() -> &'static (Vec<(u64, u32, f64)>, Vec<f32>) {
    static FULL: OnceLock<(Vec<(u64, u32, f64)>, Vec<f32>)> = OnceLock::new();
    FULL.get_or_init(|| {
        let dir = tempfile::tempdir().unwrap();
        let device = open_device(BackendKind::Flex).unwrap();
        let mut rec = Recorder::default();
        let s = train(&config(dir.path(), "full", 0), &device, &mut rec).unwrap();
        assert_eq!(s.steps, 6);
        (rec.steps, parameters(dir.path(), "full", 6))
    })
}

fn stop_at_4(dir: &Path) {
    let device = open_device(BackendKind::Flex).unwrap();
    let s = train(&config(dir, "part", 4), &device, &mut Recorder::default()).unwrap();
    assert_eq!(s.steps, 4);
    // Periodic at 2, the epoch end at 3, the end at 4: the cursor is epoch 1, 1 batch done.
    let state: serde_json::Value = serde_json::from_slice(
        &std::fs::read(dir.join("store/runs/part/checkpoints/0000000004/state.json")).unwrap(),
    )
    .unwrap();
    assert_eq!(
        (state["epoch"].as_u64(), state["batches_done"].as_u64()),
        (Some(1), Some(1))
    );
}

fn resume_to_the_end(dir: &Path) -> Recorder {
    let device = open_device(BackendKind::Flex).unwrap();
    let mut c = config(dir, "part", 0);
    c.run.resume = ResumeMode::Always;
    let mut rec = Recorder::default();
    let s = train(&c, &device, &mut rec).unwrap();
    assert_eq!(s.steps, 6);
    rec
}

#[test]
fn a_resumed_run_ends_bit_for_bit_where_an_uninterrupted_one_does() {
    let _lock = lock();
    let dir = tempfile::tempdir().unwrap();
    stop_at_4(dir.path());
    // Without --resume, a run with checkpoints is refused rather than overwritten.
    let device = open_device(BackendKind::Flex).unwrap();
    let e = train(
        &config(dir.path(), "part", 0),
        &device,
        &mut Recorder::default(),
    )
    .unwrap_err();
    assert!(
        matches!(&e, TrainError::Resume(m) if m.contains("--resume") && m.contains("step 4")),
        "{e}"
    );
    let rec = resume_to_the_end(dir.path());
    assert_eq!(rec.resumed_from, Some(4));
    let (full_steps, full) = uninterrupted();
    // Same steps, epochs and rates (the schedule's milestone at epoch 1) as the full run.
    assert_eq!(rec.steps, full_steps[4..].to_vec());
    let resumed = parameters(dir.path(), "part", 6);
    assert_eq!(resumed.len(), full.len());
    let same = resumed
        .iter()
        .zip(full)
        .all(|(a, b)| a.to_bits() == b.to_bits());
    assert!(
        same,
        "the resumed run's weights differ from the uninterrupted run's"
    );
    // Readers find it by store URL and "latest" (a local store's folder, verified).
    let (folder, step) = scipad_train::checkpoint::checkpoint_folder(
        &dir.path().join("store").display().to_string(),
        &Default::default(),
        "part",
        &scipad_train::checkpoint::StepChoice::Latest,
        &dir.path().join("scratch"),
    )
    .unwrap();
    assert_eq!(step, 6);
    assert_eq!(
        folder,
        dir.path().join("store/runs/part/checkpoints/0000000006")
    );
    // And the run moved: step 4's weights are not the end's.
    assert_ne!(parameters(dir.path(), "part", 4), resumed);
}

#[test]
fn a_corrupt_latest_checkpoint_is_skipped_and_the_previous_one_used() {
    let _lock = lock();
    let dir = tempfile::tempdir().unwrap();
    stop_at_4(dir.path());
    let model = dir
        .path()
        .join("store/runs/part/checkpoints/0000000004/model.bpk");
    let mut bytes = std::fs::read(&model).unwrap();
    let at = bytes.len() / 2;
    bytes[at] ^= 0x01;
    std::fs::write(&model, bytes).unwrap();

    let mut c = config(dir.path(), "part", 0);
    c.run.resume = ResumeMode::Always;
    let store = open_run_store(&c).unwrap();
    let r = find_resume(&store, &c).unwrap().expect("step 3 verifies");
    assert_eq!(r.state.step, 3);
    assert_eq!(r.skipped.len(), 1);
    assert!(
        r.skipped[0].location.ends_with("0000000004") && r.skipped[0].reason.contains("model.bpk"),
        "{:?}",
        r.skipped
    );
    drop(store);
    let rec = resume_to_the_end(dir.path());
    assert_eq!(rec.resumed_from, Some(3));
    let (_, full) = uninterrupted();
    let resumed = parameters(dir.path(), "part", 6);
    assert!(
        resumed
            .iter()
            .zip(full)
            .all(|(a, b)| a.to_bits() == b.to_bits()),
        "resumed from step 3, the weights differ from the uninterrupted run's"
    );
}

/// A store that refuses a checkpoint (here step 2's folder is taken by a file, as a full
/// disk or an unreachable bucket would refuse it): the run goes on, the next checkpoints
/// are written, the refused one is not half there, and the run ends on the uninterrupted
/// weights. With `run.checkpoint_failures = 0` the same refusal ends the run, naming it.
#[test]
fn a_refused_checkpoint_is_survived_and_the_next_one_written() {
    let _l = lock();
    let (_, full) = uninterrupted();
    let dir = tempfile::tempdir().unwrap();
    let taken = dir.path().join("store/runs/refused/checkpoints/0000000002");
    std::fs::create_dir_all(taken.parent().unwrap()).unwrap();
    std::fs::write(&taken, b"not a folder").unwrap();
    let device = open_device(BackendKind::Flex).unwrap();
    let s = train(
        &config(dir.path(), "refused", 0),
        &device,
        &mut Recorder::default(),
    )
    .unwrap();
    assert_eq!(s.steps, 6);
    assert!(
        taken.is_file(),
        "the refused checkpoint's place was touched"
    );
    assert_eq!(&parameters(dir.path(), "refused", 6), full);
    assert!(dir
        .path()
        .join("store/runs/refused/checkpoints/0000000003/manifest.json")
        .is_file());

    let dir = tempfile::tempdir().unwrap();
    let taken = dir.path().join("store/runs/strict/checkpoints/0000000002");
    std::fs::create_dir_all(taken.parent().unwrap()).unwrap();
    std::fs::write(&taken, b"not a folder").unwrap();
    let mut c = config(dir.path(), "strict", 0);
    c.run.checkpoint_failures = 0;
    let e = train(&c, &device, &mut Recorder::default()).unwrap_err();
    let message = e.to_string();
    assert!(
        matches!(e, TrainError::Checkpoint { .. }) && message.contains("0000000002"),
        "{message}"
    );
}
