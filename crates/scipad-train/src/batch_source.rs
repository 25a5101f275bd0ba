//! Where the trainer's batches come from: decoded in this process on loader threads, or by
//! `scipad-decode` processes through shared memory (issue 7). One type for both, so the
//! training loops (`trainer::train`, the distributed worker) have one code path.
//!
//! A [`BatchSource`] runs on its own thread. It pulls index groups (one per batch, each
//! tagged with whatever the loop needs back, e.g. a lease) from an iterator, and yields
//! `(tag, HostBatch)` in the iterator's order, each group exactly once:
//! - **in-process**: each group's snippets are loaded in parallel on a rayon pool and
//!   stacked ([`HostBatch::from_samples`]); up to `prefetch` built batches wait in a bounded
//!   channel.
//! - **shared memory**: a [`DecodePool`] (spawned decoders, or sidecars it connects to) is
//!   asked for the snippets of the next `prefetch` groups ahead of the one being
//!   assembled; each batch is copied out of shared memory once
//!   ([`SharedBatchBuilder`]), sample by sample, each chunk going back to its decoder right
//!   after its copy. One built batch waits in the channel. A slow trainer stops the
//!   requests, and the pool's credits then stop the decoders: nothing piles up, nothing is
//!   dropped.
//!
//! Both give the same bits for the same groups (the decoders run the same `SnippetLoader`
//! with the run's seed, and the u8 payload is converted with the same arithmetic), so a run
//! does not depend on which source fed it.

use std::collections::VecDeque;
use std::sync::mpsc::{sync_channel, Receiver, SyncSender};
use std::sync::Arc;
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use rayon::prelude::*;
use scipad_data::snippet::SnippetLoader;
use scipad_decode::{DecodeConfig, DecodePool, Element, PoolOptions};
use serde::{Deserialize, Serialize};

use crate::batch::{HostBatch, SharedBatchBuilder};
use crate::config::TrainConfig;
use crate::error::{Result, TrainError};

/// `data.decoders`: how many decode processes feed the trainer.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum Decoders {
    /// From the cores available: all but two (the trainer's), at most
    /// [`Decoders::AUTO_MAX`]; none on a machine of two cores or fewer. Falls back to
    /// in-process decoding, with a warning, when decoders cannot start.
    #[default]
    Auto,
    /// Exactly this many; 0 = decode in-process on `data.loader_threads`.
    Count(usize),
}

impl Decoders {
    /// The most decoders `auto` starts.
    pub const AUTO_MAX: usize = 12;

    /// The number of decoders on a machine with `cores` cores.
    pub fn resolve(self, cores: usize) -> usize {
        match self {
            Decoders::Count(k) => k,
            Decoders::Auto if cores <= 2 => 0,
            Decoders::Auto => (cores - 2).min(Self::AUTO_MAX),
        }
    }
}

impl std::fmt::Display for Decoders {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Decoders::Auto => f.write_str("auto"),
            Decoders::Count(k) => write!(f, "{k}"),
        }
    }
}

impl std::str::FromStr for Decoders {
    type Err = String;
    fn from_str(s: &str) -> std::result::Result<Self, String> {
        match s.trim() {
            "auto" => Ok(Decoders::Auto),
            n => n.parse().map(Decoders::Count).map_err(|_| {
                format!("`{s}` is neither \"auto\" nor a number of decoders (0 = in-process)")
            }),
        }
    }
}

impl Serialize for Decoders {
    fn serialize<S: serde::Serializer>(&self, s: S) -> std::result::Result<S::Ok, S::Error> {
        match self {
            Decoders::Auto => s.serialize_str("auto"),
            Decoders::Count(k) => s.serialize_u64(*k as u64),
        }
    }
}

impl<'de> Deserialize<'de> for Decoders {
    fn deserialize<D: serde::Deserializer<'de>>(d: D) -> std::result::Result<Self, D::Error> {
        struct V;
        impl serde::de::Visitor<'_> for V {
            type Value = Decoders;
            fn expecting(&self, f: &mut std::fmt::Formatter) -> std::fmt::Result {
                f.write_str("\"auto\" or a number of decoders (0 = in-process)")
            }
            fn visit_u64<E: serde::de::Error>(self, v: u64) -> std::result::Result<Decoders, E> {
                Ok(Decoders::Count(v as usize))
            }
            fn visit_i64<E: serde::de::Error>(self, v: i64) -> std::result::Result<Decoders, E> {
                usize::try_from(v).map(Decoders::Count).map_err(|_| {
                    E::custom(format!("{v} decoders: expected 0 or more, or \"auto\""))
                })
            }
            fn visit_str<E: serde::de::Error>(self, v: &str) -> std::result::Result<Decoders, E> {
                v.parse().map_err(E::custom)
            }
        }
        d.deserialize_any(V)
    }
}

/// How a [`BatchSource`] gets its snippets.
#[derive(Clone)]
pub enum SourcePlan {
    /// Load in this process with `threads` rayon threads (0 = the cores available).
    InProcess {
        loader: Arc<SnippetLoader>,
        threads: usize,
    },
    /// Decoders through shared memory.
    Shared {
        /// Decoders (spawned, or sidecars in slots 0..k).
        k: usize,
        /// Connect to sidecars started under `options.name` instead of spawning.
        connect: bool,
        config: DecodeConfig,
        options: PoolOptions,
        /// What to fall back to if the decoders cannot start (`data.decoders = "auto"`).
        fallback: Option<(Arc<SnippetLoader>, usize)>,
    },
}

impl std::fmt::Debug for SourcePlan {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(&self.describe())
    }
}

impl SourcePlan {
    /// The plan `[data]` asks for: `data.decoder_service` (sidecars), else
    /// `data.decoders` resolved against the cores available, else in-process.
    ///
    /// # Errors
    /// `data.decoder_service` without a number of decoders.
    pub fn from_config(config: &TrainConfig, loader: Arc<SnippetLoader>) -> Result<Self> {
        let d = &config.data;
        let cores = std::thread::available_parallelism()
            .map(|n| n.get())
            .unwrap_or(1);
        let connect = !d.decoder_service.is_empty();
        let k = match (connect, d.decoders) {
            (true, Decoders::Count(k)) if k > 0 => k,
            (true, _) => {
                return Err(TrainError::ConfigValue {
                    key: "data.decoders".into(),
                    message: format!(
                        "connecting to the decoders of `{}` (data.decoder_service) needs their \
                         number: set data.decoders (or --decoders) to K for slots 0..K",
                        d.decoder_service
                    ),
                })
            }
            (false, decoders) => decoders.resolve(cores),
        };
        if k == 0 {
            return Ok(SourcePlan::InProcess {
                loader,
                threads: d.loader_threads,
            });
        }
        let options = PoolOptions {
            name: connect.then(|| d.decoder_service.clone()),
            ..PoolOptions::default()
        };
        Ok(SourcePlan::Shared {
            k,
            connect,
            config: decode_config(config)?,
            options,
            fallback: (d.decoders == Decoders::Auto).then_some((loader, d.loader_threads)),
        })
    }

    /// `in-process (N threads)` or `K decoders (spawned|sidecars of NAME)`, for logs.
    pub fn describe(&self) -> String {
        match self {
            SourcePlan::InProcess { threads, .. } => format!(
                "in-process ({} loader threads)",
                if *threads == 0 {
                    "all".to_string()
                } else {
                    threads.to_string()
                }
            ),
            SourcePlan::Shared {
                k,
                connect: true,
                options,
                ..
            } => format!(
                "{k} decoder sidecar(s) of pool `{}`",
                options.name.as_deref().unwrap_or_default()
            ),
            SourcePlan::Shared { k, .. } => format!("{k} decoder process(es), shared memory"),
        }
    }
}

/// The [`DecodeConfig`] under which decoders load exactly what `trainer::open_training_data`
/// loads in-process (same dataset options, size, augmentation and seed), with the u8
/// payload. Sidecars must be started with it (`scipad-worker --print-decode-config`).
///
/// # Errors
/// No dataset path.
pub fn decode_config(config: &TrainConfig) -> Result<DecodeConfig> {
    if config.data.path.is_empty() {
        return Err(TrainError::ConfigValue {
            key: "data.path".into(),
            message: "no dataset given (set data.path or pass --data DIR)".into(),
        });
    }
    let (dataset, snippet) = crate::trainer::loader_options(config);
    let mut c = DecodeConfig::from_options(
        config.data.path.clone(),
        &dataset,
        &snippet,
        config.data.semantic_labels,
    );
    // A quarter of f32's bytes through shared memory; converted during the one copy.
    c.payload = Element::U8;
    Ok(c)
}

/// What waiting for batches cost, over a run.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct WaitStats {
    /// Batches taken.
    pub batches: u64,
    /// Time the consumer was blocked on the next batch, in all.
    pub total_seconds: f64,
    /// The longest single wait.
    pub max_seconds: f64,
}

impl WaitStats {
    pub fn record(&mut self, waited: Duration) {
        let s = waited.as_secs_f64();
        self.batches += 1;
        self.total_seconds += s;
        self.max_seconds = self.max_seconds.max(s);
    }

    /// Mean wait per batch.
    pub fn mean_seconds(&self) -> f64 {
        if self.batches == 0 {
            0.0
        } else {
            self.total_seconds / self.batches as f64
        }
    }
}

/// Batches from a background thread, in the order of the groups (see the module docs).
pub struct BatchSource<T, E> {
    rx: Receiver<std::result::Result<(T, HostBatch), E>>,
    handle: Option<JoinHandle<()>>,
    wait: WaitStats,
    description: String,
}

impl<T: Send + 'static, E: From<TrainError> + Send + 'static> BatchSource<T, E> {
    /// Starts the source. `groups` yields `(tag, snippet indices)` per batch; an `Err`
    /// from it is delivered after the batches before it, and ends the source. `prefetch`
    /// bounds how far ahead of the consumer the source works (in batches).
    ///
    /// Returns once the source runs: for decoders, once every one reported ready.
    ///
    /// # Errors
    /// The loader threads or the decoders cannot start (with `data.decoders = "auto"`,
    /// decoders that cannot start fall back to in-process loading with a warning).
    pub fn start<I>(plan: SourcePlan, groups: I, prefetch: usize) -> Result<Self>
    where
        I: Iterator<Item = std::result::Result<(T, Vec<usize>), E>> + Send + 'static,
    {
        let prefetch = prefetch.max(1);
        let (ready_tx, ready_rx) = sync_channel::<Result<String>>(1);
        let capacity = match plan {
            SourcePlan::InProcess { .. } => prefetch,
            SourcePlan::Shared { .. } => 1,
        };
        let (tx, rx) = sync_channel(capacity);
        let handle = std::thread::Builder::new()
            .name("scipad-batches".into())
            .spawn(move || run_source(plan, groups, prefetch, tx, ready_tx))
            .map_err(|e| TrainError::Runtime(format!("cannot start the batch thread: {e}")))?;
        let description = match ready_rx.recv() {
            Ok(Ok(d)) => d,
            Ok(Err(e)) => {
                let _ = handle.join();
                return Err(e);
            }
            Err(_) => {
                let _ = handle.join();
                return Err(TrainError::Runtime(
                    "the batch thread ended before it started".into(),
                ));
            }
        };
        Ok(BatchSource {
            rx,
            handle: Some(handle),
            wait: WaitStats::default(),
            description,
        })
    }
}

impl<T, E> BatchSource<T, E> {
    /// The next batch and its tag, `None` when the groups are exhausted. The time blocked
    /// here is added to [`BatchSource::wait`] and returned with it.
    pub fn next_batch(&mut self) -> Option<(std::result::Result<(T, HostBatch), E>, Duration)> {
        let t0 = Instant::now();
        let item = self.rx.recv().ok()?;
        let waited = t0.elapsed();
        self.wait.record(waited);
        Some((item, waited))
    }

    /// Waiting so far.
    pub fn wait(&self) -> WaitStats {
        self.wait
    }

    /// Where the batches come from, for logs.
    pub fn description(&self) -> &str {
        &self.description
    }
}

impl<T, E> Drop for BatchSource<T, E> {
    fn drop(&mut self) {
        // Dropping the receiver makes the thread's next send fail, so it ends (and with it
        // the decode pool, which shuts its decoders down).
        let (_tx, rx) = sync_channel(1);
        drop(std::mem::replace(&mut self.rx, rx));
        if let Some(h) = self.handle.take() {
            let _ = h.join();
        }
    }
}

type Sender<T, E> = SyncSender<std::result::Result<(T, HostBatch), E>>;

fn run_source<T, E, I>(
    plan: SourcePlan,
    groups: I,
    prefetch: usize,
    tx: Sender<T, E>,
    ready: SyncSender<Result<String>>,
) where
    E: From<TrainError>,
    I: Iterator<Item = std::result::Result<(T, Vec<usize>), E>>,
{
    let description = plan.describe();
    let (loader, threads) = match plan {
        SourcePlan::InProcess { loader, threads } => (loader, threads),
        SourcePlan::Shared {
            k,
            connect,
            config,
            options,
            fallback,
        } => {
            let started = if connect {
                DecodePool::connect(k, config, options)
            } else {
                DecodePool::spawn(k, config, options)
            };
            match (started, fallback) {
                (Ok(pool), _) => {
                    tracing::info!(pool = pool.name(), decoders = k, "decoders ready");
                    let _ = ready.send(Ok(description));
                    return run_shared(pool, groups, prefetch, tx);
                }
                (Err(e), Some((loader, threads))) => {
                    tracing::warn!(
                        error = %e,
                        "data.decoders = \"auto\": the decoders did not start; decoding in-process \
                         (set data.decoders = 0 to silence this, or give /dev/shm more room)"
                    );
                    (loader, threads)
                }
                (Err(e), None) => {
                    let _ = ready.send(Err(TrainError::Runtime(format!(
                        "the decoders did not start: {e}"
                    ))));
                    return;
                }
            }
        }
    };
    let pool = match rayon::ThreadPoolBuilder::new()
        .num_threads(threads)
        .thread_name(|i| format!("scipad-loader-{i}"))
        .build()
    {
        Ok(p) => p,
        Err(e) => {
            let _ = ready.send(Err(TrainError::Runtime(format!(
                "cannot start loader threads: {e}"
            ))));
            return;
        }
    };
    let _ = ready.send(Ok(SourcePlan::InProcess {
        loader: loader.clone(),
        threads,
    }
    .describe()));
    for item in groups {
        let item = item.and_then(|(tag, group)| {
            pool.install(|| {
                group
                    .par_iter()
                    .map(|&i| loader.load(i).map_err(TrainError::from))
                    .collect::<Result<Vec<_>>>()
                    .and_then(|samples| HostBatch::from_samples(&samples))
            })
            .map(|b| (tag, b))
            .map_err(E::from)
        });
        let failed = item.is_err();
        if tx.send(item).is_err() || failed {
            return; // consumer gone, or the error is delivered: stop.
        }
    }
}

/// The decoders' loop: keep `prefetch` groups requested ahead of the one being assembled.
fn run_shared<T, E, I>(mut pool: DecodePool, mut groups: I, prefetch: usize, tx: Sender<T, E>)
where
    E: From<TrainError>,
    I: Iterator<Item = std::result::Result<(T, Vec<usize>), E>>,
{
    let mut requested: VecDeque<(T, Vec<usize>)> = VecDeque::new();
    let mut deferred: Option<E> = None;
    let mut exhausted = false;
    loop {
        while !exhausted && requested.len() <= prefetch {
            match groups.next() {
                None => exhausted = true,
                Some(Err(e)) => {
                    deferred = Some(e);
                    exhausted = true;
                }
                Some(Ok((tag, group))) => {
                    if let Err(e) = pool.request(&group) {
                        let _ = tx.send(Err(E::from(decode_error(e))));
                        return;
                    }
                    requested.push_back((tag, group));
                }
            }
        }
        let Some((tag, group)) = requested.pop_front() else {
            if let Some(e) = deferred {
                let _ = tx.send(Err(e));
            }
            return;
        };
        let item = assemble(&mut pool, &group)
            .map(|b| (tag, b))
            .map_err(E::from);
        let failed = item.is_err();
        if tx.send(item).is_err() || failed {
            return;
        }
    }
}

/// The batch of `group` from the pool, in order; each sample dropped right after its copy.
fn assemble(pool: &mut DecodePool, group: &[usize]) -> Result<HostBatch> {
    let mut builder: Option<SharedBatchBuilder> = None;
    for &want in group {
        let sample = pool.next_sample().map_err(decode_error)?.ok_or_else(|| {
            TrainError::Runtime(format!("the decoders ran dry before snippet {want}"))
        })?;
        if sample.index() != want {
            return Err(TrainError::Runtime(format!(
                "the decoders delivered snippet {} where snippet {want} was due",
                sample.index()
            )));
        }
        builder
            .get_or_insert_with(|| SharedBatchBuilder::new(&sample, group.len()))
            .push(&sample)?;
    }
    builder
        .ok_or_else(|| TrainError::Batch("a batch needs at least one sample".into()))?
        .finish()
}

fn decode_error(e: scipad_decode::DecodeError) -> TrainError {
    TrainError::Runtime(format!("decode workers: {e}"))
}

/// The decoder executable a trainer binary hands its pools (itself, with a leading
/// argument), see [`scipad_decode::set_default_program`].
pub fn use_own_binary_for_decoders(subcommand: &str) {
    if let Ok(exe) = std::env::current_exe() {
        scipad_decode::set_default_program(exe, vec![subcommand.to_string()]);
    }
}
