//! The model's gradients and BatchNorm buffers as one flat `f32` buffer, and back.
//!
//! The all-reduce works on one contiguous buffer: the trainable parameters' gradients in the
//! module's visiting order (fixed by the model's structure, so the same on every replica),
//! then the BatchNorm running statistics. Frozen parameters are left out (they have no
//! gradient). A trainable parameter the backward pass did not reach contributes zeros.
//!
//! BatchNorm policy (PyTorch DDP's default): each replica normalises with its own batch
//! statistics; the running statistics of rank 0 are broadcast every step. The broadcast
//! rides on the same all-reduce: rank 0 puts its statistics in the buffer section and the
//! others put zeros, so the sum is rank 0's values exactly.

use burn::module::{Module, ModuleMapper, ModuleVisitor, Param};
use burn::optim::GradientsParams;
use burn::tensor::{Device, Tensor, TensorData};
use sha2::{Digest, Sha256};

/// Field names of the float tensors burn visits that are buffers, not parameters.
const BUFFER_NAMES: [&str; 2] = ["running_mean", "running_var"];

fn is_buffer(path: &[String]) -> bool {
    path.last()
        .is_some_and(|name| BUFFER_NAMES.contains(&name.as_str()))
}

/// A flat gradient + buffer vector and where its sections are.
#[derive(Debug, Clone, PartialEq)]
pub struct FlatGradients {
    pub values: Vec<f32>,
    /// `values[..gradient_len]` are gradients, the rest BatchNorm running statistics.
    pub gradient_len: usize,
    /// Trainable parameters the backward pass did not reach on this replica.
    pub missing: usize,
}

struct Flatten<'a> {
    grads: &'a GradientsParams,
    path: Vec<String>,
    gradients: Vec<f32>,
    buffers: Vec<f32>,
    missing: usize,
    with_buffers: bool,
}

impl ModuleVisitor for Flatten<'_> {
    fn enter_module(&mut self, name: &str, _container_type: &str) {
        self.path.push(name.to_string());
    }

    fn exit_module(&mut self, _name: &str, _container_type: &str) {
        self.path.pop();
    }

    fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
        let n = param.shape().num_elements();
        if is_buffer(&self.path) {
            if self.with_buffers {
                self.buffers.extend(tensor_values(param.val()));
            } else {
                self.buffers.resize(self.buffers.len() + n, 0.0);
            }
            return;
        }
        if !param.is_require_grad() {
            return;
        }
        match self.grads.get::<D>(param.id) {
            Some(g) => self.gradients.extend(tensor_values(g)),
            None => {
                self.missing += 1;
                self.gradients.resize(self.gradients.len() + n, 0.0);
            }
        }
    }
}

fn tensor_values<const D: usize>(t: Tensor<D>) -> Vec<f32> {
    t.into_data()
        .convert::<f32>()
        .try_into_vec::<f32>()
        .expect("float32 data after convert")
}

/// Flattens `grads` of `model`, with `model`'s BatchNorm running statistics if
/// `with_buffers` (rank 0) or zeros in their place (the other ranks).
///
/// `model` must be the autodiff model the gradients belong to, with its running statistics
/// synchronised (see [`sync_running_statistics`]).
pub fn flatten<M: Module>(model: &M, grads: &GradientsParams, with_buffers: bool) -> FlatGradients {
    let mut v = Flatten {
        grads,
        path: Vec::new(),
        gradients: Vec::new(),
        buffers: Vec::new(),
        missing: 0,
        with_buffers,
    };
    model.visit(&mut v);
    let gradient_len = v.gradients.len();
    let mut values = v.gradients;
    values.extend(v.buffers);
    FlatGradients {
        values,
        gradient_len,
        missing: v.missing,
    }
}

/// `model`'s BatchNorm running statistics alone (an empty gradient section), e.g. to put
/// back with [`set_running_statistics`] after a rollback: burn's running statistics are
/// shared between clones of a module, so a clone alone does not keep their values.
pub fn running_statistics<M: Module>(model: &M) -> FlatGradients {
    struct Buffers {
        path: Vec<String>,
        values: Vec<f32>,
    }
    impl ModuleVisitor for Buffers {
        fn enter_module(&mut self, name: &str, _container_type: &str) {
            self.path.push(name.to_string());
        }
        fn exit_module(&mut self, _name: &str, _container_type: &str) {
            self.path.pop();
        }
        fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
            if is_buffer(&self.path) {
                self.values.extend(tensor_values(param.val()));
            }
        }
    }
    let mut b = Buffers {
        path: Vec::new(),
        values: Vec::new(),
    };
    model.visit(&mut b);
    FlatGradients {
        values: b.values,
        gradient_len: 0,
        missing: 0,
    }
}

/// burn keeps a step's BatchNorm updates pending until something synchronises them; a
/// `valid()` copy does, for every running statistic of the model.
pub fn sync_running_statistics<M: Module>(model: &M) {
    let _ = model.valid();
}

struct Unflatten<'a> {
    values: &'a [f32],
    offset: usize,
    device: Device,
    path: Vec<String>,
    grads: GradientsParams,
}

impl ModuleVisitor for Unflatten<'_> {
    fn enter_module(&mut self, name: &str, _container_type: &str) {
        self.path.push(name.to_string());
    }

    fn exit_module(&mut self, _name: &str, _container_type: &str) {
        self.path.pop();
    }

    fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
        if is_buffer(&self.path) || !param.is_require_grad() {
            return;
        }
        let shape = param.shape();
        let n = shape.num_elements();
        let slice = &self.values[self.offset..self.offset + n];
        self.offset += n;
        let t = Tensor::<D>::from_data(TensorData::new(slice.to_vec(), shape), &self.device);
        self.grads.register(param.id, t);
    }
}

/// Gradients of `model` from the gradient section of `flat`, on `device` (the device the
/// original gradients were on: the autodiff device's inner one).
pub fn unflatten<M: Module>(model: &M, flat: &FlatGradients, device: &Device) -> GradientsParams {
    let mut v = Unflatten {
        values: &flat.values[..flat.gradient_len],
        offset: 0,
        device: device.clone(),
        path: Vec::new(),
        grads: GradientsParams::new(),
    };
    model.visit(&mut v);
    assert_eq!(
        v.offset, flat.gradient_len,
        "flat gradient of another model"
    );
    v.grads
}

/// The device a gradient of `grads` lives on, found through `model`'s trainable parameters.
pub fn gradient_device<M: Module>(model: &M, grads: &GradientsParams) -> Option<Device> {
    struct Find<'a> {
        grads: &'a GradientsParams,
        device: Option<Device>,
    }
    impl ModuleVisitor for Find<'_> {
        fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
            if self.device.is_none() {
                if let Some(g) = self.grads.get::<D>(param.id) {
                    self.device = Some(g.device());
                }
            }
        }
    }
    let mut f = Find {
        grads,
        device: None,
    };
    model.visit(&mut f);
    f.device
}

struct SetBuffers<'a> {
    values: &'a [f32],
    offset: usize,
    path: Vec<String>,
}

impl ModuleMapper for SetBuffers<'_> {
    fn enter_module(&mut self, name: &str, _container_type: &str) {
        self.path.push(name.to_string());
    }

    fn exit_module(&mut self, _name: &str, _container_type: &str) {
        self.path.pop();
    }

    fn map_float<const D: usize>(&mut self, param: Param<Tensor<D>>) -> Param<Tensor<D>> {
        if !is_buffer(&self.path) {
            return param;
        }
        let shape = param.shape();
        let n = shape.num_elements();
        let slice = self.values[self.offset..self.offset + n].to_vec();
        self.offset += n;
        param.map(|t| {
            let device = t.device();
            Tensor::from_data(TensorData::new(slice, shape), &device)
        })
    }
}

/// Writes the buffer section of `flat` (rank 0's running statistics) into `model`.
pub fn set_running_statistics<M: Module>(model: M, flat: &FlatGradients) -> M {
    let mut m = SetBuffers {
        values: &flat.values[flat.gradient_len..],
        offset: 0,
        path: Vec::new(),
    };
    let model = model.map(&mut m);
    assert_eq!(
        m.offset,
        flat.values.len() - flat.gradient_len,
        "running statistics of another model"
    );
    model
}

struct Checksum {
    hasher: Sha256,
}

impl ModuleVisitor for Checksum {
    fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
        for d in param.shape().iter() {
            self.hasher.update((*d as u64).to_le_bytes());
        }
        let values = tensor_values(param.val());
        self.hasher.update(bytemuck::cast_slice::<f32, u8>(&values));
    }
}

/// SHA-256 (hex, first 16 bytes) over every float tensor of `model` in visiting order:
/// trainable and frozen parameters and the BatchNorm running statistics, shapes included.
pub fn parameter_checksum<M: Module>(model: &M) -> String {
    let mut c = Checksum {
        hasher: Sha256::new(),
    };
    model.visit(&mut c);
    c.hasher.finalize()[..16]
        .iter()
        .map(|b| format!("{b:02x}"))
        .collect()
}

/// Every float tensor of `model` (parameters and buffers) in visiting order, flattened:
/// what replicas compare when checking that they agree.
pub fn parameter_values<M: Module>(model: &M) -> Vec<f32> {
    struct Values(Vec<f32>);
    impl ModuleVisitor for Values {
        fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
            self.0.extend(tensor_values(param.val()));
        }
    }
    let mut v = Values(Vec::new());
    model.visit(&mut v);
    v.0
}
