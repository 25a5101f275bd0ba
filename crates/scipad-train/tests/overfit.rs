//! Proof that the step learns: overfit a few synthetic snippets at a tiny size and watch the
//! photometric loss and the depth error against the synthetic ground truth fall.

use std::sync::Arc;

use scipad_data::snippet::{SnippetLoader, SnippetOptions};
use scipad_synth::{generate, SynthOptions};
use scipad_train::backend::open_device;
use scipad_train::batch::HostBatch;
use scipad_train::config::{BackendKind, PoseNetKind};
use scipad_train::probe::depth_errors;
use scipad_train::trainer::Trainer;
use scipad_train::TrainConfig;

const H: u32 = 64;
const W: u32 = 192;

fn overfit(pose_net: &str, steps: usize, lr: f64) -> (Vec<f32>, f64, f64) {
    let dir = tempfile::tempdir().unwrap();
    let mut synth = SynthOptions::new(dir.path());
    synth.drives = 1;
    synth.frames_per_drive = 8;
    synth.size = Some((W as usize, H as usize));
    synth.threads = Some(2);
    generate(&synth, &|_, _| {}).unwrap();

    let overrides: Vec<String> = [
        format!("data.path={:?}", dir.path().display().to_string()),
        "data.intrinsics=\"calibration\"".into(), // the synthetic cameras' own K
        "data.augment=false".into(),
        format!("data.height={H}"),
        format!("data.width={W}"),
        "model.size=\"tiny\"".into(),
        format!("model.pose_net={pose_net:?}"),
        "optim.batch_size=4".into(),
    ]
    .into();
    let config = TrainConfig::load(None, &overrides).unwrap();
    assert_eq!(config.model.pose_net == PoseNetKind::Scipad, pose_net == "scipad");
    let loader = scipad_train::trainer::open_training_data(&config).unwrap();
    let loader: Arc<SnippetLoader> = loader;
    assert!(loader.len() >= 4, "{}", loader.dataset().describe());
    let samples: Vec<_> = (0..4).map(|i| loader.load(i).unwrap()).collect();
    let batch = HostBatch::from_samples(&samples).unwrap();

    let device = open_device(BackendKind::Flex).unwrap();
    let (mut trainer, _) = Trainer::new(config, &device).unwrap();
    use burn::module::Module;
    let before = depth_errors(&trainer.model().valid(), &samples, dir.path(), &device).unwrap();
    let mut photometric = Vec::new();
    let every: usize = std::env::var("SCIPAD_OVERFIT_PROBE_EVERY").ok().and_then(|s| s.parse().ok()).unwrap_or(0);
    for i in 0..steps {
        photometric.push(trainer.train_step(&batch, lr).unwrap().photometric);
        if every > 0 && (i + 1) % every == 0 {
            let eval = depth_errors(&trainer.model().valid(), &samples, dir.path(), &device).unwrap();
            let train_bn = depth_errors(trainer.model(), &samples, dir.path(), trainer.device()).unwrap();
            eprintln!("step {}: photometric {:.4} abs rel eval-BN {:.4} train-BN {:.4}", i + 1, photometric[i], eval.abs_rel, train_bn.abs_rel);
        }
    }
    let after = depth_errors(&trainer.model().valid(), &samples, dir.path(), &device).unwrap();
    eprintln!("{pose_net}: photometric {photometric:?}\nabs rel {:.4} -> {:.4}, a1 {:.3} -> {:.3}", before.abs_rel, after.abs_rel, before.a1, after.a1);
    let _ = SnippetOptions::default();
    (photometric, before.abs_rel, after.abs_rel)
}

fn mean(v: &[f32]) -> f32 {
    v.iter().sum::<f32>() / v.len() as f32
}

#[test]
#[ignore = "diagnostic: SCIPAD_OVERFIT_POSE, _STEPS, _LR, _PROBE_EVERY"]
fn overfit_diagnostic() {
    let pose = std::env::var("SCIPAD_OVERFIT_POSE").unwrap_or_else(|_| "baseline".into());
    let steps: usize = std::env::var("SCIPAD_OVERFIT_STEPS").ok().and_then(|s| s.parse().ok()).unwrap_or(100);
    let lr: f64 = std::env::var("SCIPAD_OVERFIT_LR").ok().and_then(|s| s.parse().ok()).unwrap_or(1e-3);
    overfit(&pose, steps, lr);
}

#[test]
fn scipad_overfits_a_few_snippets() {
    let steps: usize = std::env::var("SCIPAD_OVERFIT_STEPS").ok().and_then(|s| s.parse().ok()).unwrap_or(60);
    let (photo, before, after) = overfit("scipad", steps, 1e-3);
    let (start, end) = (mean(&photo[..3]), mean(&photo[photo.len() - 3..]));
    assert!(end < 0.7 * start, "photometric loss {start} -> {end}");
    assert!(after < 0.8 * before, "abs rel {before} -> {after}");
}
