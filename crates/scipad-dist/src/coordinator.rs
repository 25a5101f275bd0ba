//! The coordinator: rendezvous, data leases, the step commit, heartbeats, progress.
//!
//! One process per run. It indexes the dataset (to know the snippet count), builds the
//! initial weights once (so every replica starts identical), waits for `workers` workers,
//! and then serves leases and commits until the last step is committed.
//!
//! Leases follow PyTorch's `DistributedSampler` (see `scipad_train::sampler`): the epoch's
//! permutation seeded by (seed, epoch), rank `r`'s share `r, r + N, ...`, the remainder
//! (`len % N`) and an incomplete last batch dropped. A lease is only *used* once its step is
//! committed, i.e. every rank has applied the step; the ledger records committed snippets
//! per epoch, which is what the exactly-once checks read.

use std::collections::HashMap;
use std::net::SocketAddr;
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use burn::module::Module;
use burn::tensor::Device;
use bytes::Bytes;
use scipad_proto::v1::coordinator_server::{Coordinator, CoordinatorServer};
use scipad_proto::v1::*;
use scipad_proto::{MAX_MESSAGE_BYTES, PROTOCOL_VERSION};
use scipad_train::checkpoint::{find_resume, CheckpointSink};
use scipad_train::config::TrainConfig;
use scipad_train::model::build_model;
use scipad_train::sampler::{epoch_batches, steps_per_epoch};
use scipad_train::schedule::learning_rate_at;
use scipad_train::trainer::open_training_data;
use serde::{Deserialize, Serialize};
use tokio::sync::Notify;
use tokio_stream::wrappers::TcpListenerStream;
use tonic::{Request, Response, Status};
use tracing::Instrument;

use scipad_telemetry::metrics;
use scipad_telemetry::status::{CurvePoint, StatusSnapshot, WorkerRow};

use crate::error::{DistError, Result};
use crate::ledger::{self, by_epoch, nan_if_null, LedgerFile, LedgerStep, LEDGER_FILE};
use crate::{config_digest, CODE_VERSION};

/// How the coordinator runs.
#[derive(Debug, Clone)]
pub struct CoordinatorOptions {
    pub workers: usize,
    pub config: TrainConfig,
    pub listen: SocketAddr,
    /// A worker silent for longer (once the world is complete) is lost.
    pub heartbeat_timeout: Duration,
    /// The world must be complete this long after the coordinator starts.
    pub join_timeout: Duration,
    /// When a worker is lost, the run goes on with the survivors while at least this many
    /// are left (the lost workers' data ranks move to them); below it, the run fails.
    /// `workers` makes every loss fatal.
    pub min_workers: usize,
    /// Where the HTTP server for `/metrics` and the status page listens (`None`: no server).
    pub metrics: Option<SocketAddr>,
    /// How long the HTTP server keeps serving after the run ends (Ctrl-C ends it early).
    pub linger: Duration,
    /// Who may call: the token checked on every RPC, TLS, or loopback-only plaintext.
    pub security: crate::security::Security,
    /// Connections per ring link the workers all-reduce over (`--ring-stripes`, 1 ..=
    /// [`crate::ring::MAX_RING_STRIPES`]): the same for every rank, so it is the run's.
    pub ring_stripes: usize,
}

/// One committed step, as the coordinator aggregated it.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct StepRecord {
    pub step: u64,
    pub epoch: u32,
    /// Means over the ranks (NaN, written `null`, when a rank sent no metrics).
    #[serde(deserialize_with = "nan_if_null")]
    pub loss: f64,
    #[serde(deserialize_with = "nan_if_null")]
    pub photometric: f64,
    #[serde(deserialize_with = "nan_if_null")]
    pub smoothness: f64,
    /// Sum over the ranks.
    pub images_per_second: f64,
    /// Slowest rank's all-reduce time.
    pub allreduce_seconds: f64,
}

/// One re-forming of the world after a loss.
#[derive(Debug, Clone, Serialize)]
pub struct ReformRecord {
    /// The generation formed.
    pub generation: u64,
    /// The last committed step when it formed: the survivors go on from the next one.
    pub committed_step: u64,
    /// Why: the workers lost (or the failure a survivor reported, or the replacements
    /// waiting to join).
    pub lost: Vec<String>,
    /// Replacement workers that joined in this generation (host at address), growing the
    /// world back.
    pub joined: Vec<String>,
    /// Workers in the new generation.
    pub workers: usize,
    /// The data ranks of each worker of the new generation, by its rank.
    pub data_ranks: Vec<Vec<u32>>,
}

/// What the run did, written to `<run>/coordinator.json` at the end.
#[derive(Debug, Clone, Serialize)]
pub struct RunReport {
    /// Data ranks: the workers the run started with (it keeps their data order when some
    /// are lost).
    pub world_size: usize,
    /// The first generation of this coordinator (its start time in milliseconds, so a
    /// restarted coordinator fences out the previous one's workers) and the last one.
    pub first_generation: u64,
    pub generation: u64,
    pub reforms: Vec<ReformRecord>,
    pub snippets: usize,
    pub batch_size: usize,
    pub steps_per_epoch: u64,
    pub total_steps: u64,
    pub committed_steps: u64,
    /// The checkpoint step the run resumed from (0: a fresh run).
    pub resumed_from: u64,
    /// The last step *not* in `ledger` and `steps`: 0 when they cover the whole run (an
    /// earlier coordinator's steps are read back from the store's `ledger.json`); the resume
    /// step when that file was missing or could not continue the run (a warning says why).
    pub ledger_since: u64,
    /// Per epoch, the snippet indices of committed steps in commit order (rank order within a step).
    pub ledger: Vec<Vec<u64>>,
    pub steps: Vec<StepRecord>,
    pub seconds: f64,
}

#[derive(Clone)]
struct Member {
    address: String,
    hostname: String,
    backend: String,
    last_heartbeat: Instant,
    /// The rank's last committed step and its timings (for the status page).
    last_step: u64,
    images_per_second: f64,
    data_wait_seconds: f64,
    allreduce_seconds: f64,
    /// The data ranks it computes (its own rank until a re-form gives it more).
    data_ranks: Vec<u32>,
    /// During a re-form: it has asked for its place in the next generation.
    rejoined: bool,
}

impl Member {
    /// A worker as its Join describes it, heard from now, with no step done yet.
    fn joining(r: &JoinRequest, data_ranks: Vec<u32>, rejoined: bool) -> Member {
        Member {
            address: r.collective_address.clone(),
            hostname: r.hostname.clone(),
            backend: r.backend.clone(),
            last_heartbeat: Instant::now(),
            last_step: 0,
            images_per_second: f64::NAN,
            data_wait_seconds: f64::NAN,
            allreduce_seconds: f64::NAN,
            data_ranks,
            rejoined,
        }
    }
}

#[derive(Default)]
struct State {
    /// The current generation's workers by rank; while a re-form is under way, the previous
    /// generation's, a lost one `None`.
    members: Vec<Option<Member>>,
    /// Every rank joined (the rendezvous is over; ranks are fixed until a re-form).
    complete: bool,
    generation: u64,
    /// This coordinator's first generation (see `Shared::first_generation`).
    first_generation: u64,
    /// While the world is being re-formed: the generation it is formed from.
    reforming: Option<u64>,
    /// Why the current re-form started (the workers lost).
    lost: Vec<String>,
    /// Replies to the survivors of a re-form, by (old generation, old rank).
    rejoined: HashMap<(u64, u32), JoinReply>,
    /// Each survivor's rank in the generation after (old generation, old rank): its
    /// heartbeats of the old generation still count until it has the reply.
    successors: HashMap<(u64, u32), u32>,
    reforms: Vec<ReformRecord>,
    /// Re-forms since the last committed step (a loop of them ends the run).
    reforms_since_commit: u32,
    committed: u64,
    /// Commits received for step `committed + 1`, by rank.
    pending: Vec<Option<CommitRequest>>,
    /// Leases by (step, data rank).
    leases: HashMap<(u64, u32), Vec<u64>>,
    batches: HashMap<(u32, u32), Vec<Vec<usize>>>,
    /// Committed steps' snippets, from step `ledger_since + 1`.
    ledger: Vec<LedgerStep>,
    /// See [`RunReport::ledger_since`].
    ledger_since: u64,
    /// Replacement workers waiting to join a shrunk world, by arrival: (id, member). They
    /// join at the next checkpoint step (docs/FAULT_TOLERANCE.md, rule 4).
    joiners: Vec<(u64, Member)>,
    next_joiner: u64,
    /// Replies to admitted replacements, by id.
    admitted: HashMap<u64, JoinReply>,
    /// A re-form that grows the world, under way.
    grow: Option<Grow>,
    /// What the replacements of generation `.0` receive from InitialWeights: the checkpoint
    /// they start from (weights, then optimiser state of length `.2`).
    joiner_weights: Option<(u64, Bytes, usize)>,
    steps: Vec<StepRecord>,
    failure: Option<String>,
    finished: bool,
}

/// A re-form that takes replacement workers in: it starts at the commit of checkpoint step
/// `step`; once every survivor has rejoined (rank 0 has then finished that checkpoint's
/// upload), the watchdog reads the checkpoint, which the replacements start from.
struct Grow {
    step: u64,
    loading: bool,
    weights: Option<std::result::Result<(Bytes, usize), String>>,
}

pub(crate) struct Shared {
    /// Data ranks: the world the run started with.
    world: usize,
    /// The generation of the first world this coordinator forms (its start time in ms).
    first_generation: u64,
    min_workers: usize,
    ring_stripes: usize,
    config: TrainConfig,
    config_toml: String,
    digest: String,
    /// The initial weights, then (on resume) the optimiser state.
    weights: Bytes,
    optimizer_len: usize,
    resume_step: u64,
    /// Where checkpoints, `ledger.json` and `coordinator.json` go.
    sink: CheckpointSink,
    snippets: usize,
    per_epoch: u64,
    total_steps: u64,
    state: Mutex<State>,
    changed: Notify,
    started: Instant,
    heartbeat_timeout: Duration,
    /// The run's name and store, for the status page's evaluation section.
    pub(crate) run: String,
    store_url: String,
    pub(crate) eval_store: Option<Arc<scipad_store::BlockingStore>>,
}

impl Shared {
    /// Ends the run with an error; `kind` labels `scipad_coord_errors_total`.
    fn fail(&self, kind: &str, message: String) {
        let mut s = self.state.lock().unwrap();
        if s.failure.is_none() && !s.finished {
            tracing::error!(%message, "run failed");
            s.failure = Some(message);
            let m = metrics::coordinator();
            m.error(kind);
            m.run_failed.set(1.0);
        }
        drop(s);
        self.changed.notify_waiters();
    }

    fn check_member(&self, generation: u64, rank: u32) -> std::result::Result<(), Status> {
        let s = self.state.lock().unwrap();
        if let Some(f) = &s.failure {
            return Err(Status::aborted(f.clone()));
        }
        if generation != s.generation || !s.complete {
            return Err(superseded(&s, generation, rank));
        }
        if rank as usize >= s.members.len() {
            return Err(Status::invalid_argument(format!(
                "rank {rank} is outside the world of {}",
                s.members.len()
            )));
        }
        Ok(())
    }

    /// Waits until `done(state)` returns a value; a failure ends the wait with `ABORTED`,
    /// and so does a re-form of the world when `generation` is given (the caller's).
    async fn wait_for<T>(
        &self,
        caller: Option<(u64, u32)>,
        mut done: impl FnMut(&mut State) -> Option<T>,
    ) -> std::result::Result<T, Status> {
        loop {
            let notified = self.changed.notified();
            {
                let mut s = self.state.lock().unwrap();
                if let Some(f) = &s.failure {
                    return Err(Status::aborted(f.clone()));
                }
                if let Some(v) = done(&mut s) {
                    return Ok(v);
                }
                if let Some((generation, rank)) = caller {
                    if s.generation != generation {
                        return Err(superseded(&s, generation, rank));
                    }
                }
            }
            notified.await;
        }
    }

    /// Starts re-forming the world after `why` (a lost worker, a failed all-reduce): a new
    /// generation, the uncommitted step void, every survivor asked to rejoin.
    fn start_reform(&self, s: &mut State, why: String) {
        if s.reforming.is_some() {
            s.lost.push(why);
            return;
        }
        tracing::warn!(generation = s.generation, committed = s.committed, %why, "re-forming the world");
        s.reforming = Some(s.generation);
        s.generation += 1;
        s.complete = false;
        s.lost = vec![why];
        let committed = s.committed;
        s.leases.retain(|&(step, _), _| step <= committed);
        s.pending.iter_mut().for_each(|p| *p = None);
        for m in s.members.iter_mut().flatten() {
            m.rejoined = false;
        }
        s.reforms_since_commit += 1;
        s.joiner_weights = None;
        metrics::coordinator().error("reform");
    }

    /// Grows the world back at checkpoint step `step` if replacements are waiting: a re-form
    /// whose survivors roll back to `step` (the step after it is void) and whose replacements
    /// load `step`'s checkpoint.
    fn maybe_grow(&self, s: &mut State, step: u64) {
        let alive = s.members.iter().filter(|m| m.is_some()).count();
        let room = self.world.saturating_sub(alive).min(s.joiners.len());
        if room == 0 || s.reforming.is_some() || step >= self.total_steps {
            return; // no one waits, or only standbys for a whole world
        }
        let why = format!(
            "growing back: {room} replacement worker(s) join from the checkpoint of step {step}"
        );
        self.start_reform(s, why);
        s.grow = Some(Grow {
            step,
            loading: false,
            weights: None,
        });
    }

    /// The checkpoint of `step` as InitialWeights streams it: the weights, then the
    /// optimiser state (and the latter's length).
    fn checkpoint_weights(&self, step: u64) -> std::result::Result<(Bytes, usize), String> {
        use scipad_train::checkpoint::{MODEL_PART, OPTIMIZER_PART};
        let ck = self
            .sink
            .store()
            .read_checkpoint(&self.run, step)
            .map_err(|e| e.to_string())?;
        let model = ck.part(MODEL_PART).map_err(|e| e.to_string())?;
        let optimizer = ck.part(OPTIMIZER_PART).map_err(|e| e.to_string())?;
        let mut all = Vec::with_capacity(model.len() + optimizer.len());
        all.extend_from_slice(model);
        all.extend_from_slice(optimizer);
        Ok((Bytes::from(all), optimizer.len()))
    }

    /// Forms the new generation once every survivor has rejoined: survivors keep their data
    /// ranks in rank order, each lost worker's go to the survivor with the fewest.
    fn try_complete_reform(&self, s: &mut State) -> std::result::Result<(), String> {
        let Some(from) = s.reforming else {
            return Ok(());
        };
        let alive: Vec<usize> = (0..s.members.len())
            .filter(|&r| s.members[r].is_some())
            .collect();
        if alive.len() < self.min_workers.max(1) {
            return Err(format!(
                "{} of {} workers left after losing {}: fewer than --min-workers {}",
                alive.len(),
                self.world,
                s.lost.join("; "),
                self.min_workers.max(1)
            ));
        }
        if s.reforms_since_commit > 3 {
            return Err(format!(
                "the world was re-formed {} times without a committed step (last: {}); the \
                 workers cannot reach each other",
                s.reforms_since_commit - 1,
                s.lost.join("; ")
            ));
        }
        if !alive
            .iter()
            .all(|&r| s.members[r].as_ref().unwrap().rejoined)
        {
            return Ok(());
        }
        if s.grow.as_ref().is_some_and(|g| g.weights.is_none()) {
            return Ok(()); // the watchdog is reading the checkpoint the replacements start from
        }
        let grow = s.grow.take();
        let old: Vec<(u32, Member)> = alive
            .iter()
            .map(|&r| (r as u32, s.members[r].take().unwrap()))
            .collect();
        let mut members: Vec<Member> = old.iter().map(|(_, m)| m.clone()).collect();
        let owned: std::collections::HashSet<u32> =
            members.iter().flat_map(|m| m.data_ranks.clone()).collect();
        for orphan in (0..self.world as u32).filter(|d| !owned.contains(d)) {
            let least = (0..members.len())
                .min_by_key(|&i| (members[i].data_ranks.len(), i))
                .expect("a survivor");
            members[least].data_ranks.push(orphan);
        }
        for m in &mut members {
            m.data_ranks.sort_unstable();
        }
        // Replacements take data ranks back from the busiest workers (ties: the later rank,
        // its highest data rank), while that leaves the busiest with more than them.
        let mut admitted: Vec<u64> = Vec::new();
        let mut joined: Vec<String> = Vec::new();
        let mut start = None;
        match grow.map(|g| (g.step, g.weights)) {
            Some((step, Some(Ok(weights)))) if step == s.committed => {
                let room = self.world.saturating_sub(members.len());
                let take = room.min(s.joiners.len());
                for (id, mut m) in s.joiners.drain(..take).collect::<Vec<_>>() {
                    loop {
                        let busiest = (0..members.len())
                            .max_by_key(|&i| (members[i].data_ranks.len(), i))
                            .expect("a survivor");
                        if members[busiest].data_ranks.len() <= m.data_ranks.len() + 1 {
                            break;
                        }
                        let d = members[busiest].data_ranks.pop().expect("data ranks");
                        m.data_ranks.insert(0, d);
                    }
                    m.data_ranks.sort_unstable();
                    joined.push(format!("{} at {}", m.hostname, m.address));
                    admitted.push(id);
                    members.push(m);
                }
                start = Some(weights);
            }
            Some((step, weights)) => {
                let why = match weights {
                    Some(Err(e)) => e,
                    _ => format!("step {} was committed since", s.committed),
                };
                tracing::warn!(
                    step,
                    error = %why,
                    "the replacement workers cannot start from this checkpoint; they wait for \
                     the next checkpoint step"
                );
            }
            None => {}
        }
        for m in &mut members {
            m.last_heartbeat = Instant::now();
        }
        let peers: Vec<String> = members.iter().map(|m| m.address.clone()).collect();
        for (new_rank, (old_rank, _)) in old.iter().enumerate() {
            let mut reply = self.join_reply(new_rank, members.len(), s.generation, &peers);
            reply.data_ranks = members[new_rank].data_ranks.clone();
            reply.resume_step = s.committed;
            reply.weights_bytes = 0;
            reply.optimizer_bytes = 0;
            s.rejoined.insert((from, *old_rank), reply);
            s.successors.insert((from, *old_rank), new_rank as u32);
        }
        if let Some((weights, optimizer_len)) = start {
            for (k, id) in admitted.iter().enumerate() {
                let new_rank = old.len() + k;
                let mut reply = self.join_reply(new_rank, members.len(), s.generation, &peers);
                reply.data_ranks = members[new_rank].data_ranks.clone();
                reply.resume_step = s.committed;
                reply.weights_bytes = (weights.len() - optimizer_len) as u64;
                reply.optimizer_bytes = optimizer_len as u64;
                s.admitted.insert(*id, reply);
            }
            s.joiner_weights = Some((s.generation, weights, optimizer_len));
        }
        let record = ReformRecord {
            generation: s.generation,
            committed_step: s.committed,
            lost: std::mem::take(&mut s.lost),
            joined,
            workers: members.len(),
            data_ranks: members.iter().map(|m| m.data_ranks.clone()).collect(),
        };
        tracing::warn!(
            generation = record.generation,
            committed = record.committed_step,
            workers = record.workers,
            data_ranks = ?record.data_ranks,
            lost = %record.lost.join("; "),
            joined = %record.joined.join("; "),
            "world re-formed; the run goes on from the next step"
        );
        s.reforms.push(record);
        s.pending = (0..members.len()).map(|_| None).collect();
        s.members = members.into_iter().map(Some).collect();
        s.reforming = None;
        s.complete = true;
        metrics::coordinator()
            .workers_joined
            .set(s.members.len() as f64);
        Ok(())
    }

    /// What a worker of rank `rank` in a world of `size` receives from Join.
    fn join_reply(&self, rank: usize, size: usize, generation: u64, peers: &[String]) -> JoinReply {
        JoinReply {
            rank: rank as u32,
            world_size: size as u32,
            generation,
            config_toml: self.config_toml.clone(),
            config_digest: self.digest.clone(),
            peers: peers.to_vec(),
            weights_bytes: (self.weights.len() - self.optimizer_len) as u64,
            optimizer_bytes: self.optimizer_len as u64,
            resume_step: self.resume_step,
            dataset_snippets: self.snippets as u64,
            total_steps: self.total_steps,
            steps_per_epoch: self.per_epoch,
            data_ranks: vec![rank as u32],
            data_world: self.world as u32,
            ring_stripes: self.ring_stripes as u32,
        }
    }

    fn batches_of(&self, s: &mut State, epoch: u32, rank: u32) -> Vec<Vec<usize>> {
        let c = &self.config;
        s.batches
            .entry((epoch, rank))
            .or_insert_with(|| {
                epoch_batches(
                    self.snippets,
                    c.run.seed,
                    epoch as u64,
                    rank as usize,
                    self.world,
                    c.optim.batch_size,
                )
            })
            .clone()
    }

    fn epoch_of(&self, step: u64) -> u32 {
        ((step - 1) / self.per_epoch) as u32
    }

    /// Rank 0 checkpoints after this step: every `run.checkpoint_every`, at each epoch's end
    /// and at the last step.
    fn checkpoint_due(&self, step: u64) -> bool {
        let every = self.config.run.checkpoint_every;
        (every > 0 && step.is_multiple_of(every))
            || step.is_multiple_of(self.per_epoch)
            || step == self.total_steps
    }

    /// Writes the ledger and step records so far to the store (`ledger.json`). Called with the
    /// state locked, before the commit of a checkpoint step is answered, so a checkpoint is
    /// never in the store without a ledger that reaches it. A failure is logged: the run goes
    /// on, and a coordinator resumed from that checkpoint reports a ledger from there.
    fn persist_ledger(&self, s: &State) {
        if s.ledger_since > 0 {
            return; // the steps before it are gone: the file could not continue the run.
        }
        let bytes = ledger::to_json(self.world, self.per_epoch, &s.ledger, &s.steps);
        match self.sink.put_run_file(LEDGER_FILE, bytes) {
            Ok(at) => tracing::debug!(step = s.committed, %at, "ledger written"),
            Err(e) => {
                metrics::coordinator().error("ledger_write");
                tracing::error!(step = s.committed, error = %e, "the ledger could not be written; \
                    a coordinator resumed from this step's checkpoint will report the run from there");
            }
        }
    }

    /// A rank's health: its label, whether it counts as up, and its heartbeat's age.
    fn health(&self, s: &State, m: Option<&Member>) -> (&'static str, bool, Option<f64>) {
        let Some(m) = m else {
            return ("waiting", false, None);
        };
        let age = m.last_heartbeat.elapsed();
        let label = if s.finished {
            "finished"
        } else if !s.complete {
            "joined"
        } else if age > self.heartbeat_timeout {
            "lost"
        } else if age > self.heartbeat_timeout / 2 {
            "late"
        } else {
            "healthy"
        };
        (label, label != "lost", Some(age.as_secs_f64()))
    }

    /// Sets the gauges that depend on the time of asking (health, heartbeat ages) and
    /// returns what the status page shows, both from one look at the state.
    pub(crate) fn snapshot(&self) -> StatusSnapshot {
        let s = self.state.lock().unwrap();
        let m = metrics::coordinator();
        let mut workers = Vec::with_capacity(self.world);
        for (rank, member) in s.members.iter().enumerate() {
            let (health, up, age) = self.health(&s, member.as_ref());
            m.rank(&m.worker_up, rank).set(if up { 1.0 } else { 0.0 });
            if let Some(a) = age {
                m.rank(&m.worker_heartbeat_age, rank).set(a);
            }
            let mut row = WorkerRow {
                rank,
                health: health.into(),
                up,
                heartbeat_age_seconds: age,
                images_per_second: f64::NAN,
                data_wait_seconds: f64::NAN,
                allreduce_seconds: f64::NAN,
                ..Default::default()
            };
            if let Some(mb) = member {
                row.host = mb.hostname.clone();
                row.address = mb.address.clone();
                row.backend = mb.backend.clone();
                row.last_step = mb.last_step;
                row.images_per_second = mb.images_per_second;
                row.data_wait_seconds = mb.data_wait_seconds;
                row.allreduce_seconds = mb.allreduce_seconds;
            }
            workers.push(row);
        }
        let joined = s.members.iter().filter(|m| m.is_some()).count();
        let last = s.steps.last();
        let state = if s.failure.is_some() {
            "failed"
        } else if s.finished {
            "finished"
        } else if s.complete {
            "training"
        } else {
            "waiting"
        };
        StatusSnapshot {
            run: self.run.clone(),
            store: self.store_url.clone(),
            state: state.into(),
            failure: s.failure.clone(),
            workers_expected: self.world,
            workers_joined: joined,
            committed_step: s.committed,
            total_steps: self.total_steps,
            resumed_from: self.resume_step,
            epoch: last.map(|r| r.epoch).unwrap_or_default(),
            elapsed_seconds: self.started.elapsed().as_secs_f64(),
            images_per_second: last.map(|r| r.images_per_second).unwrap_or(f64::NAN),
            loss: last.map(|r| r.loss).unwrap_or(f64::NAN),
            photometric: last.map(|r| r.photometric).unwrap_or(f64::NAN),
            smoothness: last.map(|r| r.smoothness).unwrap_or(f64::NAN),
            allreduce_seconds: last.map(|r| r.allreduce_seconds).unwrap_or(f64::NAN),
            data_wait_seconds: if last.is_some() {
                workers
                    .iter()
                    .map(|w| w.data_wait_seconds)
                    .fold(0.0, f64::max)
            } else {
                f64::NAN
            },
            curve: s
                .steps
                .iter()
                .map(|r| CurvePoint {
                    step: r.step,
                    loss: r.loss,
                    photometric: r.photometric,
                    smoothness: r.smoothness,
                    images_per_second: r.images_per_second,
                })
                .collect(),
            workers,
            eval: None,
            eval_error: None,
        }
    }
}

/// The answer to a call of an earlier coordinator's generation: UNAVAILABLE, which a worker
/// takes as its coordinator gone (it joins this one's run afresh), not as being fenced.
fn restarted(s: &State, generation: u64) -> Status {
    Status::unavailable(format!(
        "this coordinator was restarted: generation {generation} belongs to an earlier one \
         (this one's generations start at {}); join its run again",
        s.first_generation
    ))
}

/// The answer to a call of another generation than the current: a survivor of a re-form
/// under way is told to rejoin; anyone else was fenced out (declared lost) or is confused.
fn superseded(s: &State, generation: u64, rank: u32) -> Status {
    if generation < s.first_generation {
        return restarted(s, generation);
    }
    if s.reforming == Some(generation) && s.members.get(rank as usize).is_some_and(Option::is_some)
    {
        return crate::error::reformed_status(s.generation);
    }
    if generation < s.generation {
        return Status::failed_precondition(format!(
            "generation {generation} was superseded by generation {}: rank {rank} of generation \
             {generation} was declared lost and is fenced out of the run",
            s.generation
        ));
    }
    Status::failed_precondition(format!(
        "generation {generation} is not the run's generation {}{}",
        s.generation,
        if s.complete {
            ""
        } else {
            " (the world is not formed yet)"
        }
    ))
}

struct Service(Arc<Shared>);

/// Frees a rank whose Join was cancelled before the world was complete.
struct FreeRankOnDrop {
    shared: Arc<Shared>,
    rank: usize,
}

impl Drop for FreeRankOnDrop {
    fn drop(&mut self) {
        let mut s = self.shared.state.lock().unwrap();
        if !s.complete {
            if let Some(m) = s.members[self.rank].take() {
                tracing::warn!(rank = self.rank, host = %m.hostname, "worker left before the world was complete; its rank is free again");
            }
        }
    }
}

/// Takes a replacement whose Join was cancelled out of the queue.
struct LeaveQueueOnDrop {
    shared: Arc<Shared>,
    id: u64,
}

impl Drop for LeaveQueueOnDrop {
    fn drop(&mut self) {
        let mut s = self.shared.state.lock().unwrap();
        s.joiners.retain(|(id, _)| *id != self.id);
        s.admitted.remove(&self.id);
    }
}

/// The stream of `InitialWeights`.
type WeightsStream = tokio_stream::Iter<std::vec::IntoIter<std::result::Result<Chunk, Status>>>;

impl Service {
    async fn join_inner(
        &self,
        request: Request<JoinRequest>,
    ) -> std::result::Result<Response<JoinReply>, Status> {
        let sh = &self.0;
        let r = request.into_inner();
        if r.protocol_version != PROTOCOL_VERSION {
            return Err(Status::invalid_argument(format!(
                "worker speaks protocol version {}, this coordinator {PROTOCOL_VERSION}",
                r.protocol_version
            )));
        }
        if r.code_version != CODE_VERSION {
            return Err(Status::invalid_argument(format!(
                "worker runs scipad {}, this coordinator {CODE_VERSION}: run the same build everywhere",
                r.code_version
            )));
        }
        if !r.config_digest.is_empty() && r.config_digest != sh.digest {
            return Err(Status::invalid_argument(format!(
                "worker {} was given a configuration (digest {}) that differs from the run's (digest {}); \
                 start workers without --config, they receive the coordinator's",
                r.hostname, r.config_digest, sh.digest
            )));
        }
        if r.rejoin_generation > 0 {
            return self.rejoin(r).await;
        }
        let under_way = {
            let s = sh.state.lock().unwrap();
            s.complete || s.reforming.is_some() || s.generation > sh.first_generation
        };
        if under_way {
            return self.join_running(r).await;
        }
        let rank = {
            let mut s = sh.state.lock().unwrap();
            let rank = if r.requested_rank >= 0 {
                let want = r.requested_rank as usize;
                if want >= sh.world {
                    return Err(Status::invalid_argument(format!(
                        "requested rank {want} is outside the world of {} (--workers)",
                        sh.world
                    )));
                }
                if let Some(m) = &s.members[want] {
                    return Err(Status::already_exists(format!(
                        "rank {want} is already taken by {} at {}",
                        m.hostname, m.address
                    )));
                }
                want
            } else {
                s.members
                    .iter()
                    .position(Option::is_none)
                    .expect("a free rank")
            };
            tracing::info!(rank, host = %r.hostname, address = %r.collective_address, backend = %r.backend, "worker joined");
            s.members[rank] = Some(Member::joining(&r, vec![rank as u32], false));
            metrics::coordinator()
                .workers_joined
                .set(s.members.iter().filter(|m| m.is_some()).count() as f64);
            if s.members.iter().all(Option::is_some) {
                s.complete = true;
                // Silence counts from here: workers start their heartbeats when Join returns.
                for m in s.members.iter_mut().flatten() {
                    m.last_heartbeat = Instant::now();
                }
            }
            rank
        };
        sh.changed.notify_waiters();
        // A worker that goes away while waiting (its Join is cancelled) frees its rank.
        let guard = FreeRankOnDrop {
            shared: sh.clone(),
            rank,
        };
        let peers = sh
            .wait_for(None, |s| {
                s.complete.then(|| {
                    s.members
                        .iter()
                        .map(|m| m.as_ref().map(|m| m.address.clone()).unwrap_or_default())
                        .collect::<Vec<_>>()
                })
            })
            .await?;
        std::mem::forget(guard);
        if rank == 0 {
            tracing::info!(
                world = sh.world,
                generation = sh.first_generation,
                "rendezvous complete"
            );
        }
        Ok(Response::new(sh.join_reply(
            rank,
            sh.world,
            sh.first_generation,
            &peers,
        )))
    }

    /// A worker joining a run under way: a replacement while the world is smaller than the
    /// run's data ranks (workers were lost), admitted at the next checkpoint step, when it
    /// loads that checkpoint and takes data ranks back from the busiest workers (rule 4 of
    /// docs/FAULT_TOLERANCE.md). While the world is whole it waits as a standby until a loss
    /// leaves room (a restarted pod often asks before its predecessor's loss is declared);
    /// at most as many standbys as the run has data ranks. A requested rank is not kept:
    /// ranks are renumbered at every re-form.
    async fn join_running(
        &self,
        r: JoinRequest,
    ) -> std::result::Result<Response<JoinReply>, Status> {
        let sh = &self.0;
        let id = {
            let mut s = sh.state.lock().unwrap();
            if let Some(f) = &s.failure {
                return Err(Status::aborted(f.clone()));
            }
            if s.finished {
                return Err(Status::failed_precondition("the run has finished"));
            }
            let alive = s.members.iter().filter(|m| m.is_some()).count();
            if s.joiners.len() >= sh.world {
                return Err(Status::resource_exhausted(format!(
                    "{} workers already wait to join this run of {}; it takes no more",
                    s.joiners.len(),
                    sh.world
                )));
            }
            let id = s.next_joiner;
            s.next_joiner += 1;
            let waits_for = if alive + s.joiners.len() < sh.world {
                "a replacement worker waits to join at the next checkpoint step"
            } else {
                "the world is whole: a standby worker waits for a loss, then the next checkpoint step"
            };
            tracing::info!(
                host = %r.hostname,
                address = %r.collective_address,
                backend = %r.backend,
                workers = alive,
                "{waits_for}"
            );
            s.joiners.push((id, Member::joining(&r, Vec::new(), true)));
            id
        };
        // A replacement that goes away while waiting (its Join is cancelled) leaves the queue.
        let guard = LeaveQueueOnDrop {
            shared: sh.clone(),
            id,
        };
        let reply = sh
            .wait_for(None, |s| {
                if let Some(reply) = s.admitted.remove(&id) {
                    return Some(Ok(reply));
                }
                s.finished.then(|| {
                    Err(Status::failed_precondition(
                        "the run finished before a checkpoint step let this worker join",
                    ))
                })
            })
            .await??;
        std::mem::forget(guard);
        tracing::info!(rank = reply.rank, generation = reply.generation, data_ranks = ?reply.data_ranks, from_step = reply.resume_step + 1, "replacement worker joined");
        Ok(Response::new(reply))
    }

    /// A survivor of generation `rejoin_generation` asks for its place in the next one. The
    /// first such call (a failed all-reduce seen before the coordinator noticed the loss)
    /// starts the re-form; the reply comes once every survivor has rejoined.
    async fn rejoin(&self, r: JoinRequest) -> std::result::Result<Response<JoinReply>, Status> {
        let sh = &self.0;
        let (from, rank) = (r.rejoin_generation, r.rejoin_rank);
        {
            let mut s = sh.state.lock().unwrap();
            if let Some(f) = &s.failure {
                return Err(Status::aborted(f.clone()));
            }
            if s.finished {
                return Err(Status::failed_precondition("the run has finished"));
            }
            let member = s.members.get(rank as usize).is_some_and(Option::is_some);
            if from == s.generation && s.complete && member {
                sh.start_reform(
                    &mut s,
                    format!("rank {rank} of generation {from} reported a failed all-reduce"),
                );
            }
            if s.reforming != Some(from)
                || !s.members.get(rank as usize).is_some_and(Option::is_some)
            {
                return Err(superseded(&s, from, rank));
            }
            let m = s.members[rank as usize].as_mut().unwrap();
            m.rejoined = true;
            m.last_heartbeat = Instant::now();
            if !r.collective_address.is_empty() {
                m.address = r.collective_address.clone();
            }
            tracing::info!(rank, generation = from, host = %r.hostname, "survivor rejoined");
            if let Err(message) = sh.try_complete_reform(&mut s) {
                drop(s);
                sh.fail("worker_lost", message.clone());
                return Err(Status::aborted(message));
            }
        }
        sh.changed.notify_waiters();
        let reply = sh
            .wait_for(None, |s| s.rejoined.remove(&(from, rank)))
            .await?;
        Ok(Response::new(reply))
    }

    async fn initial_weights_inner(
        &self,
        request: Request<WeightsRequest>,
    ) -> std::result::Result<Response<WeightsStream>, Status> {
        let r = request.into_inner();
        self.0.check_member(r.generation, r.rank)?;
        // Replacements start from the checkpoint their generation grew at; everyone else
        // from the run's initial (or resumed) weights.
        let w = match &self.0.state.lock().unwrap().joiner_weights {
            Some((generation, weights, _)) if *generation == r.generation => weights.clone(),
            _ => self.0.weights.clone(),
        };
        let chunks: Vec<_> = (0..w.len())
            .step_by(4 << 20)
            .map(|lo| {
                Ok(Chunk {
                    data: w.slice(lo..(lo + (4 << 20)).min(w.len())),
                })
            })
            .collect();
        Ok(Response::new(tokio_stream::iter(chunks)))
    }

    async fn lease_inner(
        &self,
        request: Request<LeaseRequest>,
    ) -> std::result::Result<Response<LeaseReply>, Status> {
        let sh = &self.0;
        let r = request.into_inner();
        sh.check_member(r.generation, r.rank)?;
        if r.step == 0 {
            return Err(Status::invalid_argument(format!(
                "rank {}: lease for step 0, but steps count from 1",
                r.rank
            )));
        }
        if r.step > sh.total_steps {
            return Ok(Response::new(LeaseReply {
                step: r.step,
                done: true,
                ..Default::default()
            }));
        }
        let epoch = sh.epoch_of(r.step);
        let index = ((r.step - 1) % sh.per_epoch) as usize;
        let mut s = sh.state.lock().unwrap();
        // The world may have been re-formed since the check above.
        if s.generation != r.generation || !s.complete {
            return Err(superseded(&s, r.generation, r.rank));
        }
        let data_rank = r.data_rank.unwrap_or(r.rank);
        let owns = s.members[r.rank as usize]
            .as_ref()
            .is_some_and(|m| m.data_ranks.contains(&data_rank));
        if !owns {
            return Err(Status::invalid_argument(format!(
                "rank {} asks for the lease of data rank {data_rank}, which is not one of its \
                 data ranks {:?}",
                r.rank,
                s.members[r.rank as usize]
                    .as_ref()
                    .map(|m| m.data_ranks.clone())
                    .unwrap_or_default()
            )));
        }
        if r.step <= s.committed {
            return Err(Status::failed_precondition(format!(
                "rank {}: lease for step {}, which is already committed (last committed {})",
                r.rank, r.step, s.committed
            )));
        }
        let batches = sh.batches_of(&mut s, epoch, data_rank);
        let snippets: Vec<u64> = batches[index].iter().map(|&i| i as u64).collect();
        s.leases.insert((r.step, data_rank), snippets.clone());
        let c = &sh.config;
        let checkpoint = sh.checkpoint_due(r.step);
        Ok(Response::new(LeaseReply {
            step: r.step,
            epoch,
            snippets,
            learning_rate: learning_rate_at(c, epoch),
            done: false,
            checkpoint,
        }))
    }

    async fn commit_inner(
        &self,
        request: Request<CommitRequest>,
    ) -> std::result::Result<Response<CommitReply>, Status> {
        let sh = self.0.clone();
        let r = request.into_inner();
        sh.check_member(r.generation, r.rank)?;
        let (step, generation, rank) = (r.step, r.generation, r.rank);
        {
            let mut s = sh.state.lock().unwrap();
            if s.generation != generation || !s.complete {
                return Err(superseded(&s, generation, rank));
            }
            if step != s.committed + 1 {
                return Err(Status::failed_precondition(format!(
                    "rank {} commits step {step}, but the next step is {}",
                    r.rank,
                    s.committed + 1
                )));
            }
            let data_ranks = s.members[r.rank as usize]
                .as_ref()
                .map(|m| m.data_ranks.clone())
                .unwrap_or_default();
            if let Some(d) = data_ranks
                .iter()
                .find(|&&d| !s.leases.contains_key(&(step, d)))
            {
                return Err(Status::failed_precondition(format!(
                    "rank {} commits step {step} without the lease of its data rank {d}",
                    r.rank
                )));
            }
            let rank = r.rank as usize;
            s.pending[rank] = Some(r);
            if s.pending.iter().all(Option::is_some) {
                let commits: Vec<CommitRequest> =
                    s.pending.iter_mut().map(|c| c.take().unwrap()).collect();
                if let Err(message) = complete_step(&sh, &mut s, step, &commits) {
                    drop(s);
                    sh.fail("divergence", message);
                    return Err(Status::aborted(
                        "parameter checksums differ between replicas",
                    ));
                }
            }
        }
        sh.changed.notify_waiters();
        let total = sh.total_steps;
        sh.wait_for(Some((generation, rank)), |s| {
            (s.committed >= step).then_some(())
        })
        .await?;
        Ok(Response::new(CommitReply {
            committed_step: step,
            stop: step >= total,
        }))
    }

    async fn heartbeat_inner(
        &self,
        request: Request<HeartbeatRequest>,
    ) -> std::result::Result<Response<HeartbeatReply>, Status> {
        let sh = &self.0;
        let r = request.into_inner();
        let mut s = sh.state.lock().unwrap();
        if r.generation < s.first_generation {
            return Err(restarted(&s, r.generation));
        }
        // The current generation's workers, and the survivors of a re-form under way (still
        // by their old ranks) keep their places with heartbeats.
        let current = r.generation == s.generation && s.complete;
        let reforming = s.reforming == Some(r.generation);
        let rank = match s.successors.get(&(r.generation, r.rank)) {
            Some(&new) if !current && !reforming => new,
            _ => r.rank,
        };
        let successor = rank != r.rank || s.successors.contains_key(&(r.generation, r.rank));
        let member = s
            .members
            .get_mut(rank as usize)
            .and_then(Option::as_mut)
            .filter(|_| current || reforming || successor);
        let Some(m) = member else {
            return Err(Status::failed_precondition(format!(
                "heartbeat from generation {} rank {}: not a worker of the run's generation {} \
                 (a worker declared lost is fenced out)",
                r.generation, r.rank, s.generation
            )));
        };
        m.last_heartbeat = Instant::now();
        Ok(Response::new(HeartbeatReply {
            running: !s.finished && s.failure.is_none(),
            error: s.failure.clone().unwrap_or_default(),
            generation: s.generation,
        }))
    }

    async fn abort_inner(
        &self,
        request: Request<AbortRequest>,
    ) -> std::result::Result<Response<AbortReply>, Status> {
        let r = request.into_inner();
        let host = {
            let s = self.0.state.lock().unwrap();
            // A fenced-out worker (declared lost, then back) must not end the run it left.
            if r.generation != s.generation {
                return Err(superseded(&s, r.generation, r.rank));
            }
            s.members
                .get(r.rank as usize)
                .and_then(|m| m.as_ref())
                .map(|m| m.hostname.clone())
                .unwrap_or_default()
        };
        self.0.fail(
            "worker_failed",
            format!("worker rank {} ({host}) failed: {}", r.rank, r.message),
        );
        Ok(Response::new(AbortReply {}))
    }
}

/// Runs one handler inside an `rpc` span and records its status code and time.
async fn observed<T>(
    method: &'static str,
    span: tracing::Span,
    handler: impl std::future::Future<Output = std::result::Result<Response<T>, Status>>,
) -> std::result::Result<Response<T>, Status> {
    let started = Instant::now();
    let result = handler.instrument(span.clone()).await;
    let code = match &result {
        Ok(_) => tonic::Code::Ok,
        Err(status) => status.code(),
    };
    if code != tonic::Code::Ok {
        span.in_scope(|| tracing::debug!(?code, "rpc failed"));
    }
    metrics::coordinator().rpc(
        method,
        &format!("{code:?}"),
        started.elapsed().as_secs_f64(),
    );
    result
}

#[tonic::async_trait]
impl Coordinator for Service {
    async fn join(
        &self,
        request: Request<JoinRequest>,
    ) -> std::result::Result<Response<JoinReply>, Status> {
        let r = request.get_ref();
        let span = tracing::info_span!("rpc", method = "Join", host = %r.hostname, requested_rank = r.requested_rank);
        observed("Join", span, self.join_inner(request)).await
    }

    type InitialWeightsStream = WeightsStream;

    async fn initial_weights(
        &self,
        request: Request<WeightsRequest>,
    ) -> std::result::Result<Response<Self::InitialWeightsStream>, Status> {
        let span = tracing::info_span!(
            "rpc",
            method = "InitialWeights",
            rank = request.get_ref().rank
        );
        observed("InitialWeights", span, self.initial_weights_inner(request)).await
    }

    async fn lease(
        &self,
        request: Request<LeaseRequest>,
    ) -> std::result::Result<Response<LeaseReply>, Status> {
        let r = request.get_ref();
        let span = tracing::info_span!("rpc", method = "Lease", rank = r.rank, step = r.step);
        observed("Lease", span, self.lease_inner(request)).await
    }

    async fn commit(
        &self,
        request: Request<CommitRequest>,
    ) -> std::result::Result<Response<CommitReply>, Status> {
        let r = request.get_ref();
        let span = tracing::info_span!("rpc", method = "Commit", rank = r.rank, step = r.step);
        observed("Commit", span, self.commit_inner(request)).await
    }

    async fn heartbeat(
        &self,
        request: Request<HeartbeatRequest>,
    ) -> std::result::Result<Response<HeartbeatReply>, Status> {
        let span = tracing::debug_span!("rpc", method = "Heartbeat", rank = request.get_ref().rank);
        observed("Heartbeat", span, self.heartbeat_inner(request)).await
    }

    async fn abort(
        &self,
        request: Request<AbortRequest>,
    ) -> std::result::Result<Response<AbortReply>, Status> {
        let span = tracing::info_span!("rpc", method = "Abort", rank = request.get_ref().rank);
        observed("Abort", span, self.abort_inner(request)).await
    }
}

/// Every rank has applied `step`: check the checksums, record the ledger and progress.
fn complete_step(
    sh: &Shared,
    s: &mut State,
    step: u64,
    commits: &[CommitRequest],
) -> std::result::Result<(), String> {
    let sums: Vec<&Option<String>> = commits.iter().map(|c| &c.parameter_checksum).collect();
    if sums.iter().any(|c| c.is_some()) && sums.windows(2).any(|w| w[0] != w[1]) {
        let listed: Vec<String> = commits
            .iter()
            .map(|c| {
                format!(
                    "rank {}: {}",
                    c.rank,
                    c.parameter_checksum.as_deref().unwrap_or("none")
                )
            })
            .collect();
        return Err(format!(
            "parameter checksums differ after step {step} ({}): the replicas diverged",
            listed.join(", ")
        ));
    }
    // Every member of this generation applied a step, so its replacements have loaded the
    // checkpoint they started from: drop it (it is the whole model and optimiser state).
    if s.joiner_weights
        .as_ref()
        .is_some_and(|(generation, _, _)| *generation == s.generation)
    {
        s.joiner_weights = None;
    }
    let epoch = sh.epoch_of(step);
    let snippets: Vec<u64> = (0..sh.world as u32)
        .flat_map(|d| s.leases.remove(&(step, d)).unwrap_or_default())
        .collect();
    s.ledger.push(LedgerStep {
        step,
        epoch,
        snippets,
    });
    s.reforms_since_commit = 0;
    // Each worker reports the mean over its data ranks: weigh it by their number, so the
    // means are over data ranks whether or not the world was re-formed.
    let weight: Vec<f64> = commits
        .iter()
        .map(|c| {
            s.members
                .get(c.rank as usize)
                .and_then(Option::as_ref)
                .map_or(1, |m| m.data_ranks.len()) as f64
        })
        .collect();
    let n: f64 = weight.iter().sum();
    let mean = |f: &dyn Fn(&StepMetrics) -> f64| {
        commits
            .iter()
            .zip(&weight)
            .map(|(c, w)| w * c.metrics.as_ref().map(f).unwrap_or(f64::NAN))
            .sum::<f64>()
            / n
    };
    let record = StepRecord {
        step,
        epoch,
        loss: mean(&|m| m.loss),
        photometric: mean(&|m| m.photometric),
        smoothness: mean(&|m| m.smoothness),
        images_per_second: commits.iter().map(|c| c.images_per_second).sum(),
        allreduce_seconds: commits
            .iter()
            .map(|c| c.allreduce_seconds)
            .fold(0.0, f64::max),
    };
    let every = sh.config.run.log_every.max(1);
    if step.is_multiple_of(every) || step == 1 || step == sh.total_steps {
        let per_worker: Vec<String> = commits
            .iter()
            .map(|c| format!("{:.2}", c.images_per_second))
            .collect();
        tracing::info!(
            step,
            total = sh.total_steps,
            epoch,
            loss = record.loss,
            photometric = record.photometric,
            smoothness = record.smoothness,
            images_per_second = record.images_per_second,
            per_worker = %per_worker.join(" "),
            allreduce_s = record.allreduce_seconds,
            "step committed"
        );
    }
    for c in commits {
        if let Some(m) = s.members.get_mut(c.rank as usize).and_then(Option::as_mut) {
            m.last_step = step;
            m.images_per_second = c.images_per_second;
            m.data_wait_seconds = c.data_wait_seconds;
            m.allreduce_seconds = c.allreduce_seconds;
        }
    }
    let slowest = |f: fn(&CommitRequest) -> f64| commits.iter().map(f).fold(0.0, f64::max);
    let m = metrics::coordinator();
    m.steps_committed.inc();
    m.committed_step.set(step as f64);
    m.epoch.set(epoch as f64);
    m.images
        .inc_by((sh.world * sh.config.optim.batch_size) as u64);
    m.images_per_second.set(record.images_per_second);
    m.set_loss(record.loss, record.photometric, record.smoothness);
    m.allreduce_seconds.observe(record.allreduce_seconds);
    m.allreduce_last.set(record.allreduce_seconds);
    let wait = slowest(|c| c.data_wait_seconds);
    m.data_wait_seconds.observe(wait);
    m.data_wait_last.set(wait);
    m.step_seconds.observe(slowest(|c| c.step_seconds));
    for c in commits {
        let rank = c.rank as usize;
        m.rank(&m.worker_images_per_second, rank)
            .set(c.images_per_second);
        m.rank(&m.worker_last_step, rank).set(step as f64);
    }
    s.steps.push(record);
    s.committed = step;
    if sh.checkpoint_due(step) {
        sh.persist_ledger(s);
        sh.maybe_grow(s, step);
    }
    if step >= sh.total_steps {
        s.finished = true;
        m.run_finished.set(1.0);
    }
    Ok(())
}

/// The digest workers compare their own configuration file against.
fn weights_of(config: &TrainConfig) -> Result<Bytes> {
    let device = Device::flex();
    device.seed(config.run.seed);
    let (model, loaded) = build_model(&config.model, &device)?;
    for line in loaded {
        tracing::info!(%line, "pretrained weights");
    }
    let bytes = model
        .into_record()
        .into_bytes()
        .map_err(|e| DistError::Io(format!("cannot serialise the initial weights: {e:?}")))?;
    Ok(Bytes::from(bytes.to_vec()))
}

/// Runs the coordinator until the run is committed to its last step (or fails).
///
/// # Errors
/// The dataset or model cannot be prepared, the address cannot be bound, a worker is lost
/// or reports an error, replicas diverge.
pub async fn run_coordinator(options: CoordinatorOptions) -> Result<RunReport> {
    let config = options.config.clone();
    config.validate()?;
    // Bound first: the preparation below (the dataset index, the initial or resumed weights)
    // takes a while, and an address chosen free by the launcher must not be taken meanwhile.
    // Workers that connect early wait in the backlog.
    options.security.check_listen(options.listen, "--listen")?;
    let mut grpc = options.security.server_builder()?;
    let listener = tokio::net::TcpListener::bind(options.listen)
        .await
        .map_err(|e| DistError::Listen {
            address: options.listen.to_string(),
            message: e.to_string(),
        })?;
    let http_access = options.security.http_access();
    let http = match options.metrics {
        Some(a) => {
            http_access
                .check_bind(a)
                .map_err(|e| DistError::Security(e.to_string()))?;
            Some(
                scipad_telemetry::http::bind(a)
                    .await
                    .map_err(|e| DistError::Listen {
                        address: a.to_string(),
                        message: e.to_string(),
                    })?,
            )
        }
        None => None,
    };
    let m = metrics::coordinator();
    m.workers_expected.set(options.workers as f64);
    m.workers_joined.set(0.0);
    let loader = open_training_data(&config)?;
    let snippets = loader.len();
    drop(loader);
    let world = options.workers;
    if world == 0 {
        return Err(DistError::Environment(
            "--workers must be at least 1".into(),
        ));
    }
    let stripes = options.ring_stripes;
    crate::ring::check_stripes(stripes)
        .map_err(|e| DistError::Environment(format!("--ring-stripes {stripes}: {e}")))?;
    let batch = config.optim.batch_size;
    let per_epoch = steps_per_epoch(snippets, world, batch);
    if per_epoch == 0 {
        return Err(DistError::Train(scipad_train::error::TrainError::ConfigValue {
            key: "optim.batch_size".into(),
            message: format!("{world} workers × batch {batch} is more than the {snippets} snippets of the dataset"),
        }));
    }
    let planned = per_epoch * config.optim.epochs as u64;
    let total_steps = if config.run.max_steps > 0 {
        config.run.max_steps.min(planned)
    } else {
        planned
    };
    // The run's store: the checkpoint to resume from, and where the report goes.
    let sink = CheckpointSink::open(&config, world as u32)?;
    let resume = find_resume(sink.store(), &config)?;
    let (weights, optimizer_len, resume_step) = match resume {
        None => (weights_of(&config)?, 0, 0),
        Some(r) => {
            if r.manifest.world_size as usize != world {
                return Err(DistError::Train(scipad_train::TrainError::Resume(format!(
                    "{} was trained by {} worker(s); resume it with --workers {} (the data order \
                     depends on the world size)",
                    r.location, r.manifest.world_size, r.manifest.world_size
                ))));
            }
            let s = &r.state;
            if s.batches_done >= per_epoch || s.epoch as u64 * per_epoch + s.batches_done != s.step
            {
                return Err(DistError::Train(scipad_train::TrainError::Resume(format!(
                    "{}: its data cursor (epoch {}, {} steps done, step {}) does not fit {} steps \
                     per epoch: the dataset, the world size or optim.batch_size changed",
                    r.location, s.epoch, s.batches_done, s.step, per_epoch
                ))));
            }
            if s.step >= total_steps {
                return Err(DistError::Train(scipad_train::TrainError::Resume(format!(
                    "{} is at step {} of {total_steps}: the run is complete (raise --max-steps \
                     or optim.epochs to train on)",
                    r.location, s.step
                ))));
            }
            let mut all = Vec::with_capacity(r.model.len() + r.optimizer.len());
            all.extend_from_slice(&r.model);
            all.extend_from_slice(&r.optimizer);
            (Bytes::from(all), r.optimizer.len(), s.step)
        }
    };
    let (ledger, steps, ledger_since) = earlier_ledger(&sink, resume_step, world, per_epoch)?;
    let config_toml = config.to_toml();
    m.total_steps.set(total_steps as f64);
    m.committed_step.set(resume_step as f64);
    // The status page reads the evaluations through a store of its own (its calls block).
    let eval_store = if http.is_some() {
        Some(Arc::new(scipad_train::checkpoint::open_run_store(&config)?))
    } else {
        None
    };
    // Each coordinator process numbers its generations from its start time in milliseconds:
    // a restarted coordinator's generations are above every earlier one's, so workers and
    // ring traffic of the previous incarnation are fenced out as stale generations are.
    let first_generation = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(1, |d| d.as_millis() as u64);
    let shared = Arc::new(Shared {
        world,
        first_generation,
        min_workers: options.min_workers,
        digest: config_digest(&config),
        config_toml,
        config: config.clone(),
        weights,
        optimizer_len,
        resume_step,
        snippets,
        per_epoch,
        total_steps,
        state: Mutex::new(State {
            members: (0..world).map(|_| None).collect(),
            pending: (0..world).map(|_| None).collect(),
            committed: resume_step,
            generation: first_generation,
            first_generation,
            ledger,
            steps,
            ledger_since,
            ..Default::default()
        }),
        changed: Notify::new(),
        started: Instant::now(),
        heartbeat_timeout: options.heartbeat_timeout,
        ring_stripes: stripes,
        run: sink.run().to_string(),
        store_url: sink.store().store().url().to_string(),
        eval_store,
        sink,
    });

    let address = listener
        .local_addr()
        .map_err(|e| DistError::Io(e.to_string()))?;
    tracing::info!(%address, workers = world, snippets, steps_per_epoch = per_epoch, total_steps, "coordinator listening");
    println!("scipad-coord: listening on {address}");

    // The status page and /metrics, until the run has ended and the linger time is over.
    let (http_stop, http_stopped) = tokio::sync::oneshot::channel::<()>();
    let http_task = match http {
        Some(listener) => {
            let at = listener
                .local_addr()
                .map_err(|e| DistError::Io(e.to_string()))?;
            tracing::info!(address = %at, "status page and metrics listening");
            println!("scipad-coord: status page on http://{at}/ (metrics on http://{at}/metrics)");
            let router = http_access.guard(crate::status::router(shared.clone()));
            Some(tokio::spawn(scipad_telemetry::http::serve(
                listener,
                router,
                async {
                    let _ = http_stopped.await;
                },
            )))
        }
        None => None,
    };

    // The watchdog: a joined worker that stops sending heartbeats is lost. The run then
    // goes on with the survivors (a re-form) while at least --min-workers are left.
    let watchdog = {
        let sh = shared.clone();
        let timeout = options.heartbeat_timeout;
        let join_timeout = options.join_timeout;
        tokio::spawn(async move {
            loop {
                tokio::time::sleep(Duration::from_millis(250)).await;
                let fatal = {
                    let mut s = sh.state.lock().unwrap();
                    if s.finished || s.failure.is_some() {
                        return;
                    }
                    if !s.complete && s.reforming.is_none() {
                        let joined = s.members.iter().filter(|m| m.is_some()).count();
                        (sh.started.elapsed() > join_timeout).then(|| {
                            format!(
                                "only {joined} of {} workers joined within {:.0} s (--join-timeout)",
                                sh.world,
                                join_timeout.as_secs_f64()
                            )
                        })
                    } else {
                        // A growing re-form whose survivors have all rejoined: read the
                        // checkpoint the replacements start from (off the lock).
                        let ready = s.members.iter().flatten().all(|m| m.rejoined);
                        if let Some(g) = s.grow.as_mut().filter(|g| !g.loading && ready) {
                            g.loading = true;
                            let (sh, step) = (sh.clone(), g.step);
                            tokio::spawn(async move {
                                let reader = sh.clone();
                                let read = tokio::task::spawn_blocking(move || {
                                    reader.checkpoint_weights(step)
                                })
                                .await
                                .unwrap_or_else(|e| Err(e.to_string()));
                                let fatal = {
                                    let mut s = sh.state.lock().unwrap();
                                    if let Some(g) = s.grow.as_mut() {
                                        g.weights = Some(read);
                                    }
                                    sh.try_complete_reform(&mut s).err()
                                };
                                sh.changed.notify_waiters();
                                if let Some(message) = fatal {
                                    sh.fail("worker_lost", message);
                                }
                            });
                        }
                        let lost: Vec<usize> = (0..s.members.len())
                            .filter(|&r| {
                                s.members[r]
                                    .as_ref()
                                    .is_some_and(|m| m.last_heartbeat.elapsed() > timeout)
                            })
                            .collect();
                        let mut fatal = None;
                        for rank in lost {
                            let m = s.members[rank].take().unwrap();
                            let why = format!(
                                "worker rank {rank} of generation {} ({} at {}, {}) sent no heartbeat for {:.0} s",
                                s.reforming.unwrap_or(s.generation),
                                m.hostname,
                                m.address,
                                m.backend,
                                timeout.as_secs_f64()
                            );
                            tracing::warn!(%why, "worker lost");
                            metrics::coordinator().error("worker_lost");
                            if sh.min_workers >= sh.world {
                                fatal = Some(why);
                                break;
                            }
                            sh.start_reform(&mut s, why);
                        }
                        fatal.or_else(|| sh.try_complete_reform(&mut s).err())
                    }
                };
                sh.changed.notify_waiters();
                if let Some(message) = fatal {
                    sh.fail("worker_lost", message);
                    return;
                }
            }
        })
    };

    let service = CoordinatorServer::new(Service(shared.clone()))
        .max_decoding_message_size(MAX_MESSAGE_BYTES)
        .max_encoding_message_size(MAX_MESSAGE_BYTES);
    let ended = {
        let sh = shared.clone();
        async move {
            let _ = sh.wait_for(None, |s| s.finished.then_some(())).await;
            // Let the last replies reach the workers before the server goes away.
            tokio::time::sleep(Duration::from_millis(500)).await;
        }
    };
    grpc.add_service(options.security.guard(service))
        .serve_with_incoming_shutdown(TcpListenerStream::new(listener), ended)
        .await
        .map_err(|e| DistError::Io(format!("gRPC server: {e}")))?;
    watchdog.abort();

    let failure = shared.state.lock().unwrap().failure.clone();
    let result = match failure {
        Some(f) => Err(DistError::RunFailed(f)),
        None => write_report(&shared, batch, resume_step),
    };
    if let Some(task) = http_task {
        if !options.linger.is_zero() {
            tracing::info!(
                seconds = options.linger.as_secs_f64(),
                "the run has ended; the status page stays up (Ctrl-C ends it)"
            );
            tokio::select! {
                _ = tokio::time::sleep(options.linger) => {}
                _ = tokio::signal::ctrl_c() => {}
            }
        }
        let _ = http_stop.send(());
        match task.await {
            Ok(Err(e)) => tracing::warn!("{e}"),
            Err(e) => tracing::warn!("status page task: {e}"),
            Ok(Ok(())) => {}
        }
    }
    result
}

/// The ledger and step records of steps `1..=resume_step`, from the store's `ledger.json`,
/// and the report's `ledger_since` (0: from step 1). A missing or unusable file is a warning
/// (the report then starts after the checkpoint), not an error: training does not need it.
///
/// # Errors
/// The store could not be read (anything but "not found").
fn earlier_ledger(
    sink: &CheckpointSink,
    resume_step: u64,
    world: usize,
    per_epoch: u64,
) -> Result<(Vec<LedgerStep>, Vec<StepRecord>, u64)> {
    if resume_step == 0 {
        return Ok((Vec::new(), Vec::new(), 0));
    }
    let location = sink.run_file_location(LEDGER_FILE);
    let why = match sink.get_run_file(LEDGER_FILE)? {
        None => format!("{location} does not exist"),
        Some(bytes) => match serde_json::from_slice::<LedgerFile>(&bytes) {
            Err(e) => format!("{location} is not a ledger: {e}"),
            Ok(file) => match file.until(resume_step, world, per_epoch, &location) {
                Ok((ledger, steps)) => {
                    tracing::info!(%location, steps = ledger.len(), "the earlier steps' ledger read back");
                    return Ok((ledger, steps, 0));
                }
                Err(why) => why,
            },
        },
    };
    tracing::warn!(
        resume_step,
        "{why}: this coordinator's ledger and report start after step {resume_step}"
    );
    Ok((Vec::new(), Vec::new(), resume_step))
}

/// `<run>/coordinator.json`, once the last step is committed.
fn write_report(shared: &Shared, batch: usize, resume_step: u64) -> Result<RunReport> {
    let world = shared.world;
    let (snippets, per_epoch, total_steps) =
        (shared.snippets, shared.per_epoch, shared.total_steps);
    let s = shared.state.lock().unwrap();
    let report = RunReport {
        world_size: world,
        first_generation: shared.first_generation,
        generation: s.generation,
        reforms: s.reforms.clone(),
        snippets,
        batch_size: batch,
        steps_per_epoch: per_epoch,
        total_steps,
        committed_steps: s.committed,
        resumed_from: resume_step,
        ledger_since: s.ledger_since,
        ledger: by_epoch(&s.ledger),
        steps: s.steps.clone(),
        seconds: shared.started.elapsed().as_secs_f64(),
    };
    drop(s);
    let path = shared.sink.put_run_file(
        "coordinator.json",
        serde_json::to_vec_pretty(&report).expect("report serialises"),
    )?;
    tracing::info!(path = %path, steps = report.committed_steps, "run complete");
    Ok(report)
}
