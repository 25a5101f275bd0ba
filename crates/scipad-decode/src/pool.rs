//! The consumer side: [`DecodePool`] starts (or connects to) K decoders, assigns them
//! snippet indices, and yields the decoded snippets in request order, each exactly once,
//! as [`SharedSample`]s that point into shared memory.
//!
//! # Flow control (credits)
//! A decoder gets at most `window` outstanding tasks, and only while its outstanding tasks
//! plus the samples of it that the pool or the caller still hold stay below its `chunks`
//! (the shared-memory chunks it preallocated). So a decoder can always loan a chunk for
//! what it was asked, the subscriber's buffer never fills, and a slow trainer throttles
//! the decoders (they wait for tasks) instead of losing frames. Nothing overflows: the
//! samples service has safe overflow off and publishers retry until delivered.
//!
//! # Order and exactly-once
//! Every requested index gets a sequence number; samples carry it back. Early arrivals
//! wait in a reorder buffer; duplicates (a snippet reassigned after its first decoder died
//! but that had already been delivered) are dropped by sequence number.
//!
//! # Faults
//! A decoder is dead when its process exited (spawned decoders) or its node is dead or
//! gone (`Node::list`). Its outstanding sequence numbers return to the front of the queue,
//! dead nodes are cleaned (`try_cleanup_dead_nodes`), and a spawned decoder is restarted
//! in the same slot (up to `max_restarts` per pool). At start the pool removes the stale
//! resources of every dead node, so shared memory left by a crash is reclaimed.

use std::cell::Cell;
use std::collections::{BTreeMap, BTreeSet};
use std::path::PathBuf;
use std::process::{Child, Command, Stdio};
use std::rc::Rc;
use std::time::{Duration, Instant};

use iceoryx2::port::subscriber::SubscriberCreateError;
use iceoryx2::prelude::*;
use iceoryx2::sample::Sample;

use crate::config::DecodeConfig;
use crate::error::{ipc, DecodeError, Result};
use crate::layout::{Element, Layout, PYRAMID_LEVELS};
use crate::wire::{
    self, IpcNode, SampleHeader, SamplesLimits, SamplesService, Task, TasksPublisher, TasksService,
    KIND_ERROR, KIND_FATAL, KIND_READY, KIND_SAMPLE, SEQ_SHUTDOWN,
};

/// How a [`DecodePool`] runs its decoders.
#[derive(Debug, Clone)]
pub struct PoolOptions {
    /// Pool name: the prefix of its services and nodes. Unique per trainer on a machine
    /// (default `scipad-<pid>-<n>`).
    pub name: Option<String>,
    /// Tasks outstanding per decoder (default 2).
    pub window: usize,
    /// Shared-memory chunks (samples) each decoder preallocates (default 8). Must exceed
    /// `window`; the rest is what the pool's reorder buffer and the caller may hold.
    pub chunks: usize,
    /// Snippets that may fail to decode and be skipped before `next_sample` fails (default 0).
    pub error_budget: usize,
    /// Restart a spawned decoder that died (default true).
    pub restart: bool,
    /// Restarts allowed over the pool's life (default 8).
    pub max_restarts: usize,
    /// `next_sample` fails when nothing arrives for this long (default 120 s).
    pub stall_timeout: Duration,
    /// A decoder must report ready within this (default 60 s).
    pub ready_timeout: Duration,
    /// The `scipad-decode` executable (default: [`set_default_program`]'s, else
    /// `$SCIPAD_DECODE_BIN`, else `scipad-decode` next to the current executable, else on
    /// `PATH`).
    pub program: Option<PathBuf>,
    /// Arguments before the decoder's own (e.g. `decode` for `scipad-worker decode`); only
    /// with `program`.
    pub program_args: Vec<String>,
    /// Extra arguments for every spawned decoder (e.g. `--throttle-ms 20` in tests).
    pub decoder_args: Vec<String>,
}

impl Default for PoolOptions {
    fn default() -> Self {
        PoolOptions {
            name: None,
            window: 2,
            chunks: 8,
            error_budget: 0,
            restart: true,
            max_restarts: 8,
            stall_timeout: Duration::from_secs(120),
            ready_timeout: Duration::from_secs(60),
            program: None,
            program_args: Vec::new(),
            decoder_args: Vec::new(),
        }
    }
}

/// A snippet skipped under the error budget.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct SkippedSnippet {
    pub index: usize,
    pub epoch: u64,
    /// The decoder's message (names the frame's path).
    pub message: String,
}

/// Counters for logs and benchmarks.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct PoolStats {
    pub delivered: u64,
    pub duplicates_dropped: u64,
    pub reassigned: u64,
    pub restarts: u64,
    pub evicted: u64,
    /// Time `next_sample` spent waiting for decoders.
    pub wait: Duration,
}

/// One decoded snippet in shared memory. Holding it keeps its chunk from being reused
/// (see [`PoolOptions::chunks`]); drop it once copied into the batch.
pub struct SharedSample {
    sample: Sample<ipc::Service, [u8], SampleHeader>,
    layout: Layout,
    held: Rc<Cell<usize>>,
}

impl Drop for SharedSample {
    fn drop(&mut self) {
        self.held.set(self.held.get().saturating_sub(1));
    }
}

impl std::fmt::Debug for SharedSample {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("SharedSample")
            .field("index", &self.index())
            .field("seq", &self.seq())
            .field("layout", &self.layout)
            .finish()
    }
}

impl SharedSample {
    pub fn header(&self) -> &SampleHeader {
        self.sample.user_header()
    }
    pub fn index(&self) -> usize {
        self.header().index as usize
    }
    pub fn epoch(&self) -> u64 {
        self.header().epoch
    }
    /// Request sequence number (the position in the pool's yield order).
    pub fn seq(&self) -> u64 {
        self.header().seq
    }
    pub fn layout(&self) -> &Layout {
        &self.layout
    }
    /// Frame offsets, target first.
    pub fn offsets(&self) -> &[i32] {
        &self.header().offsets[..self.layout.n_frames]
    }
    /// Monodepth2's 4x4 K at the training size, `k[row][col]`.
    pub fn k(&self) -> [[f32; 4]; 4] {
        let k = &self.header().k;
        std::array::from_fn(|r| std::array::from_fn(|c| k[4 * r + c]))
    }
    pub fn flipped(&self) -> bool {
        self.header().flipped != 0
    }
    /// The whole payload (see [`crate::layout`]), in shared memory.
    pub fn planes(&self) -> Plane<'_> {
        let bytes = &self.sample.payload()[..self.layout.bytes()];
        match self.layout.element {
            Element::F32 => Plane::F32(bytemuck::cast_slice(bytes)),
            Element::U8 => Plane::U8(bytes),
        }
    }
    /// Un-augmented frame `f`, `[3, H, W]`.
    pub fn frame(&self, f: usize) -> Plane<'_> {
        self.planes().range(self.layout.frame_range(f))
    }
    /// Colour-augmented frame `f`, `[3, H, W]`.
    pub fn frame_aug(&self, f: usize) -> Plane<'_> {
        self.planes().range(self.layout.frame_aug_range(f))
    }
    /// Un-augmented target at scale `s` in 1..=3, `[3, H/2^s, W/2^s]` (`None` without a
    /// pyramid).
    pub fn pyramid_level(&self, s: usize) -> Option<Plane<'_>> {
        (self.layout.pyramid && (1..=PYRAMID_LEVELS).contains(&s))
            .then(|| self.planes().range(self.layout.level_range(s)))
    }
    /// The target's semantic class ids, `[H, W]` (`None` without labels).
    pub fn labels(&self) -> Option<Plane<'_>> {
        self.layout
            .labels
            .then(|| self.planes().range(self.layout.label_range()))
    }
    /// Decode time in the decoder.
    pub fn decode_time(&self) -> Duration {
        Duration::from_micros(self.header().decode_us)
    }
}

/// Elements of a sample in shared memory, of the layout's element type.
#[derive(Debug, Clone, Copy)]
pub enum Plane<'a> {
    F32(&'a [f32]),
    U8(&'a [u8]),
}

impl<'a> Plane<'a> {
    pub fn len(&self) -> usize {
        match self {
            Plane::F32(v) => v.len(),
            Plane::U8(v) => v.len(),
        }
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    fn range(self, r: std::ops::Range<usize>) -> Plane<'a> {
        match self {
            Plane::F32(v) => Plane::F32(&v[r]),
            Plane::U8(v) => Plane::U8(&v[r]),
        }
    }

    /// Copies the elements into `out` (same length) as f32: u8 values become
    /// `v as f32 / 255.0`, the arithmetic of in-process loading, so both payloads give the
    /// same bits. The one copy out of shared memory.
    pub fn copy_to_f32(&self, out: &mut [f32]) {
        assert_eq!(out.len(), self.len(), "copy_to_f32: lengths differ");
        match self {
            Plane::F32(v) => out.copy_from_slice(v),
            Plane::U8(v) => {
                for (o, &x) in out.iter_mut().zip(v.iter()) {
                    *o = x as f32 / 255.0;
                }
            }
        }
    }

    /// Class ids as f32 (the numbers themselves, not divided by 255), into `out`.
    pub fn copy_labels_to_f32(&self, out: &mut [f32]) {
        assert_eq!(out.len(), self.len(), "copy_labels_to_f32: lengths differ");
        match self {
            Plane::F32(v) => out.copy_from_slice(v),
            Plane::U8(v) => {
                for (o, &x) in out.iter_mut().zip(v.iter()) {
                    *o = x as f32;
                }
            }
        }
    }

    /// The elements as f32, in a new buffer.
    pub fn to_f32_vec(&self) -> Vec<f32> {
        let mut out = vec![0f32; self.len()];
        self.copy_to_f32(&mut out);
        out
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum SlotState {
    Starting(Instant),
    Ready,
    Dead,
}

struct Slot {
    id: u32,
    generation: u32,
    pid: u32,
    state: SlotState,
    child: Option<Child>,
    tasks: TasksPublisher,
    _tasks_service: TasksService,
    outstanding: BTreeSet<u64>,
    held: Rc<Cell<usize>>,
    node_id: Option<iceoryx2::identifiers::UniqueNodeId>,
}

enum Ready {
    Sample(SharedSample),
    Failed { slot: u32, message: String },
}

struct Request {
    index: usize,
    epoch: u64,
}

/// K decoder processes behind one consumer. Not `Send`: create it on the thread that
/// builds the batches.
pub struct DecodePool {
    name: String,
    config: DecodeConfig,
    layout: Layout,
    options: PoolOptions,
    spawned: bool,
    program: Option<(PathBuf, Vec<String>)>,
    dataset_len: Option<u64>,
    slots: Vec<Slot>,
    requests: BTreeMap<u64, Request>,
    pending: BTreeSet<u64>,
    ready: BTreeMap<u64, Ready>,
    next_seq: u64,
    yield_seq: u64,
    epoch: u64,
    skipped: Vec<SkippedSnippet>,
    stats: PoolStats,
    last_progress: Instant,
    last_liveness: Instant,
    last_cleanup: Instant,
    // Field order = drop order: ports before services before the node.
    subscriber: wire::SamplesSubscriber,
    _samples: SamplesService,
    node: IpcNode,
}

static POOL_COUNTER: std::sync::atomic::AtomicUsize = std::sync::atomic::AtomicUsize::new(0);

impl DecodePool {
    /// Starts `k` `scipad-decode` processes decoding `config`'s dataset.
    pub fn spawn(k: usize, config: DecodeConfig, options: PoolOptions) -> Result<Self> {
        let program = match &options.program {
            Some(p) => (p.clone(), options.program_args.clone()),
            None => resolve_program(),
        };
        let mut pool = Self::create(k, config, options, true, Some(program))?;
        for s in 0..k {
            pool.start_decoder(s)?;
        }
        pool.wait_ready()?;
        Ok(pool)
    }

    /// Connects to `k` decoders started separately (sidecars) as
    /// `scipad-decode --pool NAME --slot i --config FILE` for i in 0..k; `options.name`
    /// is the pool name they were given. Waits until all k reported ready.
    pub fn connect(k: usize, config: DecodeConfig, options: PoolOptions) -> Result<Self> {
        if options.name.is_none() {
            return Err(DecodeError::Config(
                "connecting to decoders needs the pool name they were started with".into(),
            ));
        }
        let mut pool = Self::create(k, config, options, false, None)?;
        pool.wait_ready()?;
        Ok(pool)
    }

    fn create(
        k: usize,
        config: DecodeConfig,
        options: PoolOptions,
        spawned: bool,
        program: Option<(PathBuf, Vec<String>)>,
    ) -> Result<Self> {
        wire::init_ipc_logging();
        config.check()?;
        if k == 0 || k > 64 {
            return Err(DecodeError::Config(format!("1 to 64 decoders, got {k}")));
        }
        if options.window == 0 || options.chunks <= options.window {
            return Err(DecodeError::Config(format!(
                "window ({}) must be at least 1 and below chunks ({})",
                options.window, options.chunks
            )));
        }
        let name = options.name.clone().unwrap_or_else(|| {
            format!(
                "scipad-{}-{}",
                std::process::id(),
                POOL_COUNTER.fetch_add(1, std::sync::atomic::Ordering::Relaxed)
            )
        });
        wire::check_pool_name(&name)?;
        let pool_node = wire::pool_node_name(&name);
        if let Some((pid, _)) = wire::find_nodes(&pool_node).0.first() {
            return Err(DecodeError::Config(format!(
                "pool name `{name}` is in use by process {pid}"
            )));
        }
        let node = wire::create_node(&pool_node)?;
        // Stale resources of crashed processes (ours or any other iceoryx2 user's).
        let cleaned = node.try_cleanup_dead_nodes();
        if cleaned.cleanups > 0 || cleaned.failed_cleanups > 0 {
            tracing::info!(
                cleaned = cleaned.cleanups,
                failed = cleaned.failed_cleanups,
                "removed the shared memory of dead iceoryx2 nodes"
            );
        }
        // Room for every live decoder's chunks, plus the dead ones' not yet drained.
        let buffer = (2 * k * (options.chunks + 1)).max(16);
        let limits = SamplesLimits {
            max_publishers: 2 * k + 2,
            buffer,
        };
        let samples = create_retrying(|| wire::create_samples_service(&node, &name, limits))?;
        let subscriber = samples
            .subscriber_builder()
            .buffer_size(buffer)
            .create()
            .map_err(|e: SubscriberCreateError| ipc("creating the samples subscriber", e))?;
        let mut slots = Vec::with_capacity(k);
        for s in 0..k as u32 {
            let service =
                create_retrying(|| wire::create_tasks_service(&node, &name, s, options.window))?;
            let tasks = service
                .publisher_builder()
                .backpressure_strategy(BackpressureStrategy::DiscardData)
                .max_loaned_samples(1)
                .create()
                .map_err(|e| ipc(format!("creating the tasks publisher of slot {s}"), e))?;
            slots.push(Slot {
                id: s,
                generation: 0,
                pid: 0,
                state: if spawned {
                    SlotState::Dead
                } else {
                    SlotState::Starting(Instant::now())
                },
                child: None,
                tasks,
                _tasks_service: service,
                outstanding: BTreeSet::new(),
                held: Rc::new(Cell::new(0)),
                node_id: None,
            });
        }
        let layout = config.layout();
        Ok(DecodePool {
            name,
            config,
            layout,
            options,
            spawned,
            program,
            dataset_len: None,
            slots,
            requests: BTreeMap::new(),
            pending: BTreeSet::new(),
            ready: BTreeMap::new(),
            next_seq: 0,
            yield_seq: 0,
            epoch: 0,
            skipped: Vec::new(),
            stats: PoolStats::default(),
            last_progress: Instant::now(),
            last_liveness: Instant::now(),
            last_cleanup: Instant::now(),
            subscriber,
            _samples: samples,
            node,
        })
    }

    /// The pool's name (prefix of its services and nodes).
    pub fn name(&self) -> &str {
        &self.name
    }

    pub fn layout(&self) -> &Layout {
        &self.layout
    }

    /// Snippets in the decoders' dataset.
    pub fn dataset_len(&self) -> usize {
        self.dataset_len.unwrap_or(0) as usize
    }

    /// Process ids of the decoders (0 where a slot has none right now).
    pub fn decoder_pids(&self) -> Vec<u32> {
        self.slots
            .iter()
            .map(|s| if s.state == SlotState::Dead { 0 } else { s.pid })
            .collect()
    }

    pub fn stats(&self) -> &PoolStats {
        &self.stats
    }

    /// Snippets skipped under the error budget so far.
    pub fn skipped(&self) -> &[SkippedSnippet] {
        &self.skipped
    }

    /// Requested snippets not yet yielded.
    pub fn in_flight(&self) -> usize {
        self.requests.len()
    }

    /// The epoch tag of later [`DecodePool::request`]s.
    pub fn set_epoch(&mut self, epoch: u64) {
        self.epoch = epoch;
    }

    /// Queues `indices`; [`DecodePool::next_sample`] yields them in this order. Decoders
    /// start on them at once (as far as the credits allow).
    pub fn request(&mut self, indices: &[usize]) -> Result<()> {
        let epoch = self.epoch;
        self.request_epoch(epoch, indices)
    }

    /// [`DecodePool::request`] with an explicit epoch tag.
    pub fn request_epoch(&mut self, epoch: u64, indices: &[usize]) -> Result<()> {
        if let Some(n) = self.dataset_len {
            if let Some(&bad) = indices.iter().find(|&&i| i as u64 >= n) {
                return Err(DecodeError::Config(format!(
                    "snippet index {bad} out of range ({n} snippets)"
                )));
            }
        }
        for &index in indices {
            self.requests
                .insert(self.next_seq, Request { index, epoch });
            self.pending.insert(self.next_seq);
            self.next_seq += 1;
        }
        self.poll()
    }

    /// The next requested snippet, in request order; `None` when everything requested was
    /// yielded. A snippet that failed to decode is skipped (and listed in
    /// [`DecodePool::skipped`]) while the error budget lasts, then returned as
    /// [`DecodeError::Snippet`] with the decoder's message.
    pub fn next_sample(&mut self) -> Result<Option<SharedSample>> {
        let started = Instant::now();
        let mut idle = 0u32;
        let result = loop {
            if self.yield_seq == self.next_seq {
                break Ok(None);
            }
            if let Err(e) = self.poll() {
                break Err(e);
            }
            if let Some(r) = self.ready.remove(&self.yield_seq) {
                let req = self
                    .requests
                    .remove(&self.yield_seq)
                    .expect("a ready seq was requested");
                self.yield_seq += 1;
                self.last_progress = Instant::now();
                match r {
                    Ready::Sample(s) => {
                        self.stats.delivered += 1;
                        break Ok(Some(s));
                    }
                    Ready::Failed { slot, message } => {
                        if self.skipped.len() < self.options.error_budget {
                            tracing::warn!(index = req.index, %message, "snippet skipped: it failed to decode");
                            self.skipped.push(SkippedSnippet {
                                index: req.index,
                                epoch: req.epoch,
                                message,
                            });
                            continue;
                        }
                        break Err(DecodeError::Snippet {
                            index: req.index,
                            slot,
                            message,
                            skipped: self.skipped.len(),
                            budget: self.options.error_budget,
                        });
                    }
                }
            }
            let waited = self.last_progress.elapsed();
            if waited > self.options.stall_timeout {
                let index = self
                    .requests
                    .get(&self.yield_seq)
                    .map(|r| r.index)
                    .unwrap_or(0);
                break Err(DecodeError::Stalled {
                    index,
                    waited_s: waited.as_secs_f64(),
                    detail: self.describe(),
                });
            }
            idle = idle.saturating_add(1);
            if idle > 32 {
                std::thread::sleep(Duration::from_micros((idle as u64 * 4).min(500)));
            }
        };
        self.stats.wait += started.elapsed();
        result
    }

    /// One line on every slot, for error messages.
    fn describe(&self) -> String {
        let slots: Vec<String> = self
            .slots
            .iter()
            .map(|s| {
                format!(
                    "decoder {} (pid {}, {:?}, {} outstanding, {} held)",
                    s.id,
                    s.pid,
                    s.state,
                    s.outstanding.len(),
                    s.held.get()
                )
            })
            .collect();
        format!(
            "pool `{}`: {} pending, {} ready; {}",
            self.name,
            self.pending.len(),
            self.ready.len(),
            slots.join("; ")
        )
    }

    fn poll(&mut self) -> Result<()> {
        self.drain()?;
        if self.last_liveness.elapsed() > Duration::from_millis(100) {
            self.last_liveness = Instant::now();
            self.check_liveness()?;
        }
        if self.last_cleanup.elapsed() > Duration::from_secs(2) {
            self.last_cleanup = Instant::now();
            self.node.try_cleanup_dead_nodes();
        }
        self.assign()
    }

    /// Receives everything that arrived.
    fn drain(&mut self) -> Result<()> {
        loop {
            let sample = match self.subscriber.receive() {
                Ok(Some(s)) => s,
                Ok(None) => return Ok(()),
                Err(iceoryx2::port::ReceiveError::ExceedsMaxBorrows) => return Ok(()),
                Err(e) => return Err(ipc("receiving from the decoders", e)),
            };
            self.handle(sample)?;
        }
    }

    fn handle(&mut self, sample: Sample<ipc::Service, [u8], SampleHeader>) -> Result<()> {
        let h = *sample.user_header();
        let Some(slot) = self.slots.get_mut(h.slot as usize) else {
            return Ok(()); // another pool's decoder? not ours to judge.
        };
        let current = slot.generation == h.generation && slot.state != SlotState::Dead;
        match h.kind {
            KIND_READY => {
                if h.config_digest != self.config.digest() {
                    return Err(DecodeError::Mismatch {
                        slot: h.slot,
                        message: format!(
                            "its configuration digest is {:016x}, the pool's {:016x} (size, offsets, seed, augmentation or intrinsics differ)",
                            h.config_digest,
                            self.config.digest()
                        ),
                    });
                }
                match self.dataset_len {
                    None => self.dataset_len = Some(h.dataset_len),
                    Some(n) if n != h.dataset_len => {
                        return Err(DecodeError::Mismatch {
                            slot: h.slot,
                            message: format!(
                                "its dataset has {} snippets, the others' {n}",
                                h.dataset_len
                            ),
                        })
                    }
                    _ => {}
                }
                let slot = &mut self.slots[h.slot as usize];
                if self.spawned {
                    if slot.generation == h.generation
                        && matches!(slot.state, SlotState::Starting(_))
                    {
                        slot.state = SlotState::Ready;
                        slot.pid = h.pid;
                    }
                } else if slot.state != SlotState::Ready || slot.pid != h.pid {
                    // A sidecar (re)started: whatever the old one had goes back to the queue.
                    if slot.state == SlotState::Ready {
                        let id = slot.id;
                        self.mark_dead(id, "replaced by a new decoder in its slot".into())?;
                    }
                    let slot = &mut self.slots[h.slot as usize];
                    slot.generation = h.generation;
                    slot.pid = h.pid;
                    slot.state = SlotState::Ready;
                    slot.held = Rc::new(Cell::new(0));
                }
                let slot = &mut self.slots[h.slot as usize];
                if slot.state == SlotState::Ready {
                    slot.node_id = wire::find_nodes(&wire::decoder_node_name(&self.name, slot.id))
                        .0
                        .iter()
                        .find(|(pid, _)| *pid == h.pid)
                        .map(|(_, id)| *id);
                }
                Ok(())
            }
            KIND_FATAL => Err(DecodeError::Decoder {
                slot: h.slot,
                message: String::from_utf8_lossy(&sample.payload()[..h.payload_bytes as usize])
                    .into_owned(),
            }),
            KIND_SAMPLE | KIND_ERROR => {
                let held = if current {
                    slot.outstanding.remove(&h.seq);
                    slot.held.clone()
                } else {
                    Rc::new(Cell::new(0))
                };
                let wanted = h.seq >= self.yield_seq
                    && !self.ready.contains_key(&h.seq)
                    && self.requests.contains_key(&h.seq);
                if !wanted {
                    self.stats.duplicates_dropped += 1;
                    return Ok(());
                }
                let req = &self.requests[&h.seq];
                if req.index as u64 != h.index {
                    return Err(DecodeError::Decoder {
                        slot: h.slot,
                        message: format!(
                            "answered request {} with snippet {}, expected {}",
                            h.seq, h.index, req.index
                        ),
                    });
                }
                self.pending.remove(&h.seq);
                if h.kind == KIND_ERROR {
                    let message =
                        String::from_utf8_lossy(&sample.payload()[..h.payload_bytes as usize])
                            .into_owned();
                    self.ready.insert(
                        h.seq,
                        Ready::Failed {
                            slot: h.slot,
                            message,
                        },
                    );
                    return Ok(());
                }
                if h.payload_bytes as usize != self.layout.bytes()
                    || sample.payload().len() < self.layout.bytes()
                    || h.n_frames as usize != self.layout.n_frames
                {
                    return Err(DecodeError::Mismatch {
                        slot: h.slot,
                        message: format!(
                            "snippet {} has {} payload bytes and {} frames, the layout {} bytes and {} frames",
                            h.index,
                            h.payload_bytes,
                            h.n_frames,
                            self.layout.bytes(),
                            self.layout.n_frames
                        ),
                    });
                }
                if self.layout.element == Element::F32
                    && bytemuck::try_cast_slice::<u8, f32>(&sample.payload()[..self.layout.bytes()])
                        .is_err()
                {
                    return Err(ipc(
                        "the payload in shared memory",
                        "is not aligned for f32",
                    ));
                }
                if h.checksum != 0 {
                    let sum = wire::payload_checksum(&sample.payload()[..self.layout.bytes()]);
                    if sum != h.checksum {
                        return Err(DecodeError::Decoder {
                            slot: h.slot,
                            message: format!(
                                "snippet {}: payload checksum {sum:016x} differs from the header's {:016x}",
                                h.index, h.checksum
                            ),
                        });
                    }
                }
                held.set(held.get() + 1);
                self.ready.insert(
                    h.seq,
                    Ready::Sample(SharedSample {
                        sample,
                        layout: self.layout,
                        held,
                    }),
                );
                Ok(())
            }
            _ => Ok(()),
        }
    }

    fn check_liveness(&mut self) -> Result<()> {
        let mut dead = Vec::new();
        for slot in &mut self.slots {
            if let Some(child) = &mut slot.child {
                if let Ok(Some(status)) = child.try_wait() {
                    if slot.state != SlotState::Dead {
                        dead.push((slot.id, format!("process {} exited ({status})", slot.pid)));
                    }
                    slot.child = None;
                    continue;
                }
            }
            match slot.state {
                SlotState::Ready => {
                    let alive = match slot.node_id {
                        Some(id) => wire::node_alive(id),
                        None => wire::find_nodes(&wire::decoder_node_name(&self.name, slot.id))
                            .0
                            .iter()
                            .any(|(pid, _)| *pid == slot.pid),
                    };
                    if !alive {
                        dead.push((
                            slot.id,
                            format!("node of process {} is dead or gone", slot.pid),
                        ));
                    }
                }
                SlotState::Starting(since) if since.elapsed() > self.options.ready_timeout => {
                    return Err(DecodeError::Decoder {
                        slot: slot.id,
                        message: format!(
                            "did not report ready within {:.0} s",
                            self.options.ready_timeout.as_secs_f64()
                        ),
                    });
                }
                _ => {}
            }
        }
        for (id, why) in dead {
            self.mark_dead(id, why)?;
        }
        Ok(())
    }

    /// Takes slot `id` out of service: its tasks go back to the queue; a spawned decoder is
    /// restarted.
    fn mark_dead(&mut self, id: u32, why: String) -> Result<()> {
        let slot = &mut self.slots[id as usize];
        tracing::warn!(pool = %self.name, slot = id, pid = slot.pid, %why, "decoder lost; reassigning its snippets");
        slot.state = SlotState::Dead;
        if let Some(mut child) = slot.child.take() {
            let _ = child.kill();
            let _ = child.wait();
        }
        let outstanding = std::mem::take(&mut slot.outstanding);
        slot.held = Rc::new(Cell::new(0));
        slot.node_id = None;
        for seq in outstanding {
            if self.requests.contains_key(&seq) && !self.ready.contains_key(&seq) {
                self.pending.insert(seq);
                self.stats.reassigned += 1;
            }
        }
        self.node.try_cleanup_dead_nodes();
        if self.spawned && self.options.restart {
            if self.stats.restarts as usize >= self.options.max_restarts {
                return Err(DecodeError::Decoder {
                    slot: id,
                    message: format!(
                        "{why}; {} restarts already, the most allowed",
                        self.stats.restarts
                    ),
                });
            }
            self.stats.restarts += 1;
            self.start_decoder(id as usize)?;
        } else if self.slots.iter().all(|s| s.state == SlotState::Dead) {
            return Err(DecodeError::Decoder {
                slot: id,
                message: format!("{why}; no decoder is left"),
            });
        }
        Ok(())
    }

    fn start_decoder(&mut self, s: usize) -> Result<()> {
        let (program, program_args) = self
            .program
            .clone()
            .expect("spawned pools know their program");
        let json = serde_json::to_string(&self.config).expect("a DecodeConfig serialises");
        let slot = &mut self.slots[s];
        slot.generation += 1;
        let mut cmd = Command::new(&program);
        cmd.args(&program_args)
            .arg("--pool")
            .arg(&self.name)
            .arg("--slot")
            .arg(s.to_string())
            .arg("--generation")
            .arg(slot.generation.to_string())
            .arg("--chunks")
            .arg(self.options.chunks.to_string())
            .arg("--wait-pool-s")
            .arg("30")
            .arg("--config-json")
            .arg(json)
            .args(&self.options.decoder_args)
            .stdin(Stdio::null())
            .stdout(Stdio::null())
            .stderr(Stdio::inherit());
        let child = cmd.spawn().map_err(|e| DecodeError::Decoder {
            slot: s as u32,
            message: format!("cannot start {}: {e}", program.display()),
        })?;
        slot.pid = child.id();
        slot.child = Some(child);
        slot.state = SlotState::Starting(Instant::now());
        slot.held = Rc::new(Cell::new(0));
        Ok(())
    }

    fn wait_ready(&mut self) -> Result<()> {
        loop {
            self.drain()?;
            self.check_liveness()?;
            if self.slots.iter().all(|s| s.state == SlotState::Ready) {
                return Ok(());
            }
            std::thread::sleep(Duration::from_millis(2));
        }
    }

    /// Hands pending sequence numbers to decoders with credit, lowest first; evicts
    /// out-of-order samples when the next one to yield could not be decoded otherwise.
    fn assign(&mut self) -> Result<()> {
        loop {
            let Some(&seq) = self.pending.first() else {
                return Ok(());
            };
            let (window, chunks) = (self.options.window, self.options.chunks);
            let pick = self
                .slots
                .iter()
                .filter(|s| {
                    s.state == SlotState::Ready
                        && s.outstanding.len() < window
                        && s.outstanding.len() + s.held.get() < chunks
                })
                .min_by_key(|s| (s.outstanding.len(), s.id))
                .map(|s| s.id);
            let Some(id) = pick else {
                // Nobody has credit. If what we wait for next is not even assigned and no
                // decoder has work that would free a chunk, the reorder buffer hogs the
                // chunks: give back the sample furthest ahead (it is decoded again later).
                let next_unassigned = self.pending.contains(&self.yield_seq);
                let nothing_in_flight = self.slots.iter().all(|s| s.outstanding.is_empty());
                if next_unassigned && nothing_in_flight {
                    let victim = self
                        .ready
                        .iter()
                        .rev()
                        .find(|(_, r)| matches!(r, Ready::Sample(_)))
                        .map(|(&k, _)| k);
                    match victim {
                        Some(v) => {
                            self.ready.remove(&v);
                            self.pending.insert(v);
                            self.stats.evicted += 1;
                            continue;
                        }
                        None if self.slots.iter().any(|s| s.state == SlotState::Ready) => {
                            return Err(DecodeError::Config(format!(
                                "every shared-memory chunk is held by the caller ({}); drop samples after copying them or raise PoolOptions::chunks",
                                self.describe()
                            )));
                        }
                        None => {}
                    }
                }
                return Ok(());
            };
            let req = &self.requests[&seq];
            let task = Task {
                seq,
                index: req.index as u64,
                epoch: req.epoch,
            };
            let slot = &mut self.slots[id as usize];
            match slot.tasks.send_copy(task) {
                Ok(n) if n > 0 => {
                    slot.outstanding.insert(seq);
                    self.pending.remove(&seq);
                }
                Ok(_) => self.mark_dead(id, "its task subscriber is gone".into())?,
                Err(e) => self.mark_dead(id, format!("sending a task failed: {e:?}"))?,
            }
        }
    }
}

impl Drop for DecodePool {
    fn drop(&mut self) {
        let shutdown = Task {
            seq: SEQ_SHUTDOWN,
            index: 0,
            epoch: 0,
        };
        for slot in &self.slots {
            if slot.state != SlotState::Dead {
                let _ = slot.tasks.send_copy(shutdown);
            }
        }
        let deadline = Instant::now() + Duration::from_secs(2);
        for slot in &mut self.slots {
            if let Some(mut child) = slot.child.take() {
                loop {
                    match child.try_wait() {
                        Ok(Some(_)) => break,
                        Ok(None) if Instant::now() < deadline => {
                            std::thread::sleep(Duration::from_millis(5))
                        }
                        _ => {
                            let _ = child.kill();
                            let _ = child.wait();
                            break;
                        }
                    }
                }
            }
        }
        self.ready.clear();
        self.node.try_cleanup_dead_nodes();
    }
}

/// Retries a service creation that fails while a dead predecessor is being cleaned up.
fn create_retrying<T>(mut f: impl FnMut() -> Result<T>) -> Result<T> {
    let start = Instant::now();
    loop {
        match f() {
            Ok(v) => return Ok(v),
            Err(e) if start.elapsed() > Duration::from_secs(3) => return Err(e),
            Err(_) => std::thread::sleep(Duration::from_millis(20)),
        }
    }
}

static DEFAULT_PROGRAM: std::sync::OnceLock<(PathBuf, Vec<String>)> = std::sync::OnceLock::new();

/// Sets the decoder executable (and the arguments before the decoder's own) of every pool
/// of this process that names none, e.g. the trainer's own binary and `["decode"]`. The
/// first call wins.
pub fn set_default_program(program: PathBuf, args: Vec<String>) {
    let _ = DEFAULT_PROGRAM.set((program, args));
}

/// The decoder executable and its leading arguments: [`set_default_program`]'s, else
/// `$SCIPAD_DECODE_BIN`, else `scipad-decode` next to the current executable (or one folder
/// up, for test binaries), else `scipad-decode` on `PATH`.
pub fn resolve_program() -> (PathBuf, Vec<String>) {
    if let Some(p) = DEFAULT_PROGRAM.get() {
        return p.clone();
    }
    (resolve_decode_binary(), Vec::new())
}

fn resolve_decode_binary() -> PathBuf {
    if let Some(p) = std::env::var_os("SCIPAD_DECODE_BIN") {
        return PathBuf::from(p);
    }
    if let Ok(exe) = std::env::current_exe() {
        for dir in exe
            .parent()
            .into_iter()
            .chain(exe.parent().and_then(|d| d.parent()))
        {
            let candidate = dir.join("scipad-decode");
            if candidate.is_file() {
                return candidate;
            }
        }
    }
    PathBuf::from("scipad-decode")
}
