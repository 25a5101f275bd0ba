//! `optim.non_finite_gradients`: a step whose gradients hold NaN or infinity is skipped
//! (weights and Adam's moments untouched), stops the run, or is applied as Monodepth2 does.

use burn::module::{Module, ModuleVisitor, Param};
use burn::optim::GradientsParams;
use burn::tensor::Tensor;
use scipad_train::backend::open_device;
use scipad_train::batch::synthetic_batch;
use scipad_train::config::BackendKind;
use scipad_train::error::TrainError;
use scipad_train::trainer::{gradients_are_finite, non_finite_gradient_paths, Trainer};
use scipad_train::TrainConfig;

const H: usize = 64;
const W: usize = 192;
/// Trainers seed the device's one random stream: build them one test at a time.
static DEVICE_RNG: std::sync::Mutex<()> = std::sync::Mutex::new(());

fn trainer(extra: &[&str]) -> Trainer {
    let mut set = vec![
        "model.size=\"tiny\"".to_string(),
        "model.pose_net=\"baseline\"".into(),
        format!("data.height={H}"),
        format!("data.width={W}"),
        "optim.batch_size=2".into(),
    ];
    set.extend(extra.iter().map(|s| s.to_string()));
    let config = TrainConfig::load(None, &set).unwrap_or_else(|e| panic!("{e}"));
    let device = open_device(BackendKind::Flex).unwrap();
    Trainer::new(config, &device).unwrap().0
}

/// The step's gradients, with the `index`-th parameter's gradient multiplied by `poison`
/// (NaN or infinity) when given.
fn gradients(trainer: &Trainer, poison: Option<f32>) -> GradientsParams {
    struct Poison<'a> {
        grads: &'a mut GradientsParams,
        value: f32,
        done: bool,
    }
    impl ModuleVisitor for Poison<'_> {
        fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
            if self.done {
                return;
            }
            if let Some(g) = self.grads.remove::<D>(param.id) {
                self.grads.register(param.id, g.mul_scalar(self.value));
                self.done = true;
            }
        }
    }
    let (mut grads, _) = trainer.gradients(synthetic_batch(2, H, W)).unwrap();
    if let Some(value) = poison {
        let mut v = Poison {
            grads: &mut grads,
            value,
            done: false,
        };
        trainer.model().visit(&mut v);
        assert!(v.done, "some parameter has a gradient");
    }
    grads
}

/// Whether any parameter of the model holds NaN.
fn has_nan_weights(trainer: &Trainer) -> bool {
    struct Nan(bool);
    impl ModuleVisitor for Nan {
        fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
            let v = param.val().into_data().convert::<f32>();
            self.0 |= v.iter::<f32>().any(f32::is_nan);
        }
    }
    let mut v = Nan(false);
    trainer.model().visit(&mut v);
    v.0
}

/// The trainable weights' values and the optimiser state (serialised). Not the BatchNorm
/// running statistics: every forward pass moves those, a skipped step's too (as in PyTorch).
fn state(trainer: &Trainer) -> (Vec<f32>, Vec<u8>) {
    struct Trainable(Vec<f32>);
    impl ModuleVisitor for Trainable {
        fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
            if param.is_require_grad() {
                let v = param.val().into_data().convert::<f32>();
                self.0.extend(v.iter::<f32>());
            }
        }
    }
    let mut v = Trainable(Vec::new());
    trainer.model().visit(&mut v);
    assert!(!v.0.is_empty());
    (v.0, trainer.state_bytes().unwrap().1.to_vec())
}

#[test]
fn a_nan_or_infinite_gradient_is_skipped_and_the_run_goes_on() {
    let _rng = DEVICE_RNG.lock().unwrap_or_else(|e| e.into_inner());
    let mut t = trainer(&[]);
    // One clean step first, so that Adam has moments a bad step could spoil.
    let clean = gradients(&t, None);
    assert!(gradients_are_finite(t.model(), &clean));
    t.apply(clean, 1e-4).unwrap();
    for (i, poison) in [f32::NAN, f32::INFINITY].into_iter().enumerate() {
        let before = state(&t);
        let grads = gradients(&t, Some(poison));
        assert!(!gradients_are_finite(t.model(), &grads), "{poison} is seen");
        // The skip's warning names the one poisoned parameter, by its module path.
        let bad = non_finite_gradient_paths(t.model(), &grads);
        assert!(
            bad.len() == 1 && bad[0].contains('.') && bad[0].ends_with("weight"),
            "{bad:?}"
        );
        t.apply(grads, 1e-4).unwrap();
        assert_eq!(t.step, 2 + i as u64, "a skipped step still counts");
        assert_eq!(t.skipped_steps, 1 + i as u64);
        assert!(
            state(&t) == before,
            "{poison}: the weights and Adam's moments are untouched"
        );
    }
    let before = state(&t);
    t.apply(gradients(&t, None), 1e-4).unwrap();
    assert_eq!((t.step, t.skipped_steps), (4, 2));
    let after = state(&t);
    assert!(after.0 != before.0, "a clean step updates the weights");
    assert!(after.1 != before.1, "and Adam's moments");
}

#[test]
fn too_many_skipped_steps_in_a_row_end_the_run() {
    let _rng = DEVICE_RNG.lock().unwrap_or_else(|e| e.into_inner());
    let mut t = trainer(&["optim.max_consecutive_skips=2"]);
    t.apply(gradients(&t, Some(f32::NAN)), 1e-4).unwrap();
    // A clean step in between resets the count.
    t.apply(gradients(&t, None), 1e-4).unwrap();
    t.apply(gradients(&t, Some(f32::NAN)), 1e-4).unwrap();
    let before = state(&t);
    let err = t.apply(gradients(&t, Some(f32::NAN)), 1e-4).unwrap_err();
    assert!(
        matches!(
            err,
            TrainError::NonFiniteGradients {
                step: 4,
                in_a_row: 2,
                skipped: 2,
                applied: 3
            }
        ),
        "{err}"
    );
    assert!(err.to_string().contains("step 4"), "{err}");
    assert!(state(&t) == before, "the weights are untouched");
}

#[test]
fn stop_ends_the_run_at_the_first_and_apply_lets_nan_into_the_weights() {
    let _rng = DEVICE_RNG.lock().unwrap_or_else(|e| e.into_inner());
    let mut t = trainer(&["optim.non_finite_gradients=\"stop\""]);
    let before = state(&t);
    let err = t.apply(gradients(&t, Some(f32::NAN)), 1e-4).unwrap_err();
    assert!(
        matches!(err, TrainError::NonFiniteGradients { step: 1, .. }),
        "{err}"
    );
    assert_eq!(t.step, 0);
    assert!(state(&t) == before);
    assert!(!has_nan_weights(&t));

    // Monodepth2's behaviour, and why the check exists: one such step and the weights it
    // touched are NaN.
    let mut t = trainer(&["optim.non_finite_gradients=\"apply\""]);
    t.apply(gradients(&t, Some(f32::NAN)), 1e-4).unwrap();
    assert_eq!((t.step, t.skipped_steps), (1, 0));
    assert!(has_nan_weights(&t), "the poisoned parameter is NaN now");
}

#[test]
fn skip_needs_a_limit_of_at_least_one() {
    let err = TrainConfig::load(None, &["optim.max_consecutive_skips=0".into()]).unwrap_err();
    assert!(
        err.to_string().contains("optim.max_consecutive_skips"),
        "{err}"
    );
    TrainConfig::load(
        None,
        &[
            "optim.max_consecutive_skips=0".into(),
            "optim.non_finite_gradients=\"stop\"".into(),
        ],
    )
    .unwrap();
    let err = TrainConfig::load(None, &["optim.non_finite_gradients=\"ignore\"".into()])
        .unwrap_err()
        .to_string();
    assert!(err.contains("non_finite_gradients"), "{err}");
}
