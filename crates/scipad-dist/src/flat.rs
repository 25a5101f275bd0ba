//! The model's gradients and running state as one flat `f32` buffer, and back.
//!
//! The all-reduce works on one contiguous buffer in three sections:
//! 1. the trainable parameters' gradients in the module's visiting order (fixed by the
//!    model's structure, so the same on every replica). Frozen parameters are left out (they
//!    have no gradient); a trainable parameter the backward pass did not reach contributes
//!    zeros. The sum is divided by the number of data ranks.
//! 2. the BatchNorm running statistics, broadcast from rank 0 (PyTorch DDP's default): each
//!    replica normalises with its own batch statistics; rank 0 puts its running statistics
//!    here and the others zeros, so the sum is rank 0's values exactly.
//! 3. running state that follows the batch linearly, averaged over the data ranks: ManyDepth's
//!    adaptive depth-bin range (`depth_bin_range`). Each replica blends in its own batch's
//!    teacher range from the same starting value, so the mean of the replicas' updates is the
//!    update the whole global batch would have made (up to the 0.1 m floor, applied per
//!    replica) and every replica ends the step with the same range.

use burn::module::{Module, ModuleMapper, ModuleVisitor, Param};
use burn::optim::GradientsParams;
use burn::tensor::{Device, Tensor, TensorData};
use sha2::{Digest, Sha256};

/// How replicas agree on a float tensor that is running state, not a parameter.
#[derive(Clone, Copy, PartialEq, Eq)]
enum State {
    /// Rank 0's value (BatchNorm running statistics).
    Broadcast,
    /// The mean over data ranks (ManyDepth's depth-bin range).
    Averaged,
}

/// The running state a visited float tensor is, from its field name; `None` for parameters.
fn state_of(path: &[String]) -> Option<State> {
    match path.last().map(String::as_str) {
        Some("running_mean" | "running_var") => Some(State::Broadcast),
        Some("depth_bin_range") => Some(State::Averaged),
        _ => None,
    }
}

/// A flat gradient + state vector and where its sections are.
#[derive(Debug, Clone, PartialEq)]
pub struct FlatGradients {
    pub values: Vec<f32>,
    /// `values[..gradient_len]` are gradients, then the broadcast BatchNorm statistics, then
    /// the last `averaged_len` values: the state averaged over data ranks.
    pub gradient_len: usize,
    pub averaged_len: usize,
    /// Trainable parameters the backward pass did not reach on this replica.
    pub missing: usize,
}

impl FlatGradients {
    /// After the all-reduce sum over `data_world` data ranks: the gradients' and the
    /// averaged state's means (the broadcast section is already rank 0's value).
    pub fn average(&mut self, data_world: usize) {
        let scale = 1.0 / data_world as f32;
        let averaged_from = self.values.len() - self.averaged_len;
        self.values[..self.gradient_len]
            .iter_mut()
            .for_each(|g| *g *= scale);
        self.values[averaged_from..]
            .iter_mut()
            .for_each(|v| *v *= scale);
    }

    /// Whether every gradient value is finite (the state sections are not looked at).
    pub fn gradients_are_finite(&self) -> bool {
        self.values[..self.gradient_len]
            .iter()
            .all(|g| g.is_finite())
    }

    /// Adds another data rank's vector of the same model (the sum the all-reduce makes).
    pub fn add(&mut self, other: &FlatGradients) {
        assert_eq!(
            (self.values.len(), self.gradient_len, self.averaged_len),
            (other.values.len(), other.gradient_len, other.averaged_len),
            "flat gradients of another model"
        );
        self.values
            .iter_mut()
            .zip(&other.values)
            .for_each(|(a, b)| *a += b);
        self.missing = self.missing.max(other.missing);
    }
}

struct Flatten<'a> {
    grads: &'a GradientsParams,
    path: Vec<String>,
    gradients: Vec<f32>,
    buffers: Vec<f32>,
    averaged: Vec<f32>,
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
        match state_of(&self.path) {
            Some(State::Broadcast) if self.with_buffers => {
                self.buffers.extend(tensor_values(param.val()));
                return;
            }
            Some(State::Broadcast) => {
                self.buffers.resize(self.buffers.len() + n, 0.0);
                return;
            }
            Some(State::Averaged) => {
                self.averaged.extend(tensor_values(param.val()));
                return;
            }
            None => {}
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
/// `with_buffers` (rank 0) or zeros in their place (the other ranks), and the averaged state.
///
/// `model` must be the autodiff model the gradients belong to, with its running statistics
/// synchronised (see [`sync_running_statistics`]).
pub fn flatten<M: Module>(model: &M, grads: &GradientsParams, with_buffers: bool) -> FlatGradients {
    let mut v = Flatten {
        grads,
        path: Vec::new(),
        gradients: Vec::new(),
        buffers: Vec::new(),
        averaged: Vec::new(),
        missing: 0,
        with_buffers,
    };
    model.visit(&mut v);
    let gradient_len = v.gradients.len();
    let averaged_len = v.averaged.len();
    let mut values = v.gradients;
    values.extend(v.buffers);
    values.extend(v.averaged);
    FlatGradients {
        values,
        gradient_len,
        averaged_len,
        missing: v.missing,
    }
}

/// `model`'s running state alone (an empty gradient section), e.g. to put back with
/// [`set_running_statistics`] after a rollback: burn's running state is shared between
/// clones of a module, so a clone alone does not keep its values.
pub fn running_statistics<M: Module>(model: &M) -> FlatGradients {
    struct Buffers {
        path: Vec<String>,
        values: Vec<f32>,
        averaged: Vec<f32>,
    }
    impl ModuleVisitor for Buffers {
        fn enter_module(&mut self, name: &str, _container_type: &str) {
            self.path.push(name.to_string());
        }
        fn exit_module(&mut self, _name: &str, _container_type: &str) {
            self.path.pop();
        }
        fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
            match state_of(&self.path) {
                Some(State::Broadcast) => self.values.extend(tensor_values(param.val())),
                Some(State::Averaged) => self.averaged.extend(tensor_values(param.val())),
                None => {}
            }
        }
    }
    let mut b = Buffers {
        path: Vec::new(),
        values: Vec::new(),
        averaged: Vec::new(),
    };
    model.visit(&mut b);
    let averaged_len = b.averaged.len();
    b.values.extend(b.averaged);
    FlatGradients {
        values: b.values,
        gradient_len: 0,
        averaged_len,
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
        if state_of(&self.path).is_some() || !param.is_require_grad() {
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
    broadcast: &'a [f32],
    averaged: &'a [f32],
    /// Values taken from each section so far.
    taken: [usize; 2],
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
        let (section, values) = match state_of(&self.path) {
            None => return param,
            Some(State::Broadcast) => (0, self.broadcast),
            Some(State::Averaged) => (1, self.averaged),
        };
        let shape = param.shape();
        let n = shape.num_elements();
        let from = self.taken[section];
        let slice = values[from..from + n].to_vec();
        self.taken[section] += n;
        param.map(|t| {
            let device = t.device();
            Tensor::from_data(TensorData::new(slice, shape), &device)
        })
    }
}

/// Writes the running-state sections of `flat` (rank 0's BatchNorm statistics, the
/// averaged state) into `model`.
pub fn set_running_statistics<M: Module>(model: M, flat: &FlatGradients) -> M {
    let averaged_from = flat.values.len() - flat.averaged_len;
    let mut m = SetBuffers {
        broadcast: &flat.values[flat.gradient_len..averaged_from],
        averaged: &flat.values[averaged_from..],
        taken: [0, 0],
        path: Vec::new(),
    };
    let model = model.map(&mut m);
    assert_eq!(
        m.taken,
        [averaged_from - flat.gradient_len, flat.averaged_len],
        "running state of another model"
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

#[cfg(test)]
mod tests {
    use super::FlatGradients;

    #[test]
    fn only_the_gradient_section_decides_finiteness() {
        let mut flat = FlatGradients {
            values: vec![1.0, -2.0, 0.5, 3.0],
            gradient_len: 2,
            averaged_len: 1,
            missing: 0,
        };
        assert!(flat.gradients_are_finite());
        flat.values[2] = f32::NAN; // a running statistic, not a gradient
        assert!(flat.gradients_are_finite());
        for bad in [f32::NAN, f32::INFINITY, f32::NEG_INFINITY] {
            flat.values[1] = bad;
            assert!(!flat.gradients_are_finite(), "{bad}");
        }
    }
}
