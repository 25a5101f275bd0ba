//! The decoder process: receives tasks from its pool, loads each snippet with the data
//! layer's [`SnippetLoader`] (read, decode, Lanczos resize, flip, colour jitter: the code the
//! trainer runs in-process), writes the planes straight into a loaned shared-memory chunk
//! and publishes it.
//!
//! It exits when the pool sends the shutdown task, when the pool's node is dead or gone,
//! or (before a pool was ever seen) after `wait_pool`.

use std::cell::Cell;
use std::mem::MaybeUninit;
use std::time::{Duration, Instant};

use iceoryx2::port::LoanError;
use iceoryx2::port::{BackpressureAction, BackpressureInfo};
use iceoryx2::prelude::*;

use scipad_data::snippet::{Sample, SnippetLoader};

use crate::config::DecodeConfig;
use crate::error::{ipc, DecodeError, Result};
use crate::layout::{Element, Layout};
use crate::wire::{
    self, SampleHeader, Task, KIND_ERROR, KIND_FATAL, KIND_READY, KIND_SAMPLE, SEQ_SHUTDOWN,
};

/// How a decoder process runs (the `scipad-decode` binary's arguments).
#[derive(Debug, Clone)]
pub struct DecoderArgs {
    /// The pool's name (`P` of the services).
    pub pool: String,
    pub slot: u32,
    /// Incarnation in the slot (0 = use the process id).
    pub generation: u32,
    pub config: DecodeConfig,
    /// Shared-memory chunks (samples) this decoder preallocates: `chunks x
    /// Layout::bytes()` of /dev/shm.
    pub chunks: usize,
    /// How long to wait for the pool's services and node (`None`: forever, for sidecars).
    pub wait_pool: Option<Duration>,
    /// Sleep this long before each snippet (tests: keeps an epoch running long enough to
    /// kill a decoder in the middle of it).
    pub throttle: Duration,
}

/// Why a decoder session ended without an error.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Exit {
    /// The pool sent the shutdown task.
    Shutdown,
    /// The pool's node is dead or gone.
    PoolGone,
}

const LIVENESS_EVERY: Duration = Duration::from_millis(300);
const CLEANUP_EVERY: Duration = Duration::from_secs(2);

/// Runs one decoder until its pool ends it. Errors are for the process's own failures
/// (shared memory unusable); a snippet that fails to decode is sent to the pool as a
/// [`KIND_ERROR`] message and the decoder goes on.
pub fn run_decoder(args: &DecoderArgs) -> Result<Exit> {
    wire::init_ipc_logging();
    wire::check_pool_name(&args.pool)?;
    let layout = args.config.layout();
    let generation = if args.generation == 0 {
        std::process::id()
    } else {
        args.generation
    };
    let node = wire::create_node(&wire::decoder_node_name(&args.pool, args.slot))?;
    node.try_cleanup_dead_nodes();

    // The pool creates the services and its node first; a sidecar may have to wait.
    let start = Instant::now();
    let waited_out = |what: &str| -> Result<()> {
        match args.wait_pool {
            Some(limit) if start.elapsed() > limit => Err(DecodeError::Decoder {
                slot: args.slot,
                message: format!(
                    "no pool `{}` appeared within {:.1} s ({what} missing)",
                    args.pool,
                    limit.as_secs_f64()
                ),
            }),
            _ => Ok(()),
        }
    };
    let pool_id = loop {
        if let Some((_, id)) = wire::find_nodes(&wire::pool_node_name(&args.pool))
            .0
            .first()
        {
            break *id;
        }
        waited_out("its node")?;
        std::thread::sleep(Duration::from_millis(20));
    };
    let samples = loop {
        if let Some(s) = wire::open_samples_service(&node, &args.pool)? {
            break s;
        }
        waited_out("the samples service")?;
        std::thread::sleep(Duration::from_millis(20));
    };
    let tasks = loop {
        if let Some(s) = wire::open_tasks_service(&node, &args.pool, args.slot)? {
            break s;
        }
        waited_out("the tasks service")?;
        std::thread::sleep(Duration::from_millis(20));
    };

    // Backpressure: the pool keeps its buffer from filling (credits), so a retry means a
    // trainer that stopped receiving; retry for as long as the pool's node is alive.
    let last_check = Cell::new(Duration::ZERO);
    let handler = move |info: &BackpressureInfo| -> BackpressureAction {
        if info.elapsed_time >= last_check.get() + Duration::from_millis(500) {
            last_check.set(info.elapsed_time);
            if !wire::node_alive(pool_id) {
                return BackpressureAction::DiscardDataAndFail;
            }
        }
        std::thread::sleep(Duration::from_micros(200));
        BackpressureAction::Retry
    };
    let chunks = args.chunks.max(1) + 1; // +1: the ready message and error messages
    let publisher = samples
        .publisher_builder()
        .initial_max_slice_len(layout.bytes().max(4096))
        .max_loaned_samples(1)
        .backpressure_strategy(BackpressureStrategy::RetryUntilDelivered)
        .set_backpressure_handler(handler)
        .override_sample_preallocation(move |_| chunks)
        .create()
        .map_err(|e| ipc("creating the samples publisher", e))?;
    let subscriber = tasks
        .subscriber_builder()
        .create()
        .map_err(|e| ipc("creating the tasks subscriber", e))?;

    let mut session = Session {
        args,
        layout,
        generation,
        publisher: &publisher,
        pool_id,
        loader: None,
        dataset_len: 0,
    };

    // The dataset opens after the ports exist, so that a failure reaches the pool.
    match args.config.open_loader() {
        Ok(loader) => {
            session.dataset_len = loader.len() as u64;
            session.loader = Some(loader);
        }
        Err(e) => {
            let message = format!("cannot open the dataset {}: {e}", args.config.data);
            let _ = session.send_message(KIND_FATAL, &Task::default(), &message);
            return Err(DecodeError::Decoder {
                slot: args.slot,
                message,
            });
        }
    }
    session.send_message(KIND_READY, &Task::default(), "")?;

    let mut last_liveness = Instant::now();
    let mut last_cleanup = Instant::now();
    let mut idle = 0u32;
    loop {
        match subscriber.receive() {
            Ok(Some(task)) => {
                idle = 0;
                let task = *task.payload();
                if task.seq == SEQ_SHUTDOWN {
                    return Ok(Exit::Shutdown);
                }
                if !args.throttle.is_zero() {
                    std::thread::sleep(args.throttle);
                }
                session.process(&task)?;
            }
            Ok(None) => {
                idle = idle.saturating_add(1);
                // Spin briefly, then sleep up to 1 ms: latency stays well under a frame's
                // decode time, and an idle decoder costs nothing measurable.
                if idle > 64 {
                    std::thread::sleep(Duration::from_micros((idle as u64).min(1000)));
                }
            }
            Err(e) => return Err(ipc("receiving a task", e)),
        }
        if last_liveness.elapsed() > LIVENESS_EVERY {
            last_liveness = Instant::now();
            if !wire::node_alive(pool_id) {
                return Ok(Exit::PoolGone);
            }
        }
        if last_cleanup.elapsed() > CLEANUP_EVERY {
            last_cleanup = Instant::now();
            node.try_cleanup_dead_nodes();
        }
    }
}

struct Session<'a> {
    args: &'a DecoderArgs,
    layout: Layout,
    generation: u32,
    publisher: &'a wire::SamplesPublisher,
    pool_id: iceoryx2::identifiers::UniqueNodeId,
    loader: Option<SnippetLoader>,
    dataset_len: u64,
}

impl Session<'_> {
    fn header(&self, kind: u32, task: &Task) -> SampleHeader {
        let c = &self.args.config;
        let mut h = SampleHeader {
            kind,
            slot: self.args.slot,
            generation: self.generation,
            pid: std::process::id(),
            seq: task.seq,
            index: task.index,
            epoch: task.epoch,
            config_digest: c.digest(),
            dataset_len: self.dataset_len,
            n_frames: self.layout.n_frames as u32,
            height: c.height,
            width: c.width,
            pyramid: c.pyramid as u32,
            ..SampleHeader::default()
        };
        for (o, v) in h.offsets.iter_mut().zip(&c.offsets) {
            *o = *v;
        }
        h
    }

    /// Loans a chunk of `bytes`, waiting while every chunk is in use (the pool holds them:
    /// the trainer has not dropped its samples yet) for as long as the pool is alive.
    fn loan(
        &self,
        bytes: usize,
    ) -> Result<
        iceoryx2::sample_mut_uninit::SampleMutUninit<ipc::Service, [MaybeUninit<u8>], SampleHeader>,
    > {
        let mut last_check = Instant::now();
        loop {
            match self.publisher.loan_slice_uninit(bytes) {
                Ok(s) => return Ok(s),
                Err(LoanError::OutOfMemory) | Err(LoanError::ExceedsMaxLoans) => {
                    if last_check.elapsed() > LIVENESS_EVERY {
                        last_check = Instant::now();
                        if !wire::node_alive(self.pool_id) {
                            return Err(DecodeError::Decoder {
                                slot: self.args.slot,
                                message: "the pool went away while every chunk was in use".into(),
                            });
                        }
                    }
                    std::thread::sleep(Duration::from_micros(200));
                }
                Err(e) => return Err(ipc(format!("loaning {bytes} bytes of shared memory"), e)),
            }
        }
    }

    fn send_message(&self, kind: u32, task: &Task, message: &str) -> Result<()> {
        let sample = self.loan(message.len())?;
        let mut sample = sample.write_from_slice(message.as_bytes());
        let mut h = self.header(kind, task);
        h.payload_bytes = message.len() as u64;
        *sample.user_header_mut() = h;
        sample
            .send()
            .map_err(|e| ipc("sending a message to the pool", e))?;
        Ok(())
    }

    fn process(&self, task: &Task) -> Result<()> {
        let loader = self
            .loader
            .as_ref()
            .expect("the loader is open before tasks");
        let t0 = Instant::now();
        let loaded = loader.load(task.index as usize);
        let sample = match loaded {
            Ok(s) => s,
            Err(e) => return self.send_message(KIND_ERROR, task, &e.to_string()),
        };
        let bytes = self.layout.bytes();
        let mut chunk = self.loan(bytes)?;
        let p = chunk.payload_mut();
        assert_eq!(
            p.as_ptr() as usize % std::mem::align_of::<f32>(),
            0,
            "shared-memory payload misaligned"
        );
        // Safety: the chunk is `bytes` long and 64-byte aligned (the service's payload
        // alignment), so it holds `layout.len()` elements; `write_planes` initialises each.
        let written = match self.layout.element {
            Element::F32 => write_planes(&self.layout, &sample, unsafe {
                std::slice::from_raw_parts_mut(p.as_mut_ptr().cast::<MaybeUninit<f32>>(), bytes / 4)
            }),
            Element::U8 => write_planes(&self.layout, &sample, unsafe {
                std::slice::from_raw_parts_mut(p.as_mut_ptr().cast::<MaybeUninit<u8>>(), bytes)
            }),
        };
        if let Err(e) = written {
            drop(chunk);
            return self.send_message(KIND_ERROR, task, &e.to_string());
        }
        let mut chunk = unsafe { chunk.assume_init() };
        let mut h = self.header(KIND_SAMPLE, task);
        h.payload_bytes = bytes as u64;
        fill_sample_fields(&mut h, &sample);
        if self.args.config.checksum {
            h.checksum = wire::payload_checksum(chunk.payload());
        }
        h.decode_us = t0.elapsed().as_micros() as u64;
        *chunk.user_header_mut() = h;
        chunk
            .send()
            .map_err(|e| ipc(format!("sending snippet {} to the pool", task.index), e))?;
        Ok(())
    }
}

/// K, flip and jitter of `sample` into the header.
pub fn fill_sample_fields(h: &mut SampleHeader, sample: &Sample) {
    for (dst, src) in h.k.iter_mut().zip(sample.k.iter().flatten()) {
        *dst = *src;
    }
    h.flipped = sample.flipped as u32;
    if let Some(j) = &sample.jitter {
        h.has_jitter = 1;
        h.jitter = [j.brightness, j.contrast, j.saturation, j.hue];
        for (o, op) in h.jitter_order.iter_mut().zip(j.order) {
            *o = op as u32;
        }
    }
}

/// What a plane is made of: f32 (`v as f32 / 255.0`, the arithmetic of
/// `Rgb8Image::write_chw_f32`) or the u8 value itself.
pub trait PlaneElement: Copy {
    /// A pixel value: `v / 255` as f32, itself as u8.
    fn from_u8(v: u8) -> Self;
    /// A class id: the number itself in either type.
    fn from_label(v: u8) -> Self;
}

impl PlaneElement for f32 {
    #[inline(always)]
    fn from_u8(v: u8) -> Self {
        v as f32 / 255.0
    }
    fn from_label(v: u8) -> Self {
        v as f32
    }
}

impl PlaneElement for u8 {
    #[inline(always)]
    fn from_u8(v: u8) -> Self {
        v
    }
    fn from_label(v: u8) -> Self {
        v
    }
}

/// [`Layout::write`] into uninitialised memory (the shared-memory chunk), writing every
/// element of `layout.len()`.
pub fn write_planes<E: PlaneElement>(
    layout: &Layout,
    sample: &Sample,
    out: &mut [MaybeUninit<E>],
) -> Result<()> {
    // Layout::write checks sizes; do the same checks, then write in place.
    let (h, w) = sample.size();
    if (h as usize, w as usize) != (layout.height, layout.width)
        || sample.frames.len() != layout.n_frames
        || sample.frames_aug.len() != layout.n_frames
        || out.len() != layout.len()
    {
        return Err(DecodeError::Config(format!(
            "snippet {} ({} frames of {h}x{w}) does not fit the layout {layout:?}",
            sample.id,
            sample.frames.len()
        )));
    }
    let chw = |img: &scipad_data::decode::Rgb8Image, out: &mut [MaybeUninit<E>]| {
        let plane = img.width as usize * img.height as usize;
        let (r, rest) = out.split_at_mut(plane);
        let (g, b) = rest.split_at_mut(plane);
        for (i, px) in img.data.chunks_exact(3).enumerate() {
            r[i].write(E::from_u8(px[0]));
            g[i].write(E::from_u8(px[1]));
            b[i].write(E::from_u8(px[2]));
        }
    };
    for f in 0..layout.n_frames {
        chw(&sample.frames[f], &mut out[layout.frame_range(f)]);
        chw(&sample.frames_aug[f], &mut out[layout.frame_aug_range(f)]);
    }
    if layout.pyramid {
        let target = sample.offsets.iter().position(|&o| o == 0).unwrap_or(0);
        let mut level = sample.frames[target].clone();
        for s in 1..=crate::layout::PYRAMID_LEVELS {
            let (hs, ws) = layout.level_size(s);
            level = scipad_data::resize::resize_lanczos3(&level, ws as u32, hs as u32)?;
            chw(&level, &mut out[layout.level_range(s)]);
        }
    }
    if layout.labels {
        let map = sample.labels.as_ref().ok_or_else(|| {
            DecodeError::Config(format!("snippet {} was loaded without labels", sample.id))
        })?;
        for (o, &v) in out[layout.label_range()].iter_mut().zip(&map.data) {
            o.write(E::from_label(v));
        }
    }
    Ok(())
}
