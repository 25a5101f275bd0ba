//! The data order: PyTorch `DistributedSampler` semantics.
//!
//! Each epoch is a permutation of the snippet indices seeded by `(seed, epoch)` (a
//! ChaCha8 Fisher-Yates shuffle, so the order is the same on every machine and backend).
//! Rank `r` of `world` takes positions `r, r + world, r + 2·world, ...`, so shares are
//! disjoint and of equal length. The remainder (`len % world` snippets) is handled as
//! [`Remainder`] says. Within a share, batches are consecutive chunks; an incomplete last
//! batch is dropped (Monodepth2's `drop_last=True`).

use rand::seq::SliceRandom;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

/// What to do with the snippets left over when the epoch does not divide by the world size.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Remainder {
    /// Leave the last `len % world` snippets of the permutation out of this epoch
    /// (`DistributedSampler(drop_last=True)`); a different set is left out each epoch.
    Drop,
    /// Repeat the start of the permutation to fill the last round
    /// (`DistributedSampler(drop_last=False)`, PyTorch's default).
    Pad,
}

/// The permutation of `0..len` for `epoch`.
pub fn epoch_permutation(len: usize, seed: u64, epoch: u64) -> Vec<usize> {
    let mut order: Vec<usize> = (0..len).collect();
    // Mixing the epoch into the seed (not seed + epoch) keeps runs with neighbouring seeds apart.
    let mut rng = ChaCha8Rng::seed_from_u64(seed ^ epoch.wrapping_mul(0x9E37_79B9_7F4A_7C15));
    order.shuffle(&mut rng);
    order
}

/// Rank `rank`'s share of `order` for a world of `world` replicas.
pub fn shard(order: &[usize], rank: usize, world: usize, remainder: Remainder) -> Vec<usize> {
    assert!(world >= 1 && rank < world, "rank {rank} of world {world}");
    let len = order.len();
    let total = match remainder {
        Remainder::Drop => len - len % world,
        Remainder::Pad => len.div_ceil(world) * world,
    };
    (rank..total)
        .step_by(world)
        .map(|i| order[i % len.max(1)])
        .collect()
}

/// The batches of one replica for one epoch: its share cut into `batch_size` chunks, the
/// incomplete last one dropped.
pub fn epoch_batches(
    len: usize,
    seed: u64,
    epoch: u64,
    rank: usize,
    world: usize,
    batch_size: usize,
) -> Vec<Vec<usize>> {
    let share = shard(
        &epoch_permutation(len, seed, epoch),
        rank,
        world,
        Remainder::Drop,
    );
    share.chunks_exact(batch_size).map(|c| c.to_vec()).collect()
}

/// Steps per epoch for one replica.
pub fn steps_per_epoch(len: usize, world: usize, batch_size: usize) -> u64 {
    ((len / world) / batch_size) as u64
}
