//! The ring all-reduce over real gRPC on loopback, the flat gradient layout, the launcher
//! environment contracts.

use std::time::Duration;

use scipad_dist::env::read_launch_env;
use scipad_dist::ring::{RingInbox, RingMember, RingPlace, CHUNK_ELEMENTS};
use scipad_dist::security::Security;
use tokio_stream::wrappers::TcpListenerStream;

/// Starts `world` ring members on loopback, each with its own gRPC server, `stripes`
/// connections per link.
async fn ring(world: usize, stripes: usize) -> Vec<RingMember> {
    let mut listeners = Vec::new();
    let mut peers = Vec::new();
    for _ in 0..world {
        let l = tokio::net::TcpListener::bind("127.0.0.1:0").await.unwrap();
        peers.push(l.local_addr().unwrap().to_string());
        listeners.push(l);
    }
    let mut inboxes = Vec::new();
    for l in listeners {
        let (inbox, rx) = RingInbox::new();
        tokio::spawn(
            scipad_dist::ring::server_builder()
                .add_service(inbox.into_service())
                .serve_with_incoming(TcpListenerStream::new(l)),
        );
        inboxes.push(rx);
    }
    let mut members = Vec::new();
    for (rank, rx) in inboxes.into_iter().enumerate() {
        members.push(
            RingMember::connect(
                RingPlace {
                    rank,
                    world,
                    generation: 7,
                    peers: &peers,
                    stripes,
                },
                rx,
                Duration::from_secs(10),
                &Security::insecure(),
            )
            .await
            .unwrap(),
        );
    }
    members
}

fn input(rank: usize, len: usize) -> Vec<f32> {
    (0..len)
        .map(|i| ((i * 7919 + rank * 104_729) % 1000) as f32 * 0.001 - 0.37 * rank as f32)
        .collect()
}

async fn reduce_all(members: Vec<RingMember>, len: usize, step: u64) -> Vec<Vec<f32>> {
    let tasks: Vec<_> = members
        .into_iter()
        .enumerate()
        .map(|(rank, m)| {
            tokio::spawn(async move {
                let mut data = input(rank, len);
                let stats = m.all_reduce_sum(step, &mut data).await.unwrap();
                (data, stats, m)
            })
        })
        .collect();
    let mut out = Vec::new();
    for t in tasks {
        out.push(t.await.unwrap().0);
    }
    out
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn ring_all_reduce_sums_and_every_replica_gets_the_same_bits() {
    // Lengths that do not divide by the world or the chunk size, and one smaller than the world.
    // Striped: 4 stripes of a buffer of 4 chunks and a bit, 2 of one of 2 (a stripe is never
    // under a chunk), and one stripe of a buffer under a chunk.
    for (world, len, stripes) in [
        (2, 2 * CHUNK_ELEMENTS + 13, 1),
        (3, 100_003, 1),
        (4, 3, 1),
        (1, 10, 1),
        (2, 4 * CHUNK_ELEMENTS + 5, 4),
        (3, 2 * CHUNK_ELEMENTS + 13, 4),
        (2, 1000, 4),
    ] {
        let members = ring(world, stripes).await;
        if world > 1 {
            let used = stripes.min(len / CHUNK_ELEMENTS).max(1);
            assert_eq!(
                members[0].stripes_for(len),
                used,
                "world {world}, {len} elements"
            );
        }
        let out = reduce_all(members, len, 1).await;
        let inputs: Vec<Vec<f32>> = (0..world).map(|r| input(r, len)).collect();
        let expected: Vec<f64> = (0..len)
            .map(|i| inputs.iter().map(|x| x[i] as f64).sum())
            .collect();
        for (rank, got) in out.iter().enumerate() {
            assert_eq!(got.len(), len);
            for i in 0..len {
                assert!(
                    (got[i] as f64 - expected[i]).abs() <= 1e-5 * (1.0 + expected[i].abs()),
                    "world {world} rank {rank} element {i}: {} vs {}",
                    got[i],
                    expected[i]
                );
            }
            // Bitwise identical on every replica: the fixed reduction order.
            assert!(
                got.iter()
                    .zip(&out[0])
                    .all(|(a, b)| a.to_bits() == b.to_bits()),
                "world {world}: rank {rank} differs from rank 0"
            );
        }
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn ring_refuses_traffic_of_another_step() {
    let members = ring(2, 1).await;
    let mut it = members.into_iter();
    let (a, b) = (it.next().unwrap(), it.next().unwrap());
    let ta = tokio::spawn(async move {
        let mut d = vec![1.0f32; 1000];
        a.all_reduce_sum(1, &mut d).await
    });
    let tb = tokio::spawn(async move {
        let mut d = vec![1.0f32; 1000];
        b.all_reduce_sum(2, &mut d).await
    });
    let (ra, rb) = (ta.await.unwrap(), tb.await.unwrap());
    let err = ra
        .err()
        .or(rb.err())
        .expect("mismatched steps must fail")
        .to_string();
    assert!(err.contains("unexpected ring chunk"), "{err}");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn an_unreachable_peer_is_a_clear_error() {
    let l = std::net::TcpListener::bind("127.0.0.1:0").unwrap();
    let dead = l.local_addr().unwrap().to_string();
    drop(l);
    let (_inbox, rx) = RingInbox::new();
    let peers = vec!["127.0.0.1:1".to_string(), dead.clone()];
    let err = RingMember::connect(
        RingPlace {
            rank: 0,
            world: 2,
            generation: 1,
            peers: &peers,
            stripes: 1,
        },
        rx,
        Duration::from_millis(500),
        &Security::insecure(),
    )
    .await
    .err()
    .expect("nobody listens there")
    .to_string();
    assert!(err.contains(&dead) && err.contains("cannot reach"), "{err}");
}

#[test]
fn launcher_environments() {
    let env = |pairs: &'static [(&'static str, &'static str)]| {
        move |k: &str| {
            pairs
                .iter()
                .find(|(n, _)| *n == k)
                .map(|(_, v)| v.to_string())
        }
    };
    let torchrun = read_launch_env(env(&[
        ("RANK", "3"),
        ("WORLD_SIZE", "8"),
        ("MASTER_ADDR", "10.0.0.1"),
        ("MASTER_PORT", "29500"),
    ]))
    .unwrap();
    assert_eq!((torchrun.rank, torchrun.world_size), (Some(3), Some(8)));
    assert_eq!(torchrun.coordinator.as_deref(), Some("10.0.0.1:29500"));
    let kubeflow = read_launch_env(env(&[
        ("PET_NODE_RANK", "1"),
        ("PET_NNODES", "2"),
        ("PET_MASTER_ADDR", "job-0"),
        ("PET_MASTER_PORT", "23456"),
    ]))
    .unwrap();
    assert_eq!((kubeflow.rank, kubeflow.world_size), (Some(1), Some(2)));
    assert_eq!(kubeflow.coordinator.as_deref(), Some("job-0:23456"));
    let slurm = read_launch_env(env(&[("SLURM_PROCID", "5"), ("SLURM_NTASKS", "6")])).unwrap();
    assert_eq!(
        (slurm.rank, slurm.world_size, slurm.coordinator),
        (Some(5), Some(6), None)
    );
    let indexed = read_launch_env(env(&[("JOB_COMPLETION_INDEX", "2")])).unwrap();
    assert_eq!(indexed.rank, Some(2));
    let bad = read_launch_env(env(&[("RANK", "two")]))
        .unwrap_err()
        .to_string();
    assert!(bad.contains("RANK") && bad.contains("two"), "{bad}");
}

mod batch_norm_policy {
    use burn::module::Module;
    use burn::nn::{BatchNorm, BatchNormConfig, Linear, LinearConfig};
    use burn::optim::GradientsParams;
    use burn::tensor::{Device, Distribution, Tensor};
    use scipad_dist::flat::{
        flatten, gradient_device, set_running_statistics, sync_running_statistics, unflatten,
    };

    #[derive(Module, Debug)]
    struct Net {
        linear: Linear,
        norm: BatchNorm,
    }

    fn replica(seed: u64, device: &Device) -> Net {
        device.seed(seed);
        Net {
            linear: LinearConfig::new(3, 4).init(device),
            norm: BatchNormConfig::new(4).init(device),
        }
    }

    fn step(net: &Net, device: &Device, seed: u64) -> GradientsParams {
        device.seed(seed);
        let x = Tensor::<2>::random([6, 3], Distribution::Normal(0.0, 1.0), device);
        let y = net
            .norm
            .forward(net.linear.forward(x).reshape([6, 4, 1]))
            .sum();
        GradientsParams::from_grads(y.backward(), net)
    }

    fn running_mean(net: &Net) -> Vec<f32> {
        net.norm
            .running_mean
            .value()
            .into_data()
            .try_to_vec::<f32>()
            .unwrap()
    }

    /// Replicas see different batches, so their running statistics drift apart; after the
    /// buffer section of the all-reduce (rank 0's values, zeros from the others) every replica
    /// holds rank 0's statistics exactly, and the gradient section is the plain sum.
    #[test]
    fn rank_zero_running_statistics_reach_every_replica() {
        let device = Device::flex().autodiff();
        let nets = [replica(1, &device), replica(1, &device)];
        let grads = [step(&nets[0], &device, 10), step(&nets[1], &device, 20)];
        for n in &nets {
            sync_running_statistics(n);
        }
        let rank0_stats = running_mean(&nets[0]);
        assert_ne!(
            rank0_stats,
            running_mean(&nets[1]),
            "different batches, different statistics"
        );
        let flats = [
            flatten(&nets[0], &grads[0], true),
            flatten(&nets[1], &grads[1], false),
        ];
        assert_eq!(flats[0].gradient_len, flats[1].gradient_len);
        assert_eq!(
            flats[0].gradient_len,
            3 * 4 + 4 + 4 + 4,
            "linear weight+bias, gamma, beta"
        );
        assert!(flats[1].values[flats[1].gradient_len..]
            .iter()
            .all(|v| *v == 0.0));
        let mut sum = flats[0].clone();
        for (s, o) in sum.values.iter_mut().zip(&flats[1].values) {
            *s += o;
        }
        let weight_grad = |g: &GradientsParams, net: &Net| {
            g.get::<2>(net.linear.weight.id)
                .unwrap()
                .into_data()
                .try_to_vec::<f32>()
                .unwrap()
        };
        let expected: Vec<f32> = weight_grad(&grads[0], &nets[0])
            .iter()
            .zip(weight_grad(&grads[1], &nets[1]))
            .map(|(a, b)| a + b)
            .collect();
        for (net, grads) in nets.into_iter().zip(&grads) {
            let inner = gradient_device(&net, grads).unwrap();
            let back = unflatten(&net, &sum, &inner);
            assert_eq!(weight_grad(&back, &net), expected);
            let net = set_running_statistics(net, &sum);
            assert_eq!(running_mean(&net), rank0_stats);
        }
    }
}

/// ManyDepth's depth-bin range is averaged over the data ranks, not broadcast: every replica
/// ends the step with the range the whole global batch would have given, and a rollback puts
/// it back (burn shares running state between clones, so a clone alone would not).
mod averaged_state {
    use burn::module::Module;
    use burn::tensor::{Device, Tensor, TensorData};
    use scipad_dist::flat::{
        flatten, running_statistics, set_running_statistics, sync_running_statistics,
    };
    use scipad_train::config::{DepthNetKind, TrainConfig};
    use scipad_train::model::{build_model, ScipadModel};

    fn range(model: &ScipadModel) -> (f64, f64) {
        let t = model.multi.as_ref().unwrap().depth_bin_tracker();
        (t.min_depth, t.max_depth)
    }

    fn teacher_depth(value: f32, device: &Device) -> Tensor<4> {
        Tensor::from_data(TensorData::new(vec![value; 2 * 64], [2, 1, 8, 8]), device)
    }

    #[test]
    fn the_depth_bin_range_is_the_mean_of_the_replicas_updates() {
        let device = Device::default();
        let mut config = TrainConfig::default().model;
        config.depth = DepthNetKind::Manydepth;
        config.size = scipad_train::config::SizeConfig::Tiny;
        let replicas: Vec<ScipadModel> = (0..2)
            .map(|_| {
                device.seed(1);
                build_model(&config, &device).unwrap().0
            })
            .collect();
        let start = range(&replicas[0]);
        let before = running_statistics(&replicas[0]);
        assert_eq!(before.averaged_len, 2, "the range is the averaged section");
        // Different batches: the teacher sees 2 m everywhere on one replica, 6 m on the other.
        for (model, depth) in replicas.iter().zip([2.0, 6.0]) {
            model
                .multi
                .as_ref()
                .unwrap()
                .record_teacher_depth(teacher_depth(depth, &device));
            sync_running_statistics(model);
        }
        assert_ne!(range(&replicas[0]), range(&replicas[1]));
        let grads = burn::optim::GradientsParams::new();
        let mut sum = flatten(&replicas[0], &grads, true);
        sum.add(&flatten(&replicas[1], &grads, false));
        sum.average(2);
        // One update with the global batch's mean range (4 m): min 0.9 · 4, max 1.1 · 4.
        let expected = (
            start.0 * 0.99 + 0.9 * 4.0 * 0.01,
            start.1 * 0.99 + 1.1 * 4.0 * 0.01,
        );
        for model in replicas {
            let model = set_running_statistics(model, &sum);
            let (min, max) = range(&model);
            assert!(
                (min - expected.0).abs() < 1e-5 && (max - expected.1).abs() < 1e-5,
                "({min}, {max}) vs {expected:?}"
            );
            // Rolled back to the step's start.
            let model = set_running_statistics(model, &before);
            assert_eq!(range(&model), start);
            let _ = model.valid();
        }
    }
}

/// Synchronised BatchNorm's sums over a real ring, called from the trainer's (non-async)
/// threads as the forward and backward passes do.
mod batch_norm_statistics {
    use std::sync::Arc;
    use std::time::Duration;

    use scipad_dist::ring::RingStatistics;
    use scipad_model::sync_bn::ReplicaSum;

    /// Runs `calls(rank)` sums on each of two ring members' own threads; returns each
    /// rank's buffers and `finish_step` outcome.
    #[allow(clippy::type_complexity)]
    fn run(calls: fn(usize) -> Vec<Vec<f32>>) -> Vec<(Vec<Vec<f32>>, Result<(u64, f64), String>)> {
        let rt = tokio::runtime::Builder::new_multi_thread()
            .worker_threads(2)
            .enable_all()
            .build()
            .unwrap();
        let members = rt.block_on(super::ring(2, 1));
        let threads: Vec<_> = members
            .into_iter()
            .enumerate()
            .map(|(rank, mut m)| {
                m.first_receive_timeout = Duration::from_secs(5);
                m.receive_timeout = Duration::from_secs(5);
                let stats = RingStatistics::new(Arc::new(m), rt.handle().clone());
                std::thread::spawn(move || {
                    stats.begin_step(3);
                    let mut out = calls(rank);
                    for v in out.iter_mut() {
                        stats.sum(v);
                    }
                    (out, stats.finish_step().map_err(|e| e.to_string()))
                })
            })
            .collect();
        threads.into_iter().map(|t| t.join().unwrap()).collect()
    }

    #[test]
    fn each_call_is_summed_over_the_replicas() {
        let out = run(|rank| vec![vec![1.0 + rank as f32; 7], vec![10.0 * rank as f32; 3]]);
        for (bufs, result) in &out {
            assert_eq!(bufs, &vec![vec![3.0; 7], vec![10.0; 3]]);
            assert_eq!(result.as_ref().unwrap().0, 2);
        }
    }

    #[test]
    fn replicas_whose_layers_disagree_fail_the_step_with_a_clear_error() {
        // Rank 1's first layer has another width: a graph that differs between replicas.
        let out = run(|rank| vec![vec![1.0; 5 + rank], vec![2.0; 4]]);
        for (rank, (_, result)) in out.iter().enumerate() {
            let e = result.as_ref().expect_err("mismatched layers must fail");
            assert!(
                e.contains("synchronised BatchNorm, step 3, all-reduce 0"),
                "rank {rank}: {e}"
            );
        }
    }
}
