//! A worker under the coordinator: join, receive the run, train with averaged gradients.
//!
//! Per step: the leases of the worker's data ranks (fetched ahead on a loader thread together
//! with their batches, so data preparation overlaps the compute and the all-reduce), forward
//! and backward for each, their summed flat gradient through the ring all-reduce (divided by
//! the data ranks in all), the optimiser step on every replica, data rank 0's BatchNorm
//! statistics set everywhere, then the commit, which returns when every replica has applied
//! the step, and rank 0's checkpoint when the lease asks for one (after the commit, so a
//! checkpoint only ever holds a committed step).
//!
//! A lost peer (a failed all-reduce, or the coordinator re-forming the world) voids the step
//! in flight: the replica rolls back to its snapshot of the last committed step, rejoins, and
//! goes on in the re-formed world, possibly with more data ranks (docs/FAULT_TOLERANCE.md).

use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

use burn::module::Module;
use burn::store::ModuleRecord;
use scipad_proto::v1::coordinator_client::CoordinatorClient;
use scipad_proto::v1::*;
use scipad_proto::{MAX_MESSAGE_BYTES, PROTOCOL_VERSION};
use scipad_train::backend::open_device;
use scipad_train::batch_source::{BatchSource, Decoders, SourcePlan, WaitStats};
use scipad_train::checkpoint::{CheckpointFailures, CheckpointSink};
use scipad_train::config::{BackendKind, BatchNormMode, TrainConfig};
use scipad_train::trainer::{
    open_training_data, CheckpointState, RunInfo, StepReport, TrainObserver, Trainer,
    TrainerSnapshot,
};
use tokio_stream::wrappers::TcpListenerStream;
use tokio_stream::StreamExt;

use crate::error::{DistError, Result};
use crate::flat::{
    flatten, gradient_device, parameter_checksum, running_statistics, set_running_statistics,
    sync_running_statistics, unflatten, FlatGradients,
};
use crate::ring::{
    connect_channel, RingInbox, RingMember, RingPlace, RingReceivers, RingStatistics,
};
use crate::security::{AuthChannel, Security};
use crate::CODE_VERSION;
use scipad_telemetry::metrics;

/// The step's numbers into `scipad_worker_*` (the all-reduce and checkpoint times are
/// recorded where they are measured).
fn record_step(
    step: u64,
    images: usize,
    m: &scipad_train::step::StepMetrics,
    learning_rate: f64,
    seconds: f64,
    data_wait_seconds: f64,
    images_per_second: f64,
) {
    let w = metrics::worker();
    w.steps.inc();
    w.step.set(step as f64);
    w.images.inc_by(images as u64);
    w.images_per_second.set(images_per_second);
    w.set_loss(m.loss as f64, m.photometric as f64, m.smoothness as f64);
    w.learning_rate.set(learning_rate);
    w.step_seconds.observe(seconds);
    w.data_wait_seconds.observe(data_wait_seconds);
}

/// How a worker joins a run.
#[derive(Debug, Clone)]
pub struct WorkerOptions {
    /// `host:port` of the coordinator.
    pub coordinator: String,
    /// Where this worker's collective service listens (port 0 = any free port).
    pub listen: std::net::SocketAddr,
    /// The address peers use to reach it; default: the listen address, or the host name
    /// when listening on all interfaces.
    pub advertise: Option<String>,
    /// Worker-local settings that override the run's configuration.
    pub backend: Option<BackendKind>,
    pub data: Option<String>,
    pub store: Option<String>,
    /// Decode processes (`data.decoders`) and sidecar pool (`data.decoder_service`) of this
    /// worker: how it loads its batches does not change them, so each worker chooses.
    pub decoders: Option<Decoders>,
    pub decoder_service: Option<String>,
    /// A rank from the launcher, or the coordinator chooses.
    pub rank: Option<u32>,
    /// Digest of a configuration file given to this worker ([`crate::config_digest`]).
    pub config_digest: Option<String>,
    /// How long to keep retrying the coordinator.
    pub connect_patience: Duration,
    /// How long an all-reduce waits for the previous rank ([`RingMember::receive_timeout`]),
    /// and a world's first all-reduce, which waits out every member's first step and so its
    /// GPU kernels' tuning ([`RingMember::first_receive_timeout`]).
    pub allreduce_timeout: Duration,
    pub first_allreduce_timeout: Duration,
    /// Who may call this worker's collective service, and how it calls the coordinator and
    /// its peer (the run's token, TLS, or loopback-only plaintext).
    pub security: Security,
}

/// What a worker did.
#[derive(Debug, Clone)]
pub struct WorkerSummary {
    pub rank: u32,
    pub world_size: u32,
    pub steps: u64,
    pub last_checksum: String,
    /// Time the loop was blocked waiting for batches.
    pub data_wait: WaitStats,
}

/// The ring's stripes as the coordinator set them (0, from an older coordinator: 1).
fn ring_stripes(joined: &JoinReply) -> usize {
    (joined.ring_stripes as usize).max(1)
}

fn hostname() -> String {
    std::env::var("HOSTNAME")
        .ok()
        .or_else(|| std::fs::read_to_string("/etc/hostname").ok())
        .map(|h| h.trim().to_string())
        .filter(|h| !h.is_empty())
        .unwrap_or_else(|| "localhost".into())
}

fn client(ch: AuthChannel) -> CoordinatorClient<AuthChannel> {
    CoordinatorClient::new(ch)
        .max_decoding_message_size(MAX_MESSAGE_BYTES)
        .max_encoding_message_size(MAX_MESSAGE_BYTES)
}

/// Joins the coordinator at `options.coordinator` and trains until the run ends.
///
/// # Errors
/// The coordinator is unreachable (after retries with back-off) or refuses the worker;
/// the backend, data or model fail; a peer is lost; the run fails elsewhere.
pub fn run_worker(
    options: WorkerOptions,
    observer: &mut dyn TrainObserver,
) -> Result<WorkerSummary> {
    let rt = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .enable_all()
        .thread_name("scipad-grpc")
        .build()
        .map_err(|e| DistError::Io(format!("cannot start the async runtime: {e}")))?;

    // The collective service listens before joining, so peers can reach it at once.
    options.security.check_listen(options.listen, "--listen")?;
    let mut grpc = options.security.server_builder()?;
    let listener = rt
        .block_on(tokio::net::TcpListener::bind(options.listen))
        .map_err(|e| DistError::Listen {
            address: options.listen.to_string(),
            message: e.to_string(),
        })?;
    let local = listener
        .local_addr()
        .map_err(|e| DistError::Io(e.to_string()))?;
    let advertise = options.advertise.clone().unwrap_or_else(|| {
        if local.ip().is_unspecified() {
            format!("{}:{}", hostname(), local.port())
        } else {
            local.to_string()
        }
    });
    let (inbox, inbox_rx) = RingInbox::new();
    let ring_checks = inbox.clone();
    let server = rt.spawn(
        grpc.add_service(options.security.guard(inbox.into_service()))
            .serve_with_incoming(TcpListenerStream::new(listener)),
    );

    let backend = options
        .backend
        .map(|b| b.name().to_string())
        .unwrap_or_default();
    let request = JoinRequest {
        protocol_version: PROTOCOL_VERSION,
        code_version: CODE_VERSION.to_string(),
        requested_rank: options.rank.map(|r| r as i32).unwrap_or(-1),
        collective_address: advertise.clone(),
        config_digest: options.config_digest.clone().unwrap_or_default(),
        hostname: hostname(),
        backend: backend.clone(),
        rejoin_generation: 0,
        rejoin_rank: 0,
    };
    let inbox = Arc::new(inbox_rx);
    // A coordinator that goes away mid-run (a crash, a rescheduled pod) is waited for: the
    // worker reconnects with back-off for up to `connect_patience` and joins the restarted
    // coordinator's run, which resumes from its last checkpoint.
    let mut lost_coordinator: Option<Instant> = None;
    let (result, coord, current) = loop {
        let channel = match rt.block_on(connect_channel(
            &options.coordinator,
            options.connect_patience,
            &options.security,
        )) {
            Ok(c) => c,
            Err(e) => {
                server.abort();
                rt.shutdown_timeout(Duration::from_secs(1));
                return Err(e);
            }
        };
        let mut coord = client(channel);
        let joined = match rt.block_on(coord.join(request.clone())) {
            Ok(j) => j.into_inner(),
            // A restarted coordinator still loading its checkpoint: not an answer yet.
            Err(s)
                if lost_coordinator.is_some_and(|t| t.elapsed() < options.connect_patience)
                    && matches!(DistError::from(s.clone()), DistError::CoordinatorLost(_)) =>
            {
                std::thread::sleep(Duration::from_millis(500));
                continue;
            }
            Err(s) => {
                server.abort();
                rt.shutdown_timeout(Duration::from_secs(1));
                return Err(match DistError::from(s) {
                    DistError::CoordinatorLost(m) => DistError::Connect {
                        address: options.coordinator.clone(),
                        message: format!(
                            "the connection broke while waiting to join ({m}): the coordinator \
                             went away or stopped answering HTTP/2 keep-alive pings for {} s",
                            crate::ring::KEEPALIVE_TIMEOUT.as_secs()
                        ),
                    },
                    other => other,
                });
            }
        };
        tracing::info!(rank = joined.rank, world = joined.world_size, generation = joined.generation, collective = %advertise, ring_stripes = ring_stripes(&joined), "joined the run");
        let mut current = (joined.generation, joined.rank);
        let result = train_under_coordinator(
            &rt,
            &mut coord,
            &options,
            joined,
            &request,
            &ring_checks,
            &inbox,
            &mut current,
            observer,
        );
        match result {
            Err(DistError::CoordinatorLost(why)) => {
                tracing::warn!(
                    error = %why,
                    patience_s = options.connect_patience.as_secs(),
                    "the coordinator is gone; reconnecting to join its restarted run (it resumes from its last checkpoint)"
                );
                metrics::worker().error("coordinator_lost");
                lost_coordinator = Some(Instant::now());
            }
            other => break (other, coord, current),
        }
    };
    let mut coord = coord;
    if let Err(e) = &result {
        metrics::worker().error(match e {
            DistError::Train(_) => "train",
            DistError::Ring(_) => "allreduce",
            DistError::Connect { .. } | DistError::Refused(_) | DistError::Unauthenticated(_) => {
                "rpc"
            }
            _ => "run",
        });
        // Best effort: tell the coordinator, so the others stop at once.
        let (generation, rank) = current;
        let _ = rt.block_on(coord.abort(AbortRequest {
            generation,
            rank,
            message: e.to_string(),
        }));
    }
    server.abort();
    rt.shutdown_timeout(Duration::from_secs(1));
    result
}

/// Whether `e` voids the step in flight and calls for a re-formed world (a peer is gone or
/// the coordinator is re-forming), rather than ending the run.
fn calls_for_reform(e: &DistError) -> bool {
    matches!(e, DistError::Reformed(_) | DistError::Ring(_))
}

/// Why the coordinator stopped this worker, when it did (the run ended, or the worker was
/// declared lost and is fenced out).
type Verdict = Arc<std::sync::Mutex<Option<String>>>;

/// The heartbeats of one generation: a coordinator that says the run is over, or refuses
/// the heartbeat (this worker was declared lost), sets `stopped` and the `verdict`; a newer
/// generation in its reply (a re-form) goes to `newest`.
fn start_heartbeats(
    rt: &tokio::runtime::Runtime,
    coord: &CoordinatorClient<AuthChannel>,
    generation: u64,
    rank: u32,
    stopped: &Arc<AtomicBool>,
    newest: &Arc<AtomicU64>,
    verdict: &Verdict,
) -> tokio::task::JoinHandle<()> {
    let mut c = coord.clone();
    let (stopped, newest, verdict) = (stopped.clone(), newest.clone(), verdict.clone());
    rt.spawn(async move {
        loop {
            let reply = c
                .heartbeat(HeartbeatRequest {
                    generation,
                    rank,
                    step: 0,
                })
                .await;
            match reply {
                Ok(r) => {
                    let r = r.into_inner();
                    if !r.running {
                        if !r.error.is_empty() {
                            verdict.lock().unwrap().get_or_insert(r.error);
                        }
                        stopped.store(true, Ordering::SeqCst);
                    }
                    newest.fetch_max(r.generation, Ordering::SeqCst);
                }
                Err(s) if s.code() == tonic::Code::FailedPrecondition => {
                    verdict
                        .lock()
                        .unwrap()
                        .get_or_insert(s.message().to_string());
                    stopped.store(true, Ordering::SeqCst);
                }
                Err(_) => {}
            }
            tokio::time::sleep(Duration::from_millis(500)).await;
        }
    })
}

/// A task that ends when this is dropped (every way out of the training loop).
struct AbortOnDrop(tokio::task::JoinHandle<()>);

impl Drop for AbortOnDrop {
    fn drop(&mut self) {
        self.0.abort();
    }
}

/// The replica's state at the last committed step: what a void step rolls back to.
struct Committed {
    trainer: TrainerSnapshot,
    statistics: FlatGradients,
}

impl Committed {
    fn take(trainer: &Trainer) -> Self {
        Committed {
            trainer: trainer.snapshot(),
            statistics: running_statistics(trainer.model()),
        }
    }

    fn restore(&self, trainer: &mut Trainer) {
        trainer.rollback(&self.trainer);
        trainer.map_model(|m| set_running_statistics(m, &self.statistics));
    }
}

/// What the step loop keeps across generations.
struct Progress {
    steps: u64,
    last_checksum: String,
    data_wait: WaitStats,
    started: bool,
    /// Rank 0's failed checkpoints in a row (a new rank 0 after a re-form starts afresh).
    failures: CheckpointFailures,
}

#[allow(clippy::too_many_arguments)]
fn train_under_coordinator(
    rt: &tokio::runtime::Runtime,
    coord: &mut CoordinatorClient<AuthChannel>,
    options: &WorkerOptions,
    mut joined: JoinReply,
    request: &JoinRequest,
    ring_checks: &RingInbox,
    inbox: &Arc<RingReceivers>,
    current: &mut (u64, u32),
    observer: &mut dyn TrainObserver,
) -> Result<WorkerSummary> {
    let (rank, generation) = (joined.rank, joined.generation);
    let mut config =
        TrainConfig::from_toml_str(&joined.config_toml, "the coordinator's configuration")?;
    if let Some(b) = options.backend {
        config.run.backend = b;
    }
    if let Some(d) = &options.data {
        config.data.path = d.clone();
    }
    if let Some(s) = &options.store {
        config.run.store = s.clone();
    }
    if let Some(d) = options.decoders {
        config.data.decoders = d;
    }
    if let Some(s) = &options.decoder_service {
        config.data.decoder_service = s.clone();
    }

    // Heartbeats start at once: loading the weights, the model and the dataset can take a
    // while, and the coordinator counts silence from the moment the world is complete.
    let stopped = Arc::new(AtomicBool::new(false));
    let newest = Arc::new(AtomicU64::new(generation));
    let verdict: Verdict = Default::default();
    let mut heartbeat = AbortOnDrop(start_heartbeats(
        rt, coord, generation, rank, &stopped, &newest, &verdict,
    ));

    // The initial weights, so every replica starts identical (on resume: the checkpoint's
    // weights, then its optimiser state).
    let expected = joined.weights_bytes + joined.optimizer_bytes;
    let mut weights = Vec::with_capacity(expected as usize);
    let mut stream = rt
        .block_on(coord.initial_weights(WeightsRequest { generation, rank }))?
        .into_inner();
    while let Some(chunk) = rt.block_on(stream.next()) {
        weights.extend_from_slice(&chunk?.data);
    }
    if weights.len() as u64 != expected {
        return Err(DistError::RunFailed(format!(
            "received {} bytes of initial weights, expected {expected}",
            weights.len(),
        )));
    }
    let optimizer = weights.split_off(joined.weights_bytes as usize);
    let device = open_device(config.run.backend)?;
    let mut local = config.clone();
    // The initial weights hold every weight: the ImageNet files are only read by the coordinator.
    local.model.resnet18_weights.clear();
    local.model.resnet50_weights.clear();
    let (mut trainer, _) = Trainer::new(local, &device)?;
    if joined.resume_step > 0 {
        trainer.restore(
            &weights,
            &optimizer,
            joined.resume_step,
            "the coordinator's checkpoint",
        )?;
        tracing::info!(
            step = joined.resume_step,
            "resuming from the coordinator's checkpoint"
        );
    }
    let record = ModuleRecord::from_bytes(burn::tensor::Bytes::from_bytes_vec(weights))
        .map_err(|e| DistError::RunFailed(format!("the initial weights do not load: {e:?}")))?;
    let mut load_error = None;
    if joined.resume_step == 0 {
        trainer.map_model(|m| match m.clone().try_load_record(record) {
            Ok(m) => m,
            Err(e) => {
                load_error = Some(format!("{e:?}"));
                m
            }
        });
    }
    if let Some(e) = load_error {
        return Err(DistError::RunFailed(format!(
            "the initial weights do not fit this model: {e}"
        )));
    }

    let loader = open_training_data(&config)?;
    if loader.len() as u64 != joined.dataset_snippets {
        return Err(DistError::RunFailed(format!(
            "the dataset at {} has {} snippets, the coordinator's has {}: every worker needs the same data",
            config.data.path,
            loader.len(),
            joined.dataset_snippets
        )));
    }
    let mut committed = Committed::take(&trainer);
    let mut progress = Progress {
        steps: 0,
        last_checksum: String::new(),
        data_wait: WaitStats::default(),
        started: false,
        failures: CheckpointFailures::new(config.run.checkpoint_failures),
    };
    // One generation after the other: a lost peer voids the step in flight, the replica
    // rolls back to the last committed step and rejoins, and the re-formed world goes on.
    loop {
        *current = (joined.generation, joined.rank);
        ring_checks.expect(
            joined.generation,
            joined.world_size as usize,
            joined.rank as usize,
            ring_stripes(&joined),
        );
        let m = metrics::worker();
        m.rank.set(joined.rank as f64);
        m.world_size.set(joined.world_size as f64);
        m.total_steps.set(joined.total_steps as f64);
        let outcome = train_generation(
            rt,
            coord,
            options,
            &config,
            &joined,
            inbox,
            &stopped,
            &newest,
            &loader,
            &mut trainer,
            &mut committed,
            &mut progress,
            observer,
        );
        match outcome {
            Ok(()) => break,
            Err(e) if calls_for_reform(&e) => {
                tracing::warn!(
                    error = %e,
                    generation = joined.generation,
                    rank = joined.rank,
                    void_step = committed.trainer.step + 1,
                    "step void: rolling back to the last committed step and rejoining"
                );
                committed.restore(&mut trainer);
                let mut again = request.clone();
                again.rejoin_generation = joined.generation;
                again.rejoin_rank = joined.rank;
                let next = rt.block_on(coord.join(again))?.into_inner();
                tracing::warn!(
                    generation = next.generation,
                    rank = next.rank,
                    world = next.world_size,
                    data_ranks = ?next.data_ranks,
                    from_step = next.resume_step + 1,
                    "rejoined the re-formed world"
                );
                if next.resume_step != committed.trainer.step {
                    return Err(DistError::RunFailed(format!(
                        "the re-formed world goes on from step {}, but this replica's last \
                         committed step is {}",
                        next.resume_step + 1,
                        committed.trainer.step
                    )));
                }
                heartbeat = AbortOnDrop(start_heartbeats(
                    rt,
                    coord,
                    next.generation,
                    next.rank,
                    &stopped,
                    &newest,
                    &verdict,
                ));
                joined = next;
            }
            Err(e) => {
                drop(heartbeat);
                // The coordinator's word (fenced out, the run failed elsewhere) says more
                // than what it left behind here (an interrupted all-reduce).
                return Err(match verdict.lock().unwrap().take() {
                    Some(v) if stopped.load(Ordering::SeqCst) => DistError::RunFailed(v),
                    _ => e,
                });
            }
        }
    }
    drop(heartbeat);
    Ok(WorkerSummary {
        rank: joined.rank,
        world_size: joined.world_size,
        steps: progress.steps,
        last_checksum: progress.last_checksum,
        data_wait: progress.data_wait,
    })
}

/// The steps of one generation, until the run ends (`Ok`) or the generation does (an error
/// for which [`calls_for_reform`] holds) or the run fails.
#[allow(clippy::too_many_arguments)]
fn train_generation(
    rt: &tokio::runtime::Runtime,
    coord: &mut CoordinatorClient<AuthChannel>,
    options: &WorkerOptions,
    config: &TrainConfig,
    joined: &JoinReply,
    inbox: &Arc<RingReceivers>,
    stopped: &Arc<AtomicBool>,
    newest: &Arc<AtomicU64>,
    loader: &Arc<scipad_data::snippet::SnippetLoader>,
    trainer: &mut Trainer,
    committed: &mut Committed,
    progress: &mut Progress,
    observer: &mut dyn TrainObserver,
) -> Result<()> {
    let (rank, world, generation) = (joined.rank, joined.world_size, joined.generation);
    let data_ranks: Vec<u32> = if joined.data_ranks.is_empty() {
        vec![rank]
    } else {
        joined.data_ranks.clone()
    };
    let data_world = if joined.data_world == 0 {
        world
    } else {
        joined.data_world
    };
    let mut ring = rt
        .block_on(RingMember::connect_with_inbox(
            RingPlace {
                rank: rank as usize,
                world: world as usize,
                generation,
                peers: &joined.peers,
                stripes: ring_stripes(joined),
            },
            inbox.clone(),
            options.connect_patience,
            &options.security,
        ))
        .map_err(|e| DistError::Ring(e.to_string()))?;
    ring.abort = stopped.clone();
    ring.newest_generation = newest.clone();
    ring.receive_timeout = options.allreduce_timeout;
    ring.first_receive_timeout = options.first_allreduce_timeout;
    let ring = Arc::new(ring);
    // Synchronised BatchNorm sums each layer's statistics over the ring inside the forward
    // and backward passes, so every replica must run its one batch at the same time: a
    // worker holding a lost worker's data ranks computes them one after another and cannot.
    let statistics = (config.model.batch_norm == BatchNormMode::Sync && world > 1)
        .then(|| RingStatistics::new(ring.clone(), rt.handle().clone()));
    if statistics.is_some() && data_ranks.len() > 1 {
        return Err(DistError::RunFailed(format!(
            "model.batch_norm = \"sync\" needs one data rank per worker, and rank {rank} was handed data ranks {data_ranks:?} after a worker was lost: restart the run from its last checkpoint (--resume) with all {data_world} workers, or train with model.batch_norm = \"batch\""
        )));
    }

    // Rank 0 writes the checkpoints (its --store), with retention after each.
    let sink = if rank == 0 {
        Some(CheckpointSink::open(config, data_world)?)
    } else {
        None
    };
    // Leases and their batches, fetched ahead on the batch source's thread: the leases are
    // deterministic, so the decoders (or loader threads) work on the next steps' snippets
    // while this one computes and all-reduces. One lease per data rank and step.
    let leases = {
        let mut c = coord.clone();
        let handle = rt.handle().clone();
        let ranks = data_ranks.clone();
        let mut step = joined.resume_step;
        let mut next = ranks.len();
        std::iter::from_fn(move || {
            if next == ranks.len() {
                step += 1;
                next = 0;
            }
            let data_rank = ranks[next];
            next += 1;
            match handle.block_on(c.lease(LeaseRequest {
                generation,
                rank,
                step,
                data_rank: Some(data_rank),
            })) {
                Ok(r) => {
                    let lease = r.into_inner();
                    let group = lease.snippets.iter().map(|&i| i as usize).collect();
                    (!lease.done).then_some(Ok((lease, group)))
                }
                Err(s) => Some(Err(DistError::from(s))),
            }
        })
        .fuse()
    };
    let plan = SourcePlan::from_config(config, loader.clone())?;
    let mut source = BatchSource::start(plan, leases, config.data.prefetch_batches)?;
    tracing::info!(rank, generation, data_ranks = ?data_ranks, source = source.description(), "batches");
    if !progress.started {
        progress.started = true;
        observer.on_start(&RunInfo {
            dataset: loader.dataset().describe(),
            snippets: loader.len(),
            steps_per_epoch: joined.steps_per_epoch,
            total_steps: joined.total_steps,
            run_location: sink.as_ref().map(|s| s.run_location()).unwrap_or_default(),
            pretrained: Vec::new(),
            resumed_from: (joined.resume_step > 0).then_some(joined.resume_step),
            data_source: source.description().to_string(),
        });
    }

    let checksum_every = config.run.checksum_every;
    let result = (|| -> Result<()> {
        loop {
            let t0 = Instant::now();
            // This step's gradient: the sum over this worker's data ranks, each computed as
            // that rank's replica would (same batch, same seed), BatchNorm statistics from
            // data rank 0 (the smallest, so computed first).
            let mut summed: Option<FlatGradients> = None;
            let mut step_lease = None;
            let mut waited = 0.0;
            let mut snippets = 0;
            let mut losses = Vec::with_capacity(data_ranks.len());
            let mut device = None;
            let mut statistics_seconds = 0.0;
            for (i, &data_rank) in data_ranks.iter().enumerate() {
                if i > 0 {
                    // Each data rank starts from the step's running state, as its own replica
                    // would (the first one moved the depth-bin range and BatchNorm statistics).
                    trainer.map_model(|m| set_running_statistics(m, &committed.statistics));
                }
                // The source ends where the leases say the run is done.
                let Some((item, wait)) = source.next_batch() else {
                    return Ok(());
                };
                let (lease, batch) = item?;
                trainer.prepare_epoch(lease.epoch, joined.steps_per_epoch);
                if stopped.load(Ordering::SeqCst) {
                    return Err(DistError::RunFailed("the coordinator ended the run".into()));
                }
                waited += wait.as_secs_f64();
                snippets += batch.indices.len();
                let (grads, metrics) = match &statistics {
                    None => trainer.gradients(batch)?,
                    Some(sync) => {
                        sync.begin_step(lease.step);
                        let scope = scipad_model::sync_bn::scope(sync.clone());
                        let out = trainer.gradients(batch);
                        drop(scope);
                        let (calls, seconds) = sync.finish_step()?;
                        statistics_seconds += seconds;
                        tracing::debug!(
                            step = lease.step,
                            calls,
                            seconds,
                            "BatchNorm statistics synchronised"
                        );
                        out?
                    }
                };
                let model = trainer.model();
                sync_running_statistics(model);
                device = Some(gradient_device(model, &grads).ok_or_else(|| {
                    DistError::RunFailed("the backward pass produced no gradient".into())
                })?);
                let flat = flatten(model, &grads, data_rank == 0);
                drop(grads);
                summed = Some(match summed {
                    None => flat,
                    Some(mut acc) => {
                        acc.add(&flat);
                        acc
                    }
                });
                losses.push(metrics);
                step_lease = Some(lease);
            }
            let (Some(mut flat), Some(lease), Some(device)) = (summed, step_lease, device) else {
                return Ok(());
            };
            let step = lease.step;
            let _step_span = tracing::info_span!("step", step, rank).entered();
            crate::fault::point("step", step);
            let stats = rt.block_on(ring.all_reduce_sum(step, &mut flat.values))?;
            metrics::worker().allreduce_seconds.observe(stats.seconds);
            metrics::worker().allreduce_bytes.inc_by(stats.bytes_sent);
            flat.average(data_world as usize);
            let grads = unflatten(trainer.model(), &flat, &device);
            // Every replica holds the same averaged gradient, so all skip a non-finite one
            // alike; it is on the host already, so no device check.
            let finite = flat.gradients_are_finite();
            trainer.apply_known(grads, lease.learning_rate, finite)?;
            trainer.map_model(|m| set_running_statistics(m, &flat));
            crate::fault::point("applied", step);
            let metrics = mean_metrics(&losses);
            let checksum = (checksum_every > 0 && step % checksum_every == 0
                || step == joined.total_steps)
                .then(|| parameter_checksum(trainer.model()));
            let secs = t0.elapsed().as_secs_f64();
            let images_per_second = snippets as f64 / secs.max(1e-9);
            let reply = rt
                .block_on(coord.commit(CommitRequest {
                    generation,
                    rank,
                    step,
                    metrics: Some(scipad_proto::v1::StepMetrics {
                        loss: metrics.loss as f64,
                        photometric: metrics.photometric as f64,
                        smoothness: metrics.smoothness as f64,
                    }),
                    step_seconds: secs,
                    allreduce_seconds: stats.seconds + statistics_seconds,
                    data_wait_seconds: waited,
                    images_per_second,
                    parameter_checksum: checksum.clone(),
                }))?
                .into_inner();
            // Committed on every replica: this is the state a later void step rolls back to.
            *committed = Committed::take(trainer);
            // Checkpoints hold committed steps only (a void step's would be in the store
            // beside the redone one's), so rank 0 writes them after the commit.
            if let Some(sink) = sink.as_ref().filter(|_| lease.checkpoint) {
                // The single-process loop's convention: at an epoch's end, the next epoch
                // with nothing done; otherwise this epoch and the batches applied so far.
                let done_in_epoch = (step - 1) % joined.steps_per_epoch.max(1) + 1;
                let (epoch, batches_done) = if done_in_epoch == joined.steps_per_epoch {
                    (lease.epoch + 1, 0)
                } else {
                    (lease.epoch, done_in_epoch)
                };
                let upload = Instant::now();
                let state = CheckpointState {
                    step,
                    epoch,
                    batches_done,
                    learning_rate: lease.learning_rate,
                    last: metrics,
                };
                let last = step >= joined.total_steps;
                let saved = sink.save_or_tolerate(trainer, &state, last, &mut progress.failures);
                let w = metrics::worker();
                match saved {
                    Ok(Some(location)) => {
                        w.checkpoint_upload_seconds
                            .observe(upload.elapsed().as_secs_f64());
                        w.checkpoints.inc();
                        observer.on_checkpoint(&location, step);
                    }
                    Ok(None) => w.error("checkpoint"),
                    Err(e) => {
                        w.error("checkpoint");
                        return Err(e.into());
                    }
                }
            }
            progress.steps += 1;
            if let Some(c) = checksum {
                progress.last_checksum = c;
            }
            record_step(
                step,
                snippets,
                &metrics,
                lease.learning_rate,
                secs,
                waited,
                images_per_second,
            );
            observer.on_step(&StepReport {
                step,
                total_steps: joined.total_steps,
                epoch: lease.epoch,
                learning_rate: lease.learning_rate,
                metrics,
                step_seconds: secs,
                data_wait_seconds: waited,
                images_per_second,
            });
            if reply.stop {
                return Ok(());
            }
        }
    })();
    let wait = source.wait();
    drop(source);
    progress.data_wait.batches += wait.batches;
    progress.data_wait.total_seconds += wait.total_seconds;
    progress.data_wait.max_seconds = progress.data_wait.max_seconds.max(wait.max_seconds);
    result
}

/// The mean of the data ranks' step metrics (one data rank: its own).
fn mean_metrics(all: &[scipad_train::step::StepMetrics]) -> scipad_train::step::StepMetrics {
    let mut m = all[0];
    if all.len() > 1 {
        let n = all.len() as f32;
        m.loss = all.iter().map(|x| x.loss).sum::<f32>() / n;
        m.photometric = all.iter().map(|x| x.photometric).sum::<f32>() / n;
        m.smoothness = all.iter().map(|x| x.smoothness).sum::<f32>() / n;
    }
    m
}
