//! `run.precision`: 16-bit convolutions with float32 master weights, loss and Adam.

use burn::module::{Module, ModuleVisitor, Param};
use burn::optim::GradientsParams;
use burn::tensor::{DType, FloatDType, Tensor};
use scipad_train::backend::open_device;
use scipad_train::batch::synthetic_batch;
use scipad_train::config::BackendKind;
use scipad_train::error::TrainError;
use scipad_train::trainer::Trainer;
use scipad_train::TrainConfig;

const H: usize = 64;
/// Trainers seed the device's one random stream: build them one test at a time.
static DEVICE_RNG: std::sync::Mutex<()> = std::sync::Mutex::new(());
const W: usize = 192;

fn config(precision: &str, pose: &str) -> TrainConfig {
    TrainConfig::load(
        None,
        &[
            "model.size=\"tiny\"".into(),
            format!("model.pose_net={pose:?}"),
            format!("data.height={H}"),
            format!("data.width={W}"),
            "optim.batch_size=2".into(),
            // Each run draws its own tie-breaking noise; leave it out so runs compare.
            "loss.automask_noise=0.0".into(),
            format!("run.precision={precision:?}"),
        ],
    )
    .unwrap()
}

/// Every trainable parameter's dtype and gradient, in visiting order.
struct Gradients<'a> {
    grads: &'a GradientsParams,
    dtypes: Vec<DType>,
    values: Vec<Vec<f32>>,
}

impl ModuleVisitor for Gradients<'_> {
    fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
        if !param.is_require_grad() {
            return;
        }
        self.dtypes.push(param.val().dtype());
        let g = self.grads.get::<D>(param.id);
        self.values.push(match g {
            Some(g) => {
                assert_eq!(
                    g.dtype(),
                    DType::F32,
                    "gradients reach the weights as float32"
                );
                g.into_data().convert::<f32>().try_to_vec::<f32>().unwrap()
            }
            None => Vec::new(),
        });
    }
}

/// The loss and the gradients of DepthNet's and of PoseNet's parameters.
fn step(precision: &str, pose: &str, device: &burn::tensor::Device) -> (f32, [Vec<f32>; 2]) {
    let (trainer, _) = Trainer::new(config(precision, pose), device).unwrap();
    let batch = synthetic_batch(2, H, W);
    let (grads, metrics) = trainer.gradients(&batch).unwrap();
    let of = |m: &dyn Fn(&mut Gradients)| {
        let mut v = Gradients {
            grads: &grads,
            dtypes: Vec::new(),
            values: Vec::new(),
        };
        m(&mut v);
        assert!(
            v.dtypes.iter().all(|d| *d == DType::F32),
            "master weights stay float32"
        );
        v.values.concat()
    };
    let depth = of(&|v| trainer.model().depth.visit(v));
    let pose = of(&|v| trainer.model().pose.visit(v));
    (metrics.loss, [depth, pose])
}

fn rel_l2(a: &[f32], b: &[f32]) -> f64 {
    let num: f64 = a.iter().zip(b).map(|(x, y)| ((x - y) as f64).powi(2)).sum();
    let den: f64 = a.iter().map(|x| (*x as f64).powi(2)).sum();
    (num / den.max(f64::MIN_POSITIVE)).sqrt()
}

#[test]
fn bf16_convolutions_follow_the_float32_step() {
    let _rng = DEVICE_RNG.lock().unwrap_or_else(|e| e.into_inner());
    let device = open_device(BackendKind::Flex).unwrap();
    if !device.clone().autodiff().supports_dtype(FloatDType::BF16) {
        // Then the configuration must say so clearly (checked below); nothing to compare.
        let err = Trainer::new(config("bf16", "baseline"), &device)
            .err()
            .unwrap();
        assert!(matches!(err, TrainError::ConfigValue { ref key, .. } if key == "run.precision"));
        eprintln!("skipped: flex has no bf16 here ({err})");
        return;
    }
    for pose in ["baseline", "scipad"] {
        let (loss32, g32) = step("f32", pose, &device);
        let (loss16, g16) = step("bf16", pose, &device);
        let loss_err = ((loss16 - loss32) / loss32).abs();
        assert!(
            loss_err < 2e-2,
            "{pose}: bf16 loss {loss16} vs f32 {loss32}"
        );
        assert!(
            loss_err > 0.0,
            "{pose}: bf16 changed nothing: the scope did not apply"
        );
        // The pose gradients are sensitive to rounding even between two float32 backends
        // (bilinear sampling's gradient with respect to the grid is piecewise constant):
        // measured here 0.06 / 0.14 (DepthNet) and 0.29 / 0.51 (PoseNet), baseline / scipad.
        // The bounds catch a gradient that does not flow or points elsewhere; whether bf16
        // trains as well is the loss-curve test below and the GPU benchmark.
        for (net, a, b, bound) in [
            ("DepthNet", &g32[0], &g16[0], 0.3),
            ("PoseNet", &g32[1], &g16[1], 0.8),
        ] {
            assert_eq!(
                a.len(),
                b.len(),
                "{pose}: the same parameters get gradients"
            );
            let err = rel_l2(a, b);
            eprintln!("{pose}: loss rel err {loss_err:.2e}, {net} gradient rel L2 {err:.2e}");
            assert!(
                err < bound,
                "{pose}: bf16 {net} gradients are {err:.3} from float32"
            );
        }
    }
}

/// Overfitting one batch: the bf16 loss curve follows the float32 one.
#[test]
fn bf16_loss_curve_follows_float32() {
    let _rng = DEVICE_RNG.lock().unwrap_or_else(|e| e.into_inner());
    let device = open_device(BackendKind::Flex).unwrap();
    if !device.clone().autodiff().supports_dtype(FloatDType::BF16) {
        eprintln!("skipped: flex has no bf16 here");
        return;
    }
    let batch = synthetic_batch(2, H, W);
    let curve = |precision: &str| {
        let (mut trainer, _) = Trainer::new(config(precision, "baseline"), &device).unwrap();
        (0..30)
            .map(|_| trainer.train_step(&batch, 1e-3).unwrap().loss)
            .collect::<Vec<f32>>()
    };
    let (c32, c16) = (curve("f32"), curve("bf16"));
    eprintln!("f32  {:?}\nbf16 {:?}", &c32[..], &c16[..]);
    let tail = |c: &[f32]| c[20..].iter().sum::<f32>() / 10.0;
    assert!(tail(&c32) < 0.97 * c32[0], "float32 overfits: {c32:?}");
    assert!(tail(&c16) < 0.97 * c16[0], "bf16 overfits: {c16:?}");
    let first = ((c16[0] - c32[0]) / c32[0]).abs();
    assert!(first < 2e-2, "the same weights start {first:.3} apart");
    let gap = (tail(&c16) - tail(&c32)).abs() / tail(&c32);
    assert!(gap < 0.03, "bf16 ends {gap:.3} away from float32");
}

#[test]
fn precision_scope_is_restored_and_per_thread() {
    use scipad_model::precision::{current, scope, Precision};
    assert_eq!(current(), Precision::F32);
    {
        let _g = scope(Precision::Bf16);
        assert_eq!(current(), Precision::Bf16);
        std::thread::spawn(|| assert_eq!(current(), Precision::F32))
            .join()
            .unwrap();
    }
    assert_eq!(current(), Precision::F32);
}

#[test]
fn unknown_precision_is_a_config_error() {
    let err = TrainConfig::load(None, &["run.precision=\"fp8\"".into()]).unwrap_err();
    assert!(err.to_string().contains("precision"), "{err}");
}
