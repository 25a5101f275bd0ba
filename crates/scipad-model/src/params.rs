//! Parameter counts, trainable and frozen, and the table `scipad params` prints.
//!
//! Counted like PyTorch's `sum(p.numel() for p in model.parameters())`: learnable tensors
//! only. burn also visits batch norm's running statistics as float tensors (they are
//! buffers in PyTorch), so the visitor leaves out tensors named `running_mean` /
//! `running_var`. A parameter is *frozen* when it is configured not to require gradients
//! (`Module::no_grad` / `freeze`), i.e. it never appears in `GradientsParams`.

use burn::module::{Module, ModuleVisitor, Param};
use burn::tensor::{Device, Gradients, Tensor};

use crate::depth_net::DepthNetConfig;
use crate::pose_baseline::BaselinePoseNetConfig;
use crate::pose_scipad::ScipadPoseNetConfig;
use crate::resnet::ModelSize;

/// Number of scalar parameters of a module.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct ParamCount {
    /// Parameters that receive gradients.
    pub trainable: usize,
    /// Parameters marked no-grad (e.g. SCIPaD's frozen ResNet-50 branch).
    pub frozen: usize,
}

impl ParamCount {
    /// trainable + frozen.
    pub fn total(&self) -> usize {
        self.trainable + self.frozen
    }
}

impl core::ops::Add for ParamCount {
    type Output = ParamCount;
    fn add(self, rhs: ParamCount) -> ParamCount {
        ParamCount {
            trainable: self.trainable + rhs.trainable,
            frozen: self.frozen + rhs.frozen,
        }
    }
}

/// Field names of tensors burn visits as floats that are buffers, not parameters
/// (BatchNorm's statistics, ManyDepth's adaptive depth range).
const BUFFER_NAMES: [&str; 3] = ["running_mean", "running_var", "depth_bin_range"];

#[derive(Default)]
struct Counter {
    path: Vec<String>,
    count: ParamCount,
}

impl ModuleVisitor for Counter {
    fn enter_module(&mut self, name: &str, _container_type: &str) {
        self.path.push(name.to_string());
    }

    fn exit_module(&mut self, _name: &str, _container_type: &str) {
        self.path.pop();
    }

    fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
        if self
            .path
            .last()
            .is_some_and(|name| BUFFER_NAMES.contains(&name.as_str()))
        {
            return;
        }
        let n = param.shape().num_elements();
        if param.is_require_grad() {
            self.count.trainable += n;
        } else {
            self.count.frozen += n;
        }
    }
}

/// Counts a module's trainable and frozen parameters.
///
/// Works for a module on any device: the count is taken on a `train()` copy, where every
/// parameter carries its configured gradient requirement (on a plain device without
/// autodiff every tensor reports "no gradient", whatever the configuration).
/// Lazily initialised parameters are initialised on that copy.
pub fn count_parameters<M: Module + Clone>(module: &M) -> ParamCount {
    let mut counter = Counter::default();
    module.clone().train().visit(&mut counter);
    counter.count
}

/// Which parameters a backward pass reached; see [`gradient_coverage`].
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct GradientCoverage {
    /// Trainable parameters checked.
    pub trainable: usize,
    /// Frozen parameters checked.
    pub frozen: usize,
    /// Paths of trainable parameters with no gradient, or one that is identically zero.
    pub trainable_without_grad: Vec<String>,
    /// Paths of parameters whose gradient holds NaN or infinity.
    pub non_finite: Vec<String>,
    /// Paths of frozen parameters that nevertheless received a gradient.
    pub frozen_with_grad: Vec<String>,
}

impl GradientCoverage {
    /// Every trainable parameter got a finite, non-zero gradient and no frozen one got any.
    pub fn is_complete(&self) -> bool {
        self.trainable_without_grad.is_empty()
            && self.non_finite.is_empty()
            && self.frozen_with_grad.is_empty()
    }
}

struct CoverageVisitor<'a> {
    grads: &'a Gradients,
    path: Vec<String>,
    coverage: GradientCoverage,
}

impl ModuleVisitor for CoverageVisitor<'_> {
    fn enter_module(&mut self, name: &str, _container_type: &str) {
        self.path.push(name.to_string());
    }

    fn exit_module(&mut self, _name: &str, _container_type: &str) {
        self.path.pop();
    }

    fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
        if self
            .path
            .last()
            .is_some_and(|name| BUFFER_NAMES.contains(&name.as_str()))
        {
            return;
        }
        let path = self.path.join(".");
        let grad = param.grad(self.grads);
        if !param.is_require_grad() {
            self.coverage.frozen += 1;
            if grad.is_some() {
                self.coverage.frozen_with_grad.push(path);
            }
            return;
        }
        self.coverage.trainable += 1;
        let Some(grad) = grad else {
            self.coverage.trainable_without_grad.push(path);
            return;
        };
        let values = grad.into_data().iter::<f32>().collect::<Vec<f32>>();
        if values.iter().any(|v| !v.is_finite()) {
            self.coverage.non_finite.push(path);
        } else if values.iter().all(|v| *v == 0.0) {
            self.coverage.trainable_without_grad.push(path);
        }
    }
}

/// Checks which of `module`'s parameters `grads` (from `loss.backward()`) reached.
///
/// `module` must be the autodiff module the loss was computed with. Reads every gradient back
/// to the host, so it is meant for tests and diagnostics on small networks.
pub fn gradient_coverage<M: Module>(module: &M, grads: &Gradients) -> GradientCoverage {
    let mut visitor = CoverageVisitor {
        grads,
        path: Vec::new(),
        coverage: Default::default(),
    };
    module.visit(&mut visitor);
    visitor.coverage
}

fn millions(n: usize) -> String {
    format!("{:.2} M", n as f64 / 1e6)
}

/// The parameter table for the networks built at `size`, printed by `scipad params`.
///
/// Columns: network, trainable, frozen, total, and the reference size of the paper's
/// architecture (full size only). The networks are built on the flex CPU device. SCIPaD's
/// PoseNet comes from [`crate::pose_scipad`] with its default (paper) configuration, whose
/// frozen ResNet-50 stops after layer3 (8.5 M frozen instead of the full 23.5 M).
pub fn parameter_report(size: ModelSize) -> String {
    let device = Device::flex();
    let mut rows: Vec<(&str, Result<ParamCount, String>, &str)> = vec![
        (
            "DepthNet (ResNet-18)",
            Ok(count_parameters(
                &DepthNetConfig::new().with_size(size).init(&device),
            )),
            "~14.3 M",
        ),
        (
            "Baseline PoseNet (ResNet-18, 6-ch)",
            Ok(count_parameters(
                &BaselinePoseNetConfig::new().with_size(size).init(&device),
            )),
            "~12.5 M",
        ),
    ];
    let scipad = ScipadPoseNetConfig::new()
        .with_size(size)
        .init(&device)
        .map(|net| count_parameters(&net))
        .map_err(|e| e.to_string());
    rows.push(("SCIPaD PoseNet", scipad, "~13.0 M + 8.5 M frozen"));

    let mut out = format!("Parameters, model size `{size}`\n");
    out.push_str(&format!(
        "{:<36} {:>12} {:>12} {:>12}   {}\n",
        "network", "trainable", "frozen", "total", "reference (paper architecture)"
    ));
    for (name, count, reference) in rows {
        let reference = if size == ModelSize::Full {
            reference
        } else {
            "-"
        };
        match count {
            Ok(count) => out.push_str(&format!(
                "{:<36} {:>12} {:>12} {:>12}   {}\n",
                name,
                millions(count.trainable),
                millions(count.frozen),
                millions(count.total()),
                reference
            )),
            Err(e) => out.push_str(&format!("{name:<36} cannot be built: {e}\n")),
        }
    }
    out
}
