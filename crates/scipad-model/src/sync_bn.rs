//! Synchronised BatchNorm (`model.batch_norm = "sync"`): training-mode batch statistics over
//! the batches of every replica together, as PyTorch's `SyncBatchNorm`.
//!
//! Per channel each replica sums `x − K` and `(x − K)²` over its batch and pixels, those sums
//! and the element count are summed over the replicas, and the mean and the biased variance
//! follow. `K` is the layer's running mean, the same on every replica (rank 0's is broadcast
//! each step), so the one-pass formula does not cancel catastrophically once the running
//! mean has caught up. The running statistics are then updated as burn's `BatchNorm` does.
//!
//! The sum over replicas is a differentiable op ([`ReplicaSumOps`]): its backward sums the
//! incoming gradient over the replicas too. That is exactly the gradient that flows through
//! the shared statistics (every replica's loss depends on every replica's inputs), so with
//! the gradient averaging on top, each replica applies the gradient of the whole batch's
//! loss. Two collectives per layer and step, one in the forward and one in the backward;
//! they come in the same order on every replica because the graphs are the same and burn's
//! backward order is a function of the graph (`GraphTraversal::collect_steps`).
//!
//! Who the replicas are is the caller's business: the distributed worker opens a [`scope`]
//! with its gRPC ring around the step. Outside a scope (one process) [`batch_norm`] is plain
//! BatchNorm. The scope is per thread, like [`crate::precision`]'s; the backward keeps the
//! group it was recorded with.

use std::cell::RefCell;
use std::sync::Arc;

use burn::backend::autodiff::checkpoint::base::Checkpointer;
use burn::backend::autodiff::checkpoint::strategy::CheckpointStrategy;
use burn::backend::autodiff::grads::Gradients;
use burn::backend::autodiff::ops::{unary, Backward, Ops, OpsKind};
use burn::backend::tensor::FloatTensor;
use burn::backend::{Autodiff, Backend, Dispatch, TensorMetadata};
use burn::nn::BatchNorm;
use burn::tensor::{try_read_sync, Tensor, TensorData};

/// Sums a small float32 buffer element-wise over all replicas, in place, with the same bits
/// on every replica. Every replica calls it the same number of times, in the same order,
/// with buffers of the same length.
///
/// It is called inside the forward and backward passes, where no error can be returned: an
/// implementation that fails leaves `values` as they are, remembers the failure and fails
/// fast from then on; its owner reports it after the step (the step is then discarded).
pub trait ReplicaSum: Send + Sync {
    fn sum(&self, values: &mut [f32]);
}

thread_local! {
    static GROUP: RefCell<Option<Arc<dyn ReplicaSum>>> = const { RefCell::new(None) };
}

/// Restores the previous group when dropped.
#[must_use = "the group is left when the guard is dropped"]
pub struct SyncScope {
    previous: Option<Arc<dyn ReplicaSum>>,
}

impl Drop for SyncScope {
    fn drop(&mut self) {
        let previous = self.previous.take();
        GROUP.with(|g| *g.borrow_mut() = previous);
    }
}

/// Synchronises this thread's training-mode BatchNorms over `group` until the guard is dropped.
pub fn scope(group: Arc<dyn ReplicaSum>) -> SyncScope {
    SyncScope {
        previous: GROUP.with(|g| g.borrow_mut().replace(group)),
    }
}

fn current() -> Option<Arc<dyn ReplicaSum>> {
    GROUP.with(|g| g.borrow().clone())
}

/// `bn.forward(x)`, with the statistics of every replica's batch inside a [`scope`].
///
/// Layers that would not use batch statistics (inference mode, no autodiff, a frozen
/// `training` flag) behave exactly as `BatchNorm::forward`.
pub fn batch_norm<const D: usize>(bn: &BatchNorm, x: Tensor<D>) -> Tensor<D> {
    let training = x.device().is_autodiff() && bn.training.is_enabled();
    if training && current().is_some() {
        synchronised(bn, x)
    } else {
        bn.forward(x)
    }
}

fn synchronised<const D: usize>(bn: &BatchNorm, x: Tensor<D>) -> Tensor<D> {
    let dims = x.dims();
    let c = dims[1];
    let device = x.device();
    let count = (dims.iter().product::<usize>() / c) as f32;
    // [1, C, 1, ...]: broadcasts a per-channel vector over the input.
    let mut channel_shape = [1usize; D];
    channel_shape[1] = c;
    let per_channel = |t: Tensor<1>| t.reshape(channel_shape);
    let channel_sum = |t: Tensor<D>| -> Tensor<1> {
        t.swap_dims(0, 1)
            .flatten::<2>(1, D - 1)
            .sum_dim(1)
            .reshape([c])
    };

    let shift = bn.running_mean.value_sync().to_device(&device).detach();
    let centred = x.clone() - per_channel(shift.clone());
    let local = Tensor::cat(
        vec![
            channel_sum(centred.clone()),
            channel_sum(centred.clone() * centred),
            Tensor::<1>::from_floats([count], &device),
        ],
        0,
    );
    let total = Tensor::<1>::from_dispatch(<Dispatch as ReplicaSumOps>::replica_sum(
        local.into_dispatch(),
    ));
    let n = total.clone().slice(2 * c..2 * c + 1);
    let shifted_mean = total.clone().slice(0..c) / n.clone();
    let variance =
        (total.slice(c..2 * c) / n - shifted_mean.clone() * shifted_mean.clone()).clamp_min(0.0);
    let mean = shifted_mean + shift.clone();

    let inv_std = (variance.clone() + bn.epsilon).sqrt().recip();
    let output = (x - per_channel(mean.clone())) * per_channel(inv_std * bn.gamma.val())
        + per_channel(bn.beta.val());

    let momentum = bn.momentum;
    let running_var = bn.running_var.value_sync().to_device(&device);
    // `shift` is the running mean, read once.
    bn.running_mean
        .update((shift.mul_scalar(1.0 - momentum) + mean.detach().mul_scalar(momentum)).detach());
    bn.running_var.update(
        (running_var.mul_scalar(1.0 - momentum) + variance.detach().mul_scalar(momentum)).detach(),
    );
    output
}

pub use ops::ReplicaSumOps;

// The macro's generated code does not carry an `allow`, and NdArray (deprecated in burn
// 0.22) is still one of the product's backends: hence the module.
#[allow(deprecated)]
mod ops {
    use burn::backend::tensor::FloatTensor;
    use burn::backend::{backend_extension, Backend};

    /// The sum of a tensor over the replicas of this thread's [`super::scope`], through the host.
    #[backend_extension(
        Flex,
        NdArray,
        Cube: cfg(any(feature = "cuda", feature = "wgpu", feature = "cpu")),
        Autodiff
    )]
    pub trait ReplicaSumOps: Backend {
        /// Sums `tensor` over the replicas; with no scope, returns it unchanged.
        fn replica_sum(tensor: FloatTensor<Self>) -> FloatTensor<Self> {
            match super::current() {
                Some(group) => super::host_sum::<Self>(tensor, group.as_ref()),
                None => tensor,
            }
        }
    }

    impl ReplicaSumOps for burn::backend::Flex {}
    impl ReplicaSumOps for burn::backend::NdArray {}
    #[cfg(any(feature = "cuda", feature = "wgpu", feature = "cpu"))]
    impl ReplicaSumOps for burn::backend::Cube {}
}

/// The group a recorded sum was made with, for its backward.
#[derive(Clone)]
struct Group(Arc<dyn ReplicaSum>);

impl std::fmt::Debug for Group {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str("ReplicaSum group")
    }
}

#[derive(Debug)]
struct ReplicaSumBackward;

impl<B: Backend> Backward<B, 1> for ReplicaSumBackward {
    type State = Group;

    fn backward(self, ops: Ops<Self::State, 1>, grads: &mut Gradients, _: &mut Checkpointer) {
        let group = ops.state.clone();
        // y = Σ_replicas x  ⇒  ∂L/∂x_r = Σ_replicas ∂L_s/∂y (every replica's loss sees y).
        unary::<B, _>(ops.parents, ops.node, grads, |grad| {
            host_sum::<B>(grad, group.0.as_ref())
        });
    }
}

impl<B: Backend + ReplicaSumOps, C: CheckpointStrategy> ReplicaSumOps for Autodiff<B, C> {
    fn replica_sum(tensor: FloatTensor<Self>) -> FloatTensor<Self> {
        let Some(group) = current() else {
            return tensor;
        };
        let (primitive, node) = tensor.into_parts();
        let output = host_sum::<B>(primitive, group.as_ref());
        match ReplicaSumBackward
            .prepare::<C>([node])
            .compute_bound()
            .stateful()
        {
            OpsKind::Tracked(prep) => prep.finish(Group(group), output),
            OpsKind::UnTracked(prep) => prep.finish(output),
        }
    }
}

/// Reads `tensor` to the host, sums it over `group` and puts it back on its device.
fn host_sum<B: Backend>(tensor: FloatTensor<B>, group: &dyn ReplicaSum) -> FloatTensor<B> {
    let device = tensor.device();
    let data = try_read_sync(B::float_into_data(tensor))
        .expect("a BatchNorm statistic is readable synchronously")
        .expect("reading a BatchNorm statistic back from the device");
    let shape = data.shape().clone();
    let mut values = data
        .convert::<f32>()
        .try_into_vec::<f32>()
        .expect("float32 after conversion");
    group.sum(&mut values);
    B::float_from_data(TensorData::new(values, shape), &device)
}
