//! Synchronised BatchNorm: two replicas, each on its own thread with half the batch, give the
//! outputs, input gradients, summed parameter gradients and running statistics of one
//! BatchNorm over the whole batch.

use std::sync::{Arc, Barrier, Mutex};

use burn::module::Param;
use burn::nn::{BatchNorm, BatchNormConfig};
use burn::tensor::{Device, Tensor, TensorData};
use scipad_model::sync_bn::{self, ReplicaSum};

/// Replicas on threads of one process: each adds its buffer into a shared slot per call, and
/// reads the sum once all have (summed in rank order, so every replica gets the same bits).
struct ThreadGroup {
    world: usize,
    slots: Mutex<Vec<Vec<f32>>>,
    barrier: Barrier,
    calls: Mutex<Vec<usize>>,
}

struct Member {
    group: Arc<ThreadGroup>,
    rank: usize,
}

impl ReplicaSum for Member {
    fn sum(&self, values: &mut [f32]) {
        let g = &self.group;
        g.slots.lock().unwrap()[self.rank] = values.to_vec();
        g.barrier.wait();
        {
            let slots = g.slots.lock().unwrap();
            for (i, v) in values.iter_mut().enumerate() {
                *v = (0..g.world).map(|r| slots[r][i]).sum();
            }
        }
        g.calls.lock().unwrap()[self.rank] += 1;
        g.barrier.wait(); // nobody overwrites a slot before all have read it
    }
}

fn normals(seed: u64, n: usize) -> Vec<f32> {
    let mut s = seed
        .wrapping_mul(6364136223846793005)
        .wrapping_add(1442695040888963407);
    let mut next = || {
        s = s
            .wrapping_mul(6364136223846793005)
            .wrapping_add(1442695040888963407);
        ((s >> 40) as f32 / (1u64 << 24) as f32) - 0.5
    };
    (0..n).map(|_| next() + next() + next()).collect()
}

fn values<const D: usize>(t: Tensor<D>) -> Vec<f32> {
    t.into_data().convert::<f32>().try_to_vec::<f32>().unwrap()
}

fn tensor4(v: Vec<f32>, shape: [usize; 4], device: &Device) -> Tensor<4> {
    Tensor::from_data(TensorData::new(v, shape), device)
}

const C: usize = 3;
const SHAPE: [usize; 4] = [4, C, 5, 6];

/// One replica's step: BatchNorm over `x` (samples `lo..hi` of the batch), loss Σ y·w.
/// Returns y, ∂L/∂x, ∂L/∂γ, ∂L/∂β, running mean and running variance.
fn step(
    bn: &BatchNorm,
    lo: usize,
    hi: usize,
    device: &Device,
    member: Option<Member>,
) -> [Vec<f32>; 6] {
    let per_sample = SHAPE[1] * SHAPE[2] * SHAPE[3];
    let x_all = normals(1, SHAPE[0] * per_sample);
    // Offsets and scales per channel, so the statistics are far from 0 and 1.
    let x_all: Vec<f32> = x_all
        .iter()
        .enumerate()
        .map(|(i, v)| {
            let ch = (i / (SHAPE[2] * SHAPE[3])) % C;
            v * (1.0 + ch as f32) + 2.0 * ch as f32 - 1.0
        })
        .collect();
    let w_all = normals(2, SHAPE[0] * per_sample);
    let shape = [hi - lo, SHAPE[1], SHAPE[2], SHAPE[3]];
    let x = tensor4(
        x_all[lo * per_sample..hi * per_sample].to_vec(),
        shape,
        device,
    )
    .require_grad();
    let w = tensor4(
        w_all[lo * per_sample..hi * per_sample].to_vec(),
        shape,
        device,
    );
    let _scope = member.map(|m| sync_bn::scope(Arc::new(m)));
    let y = sync_bn::batch_norm(bn, x.clone());
    let grads = (y.clone() * w).sum().backward();
    [
        values(y),
        values(x.grad(&grads).unwrap()),
        values(bn.gamma.grad(&grads).unwrap()),
        values(bn.beta.grad(&grads).unwrap()),
        values(bn.running_mean.value()),
        values(bn.running_var.value()),
    ]
}

fn close(a: &[f32], b: &[f32], what: &str) {
    assert_eq!(a.len(), b.len(), "{what}: lengths");
    let scale = b.iter().map(|v| v.abs()).fold(1e-3, f32::max);
    let worst = a
        .iter()
        .zip(b)
        .map(|(x, y)| (x - y).abs())
        .fold(0.0, f32::max);
    assert!(
        worst <= 2e-5 * scale.max(1.0),
        "{what}: differs by {worst:e} (scale {scale:e})"
    );
}

fn bn(device: &Device) -> BatchNorm {
    let mut bn = BatchNormConfig::new(C).init(device);
    // γ, β away from 1, 0 so the output and their gradients depend on them.
    bn.gamma = Param::from_tensor(Tensor::<1>::from_floats([0.5, 1.5, -0.7], device));
    bn.beta = Param::from_tensor(Tensor::<1>::from_floats([0.1, -0.2, 0.3], device));
    bn
}

#[test]
fn two_replicas_with_half_batches_equal_one_batch_norm_over_the_whole_batch() {
    let device = Device::flex().autodiff();
    let whole = step(&bn(&device), 0, SHAPE[0], &device, None);

    let group = Arc::new(ThreadGroup {
        world: 2,
        slots: Mutex::new(vec![Vec::new(); 2]),
        barrier: Barrier::new(2),
        calls: Mutex::new(vec![0; 2]),
    });
    let halves: Vec<[Vec<f32>; 6]> = std::thread::scope(|s| {
        let handles: Vec<_> = (0..2)
            .map(|rank| {
                let group = group.clone();
                let device = device.clone();
                s.spawn(move || {
                    let member = Member { group, rank };
                    step(&bn(&device), rank * 2, rank * 2 + 2, &device, Some(member))
                })
            })
            .collect();
        handles.into_iter().map(|h| h.join().unwrap()).collect()
    });
    // One sum in the forward, one in the backward.
    assert_eq!(*group.calls.lock().unwrap(), vec![2, 2]);

    let cat = |i: usize| [halves[0][i].clone(), halves[1][i].clone()].concat();
    close(&cat(0), &whole[0], "output");
    close(&cat(1), &whole[1], "input gradient");
    let summed = |i: usize| -> Vec<f32> {
        halves[0][i]
            .iter()
            .zip(&halves[1][i])
            .map(|(a, b)| a + b)
            .collect()
    };
    close(
        &summed(2),
        &whole[2],
        "gamma gradient (summed over replicas)",
    );
    close(
        &summed(3),
        &whole[3],
        "beta gradient (summed over replicas)",
    );
    for r in 0..2 {
        close(&halves[r][4], &whole[4], "running mean");
        close(&halves[r][5], &whole[5], "running variance");
    }
    // The check is not vacuous: a replica's own half-batch statistics give another output.
    let alone = step(&bn(&device), 0, 2, &device, None);
    let worst = alone[0]
        .iter()
        .zip(&whole[0])
        .map(|(a, b)| (a - b).abs())
        .fold(0.0, f32::max);
    assert!(
        worst > 1e-2,
        "half-batch statistics are too close ({worst:e})"
    );
}

#[test]
fn outside_a_scope_and_in_inference_mode_it_is_plain_batch_norm() {
    let device = Device::flex().autodiff();
    let x = tensor4(normals(3, 2 * C * 4 * 4), [2, C, 4, 4], &device);
    let a = bn(&device);
    let b = bn(&device);
    assert_eq!(
        values(sync_bn::batch_norm(&a, x.clone())),
        values(b.forward(x.clone()))
    );
    // Inference (no autodiff device) inside a scope never calls the group.
    struct Never;
    impl ReplicaSum for Never {
        fn sum(&self, _: &mut [f32]) {
            panic!("an inference-mode BatchNorm synchronised");
        }
    }
    let _scope = sync_bn::scope(Arc::new(Never));
    let plain = Device::flex();
    let x = tensor4(normals(3, 2 * C * 4 * 4), [2, C, 4, 4], &plain);
    let c = bn(&plain);
    assert_eq!(
        values(sync_bn::batch_norm(&c, x.clone())),
        values(c.forward(x))
    );
}
