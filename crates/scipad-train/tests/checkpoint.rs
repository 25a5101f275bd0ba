//! Checkpoints: what is saved loads back to the same network; a failed write names the file.

use burn::module::Module;
use burn::tensor::{Tensor, TensorData};
use scipad_train::backend::open_device;
use scipad_train::config::BackendKind;
use scipad_train::probe::load_checkpoint;
use scipad_train::trainer::{CheckpointState, Trainer};
use scipad_train::{TrainConfig, TrainError};

fn tiny(pose: &str) -> TrainConfig {
    TrainConfig::load(
        None,
        &["model.size=tiny".into(), format!("model.pose_net={pose:?}"), "data.height=64".into(), "data.width=128".into()],
    )
    .unwrap()
}

#[test]
fn a_saved_checkpoint_loads_back_to_the_same_network() {
    let device = open_device(BackendKind::Flex).unwrap();
    let dir = tempfile::tempdir().unwrap();
    let (trainer, _) = Trainer::new(tiny("scipad"), &device).unwrap();
    let state = CheckpointState { step: 0, epoch: 0, batches_done: 0, learning_rate: 1e-4, last: Default::default() };
    let ck = dir.path().join("runs/x/checkpoints/0000000000");
    trainer.save_checkpoint(&ck, &state).unwrap();
    assert!(!dir.path().join("runs/x/checkpoints/.0000000000.partial").exists());

    let (config, loaded) = load_checkpoint(&ck, &device).unwrap();
    assert_eq!(&config, trainer.config());
    let image: Vec<f32> = (0..3 * 64 * 128).map(|i| ((i * 7919) % 255) as f32 / 255.0).collect();
    let image = Tensor::<4>::from_data(TensorData::new(image, [1, 3, 64, 128]), &device);
    let a = trainer.model().valid().depth.forward(image.clone()).unwrap().disp[0].clone();
    let b = loaded.valid().depth.forward(image).unwrap().disp[0].clone();
    let (a, b): (Vec<f32>, Vec<f32>) = (a.into_data().iter().collect(), b.into_data().iter().collect());
    assert_eq!(a, b);

    // A corrupt weights file is an error naming it.
    std::fs::write(ck.join("model.bpk"), b"not a burnpack").unwrap();
    let e = load_checkpoint(&ck, &device).err().expect("corrupt weights are refused");
    assert!(matches!(&e, TrainError::Checkpoint { path, .. } if path.ends_with("model.bpk")), "{e}");
}

#[test]
fn an_unwritable_store_is_an_error_naming_the_path() {
    let device = open_device(BackendKind::Flex).unwrap();
    let dir = tempfile::tempdir().unwrap();
    let blocker = dir.path().join("file");
    std::fs::write(&blocker, b"x").unwrap();
    let (trainer, _) = Trainer::new(tiny("baseline"), &device).unwrap();
    let state = CheckpointState { step: 1, epoch: 0, batches_done: 1, learning_rate: 1e-4, last: Default::default() };
    let e = trainer.save_checkpoint(&blocker.join("runs/0000000001"), &state).unwrap_err();
    assert!(matches!(&e, TrainError::Checkpoint { path, .. } if path.starts_with(&blocker)), "{e}");
}
