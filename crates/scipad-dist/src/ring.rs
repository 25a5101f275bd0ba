//! Ring all-reduce of a flat `f32` buffer between the workers, over gRPC streams.
//!
//! Rank `r` streams to rank `r + 1` (mod N) and receives from rank `r − 1`. The buffer is
//! cut into N near-equal segments. Reduce-scatter: in phase `p` (0 ≤ p < N−1) rank `r` sends
//! segment `(r − p) mod N` and adds the received segment `(r − p − 1) mod N` into its own.
//! After N−1 phases rank `r` holds the complete sum of segment `(r + 1) mod N`. All-gather:
//! N−1 more phases pass the complete segments around, each overwriting the receiver's copy.
//! Every rank sends 2(N−1)/N of the buffer, the bandwidth-optimal amount.
//!
//! The reduction order is fixed: segment `j` is summed along the ring starting at rank `j`, the same on every replica, and the all-gather copies the bits, so all replicas end
//! with identical values (not merely close ones).
//!
//! Segments travel in chunks of [`CHUNK_ELEMENTS`] (1 MiB), interleaved send / receive, so a
//! chunk is on the wire while the previous one is being added.
//!
//! Stripes: one HTTP/2 connection per link has one serial path (framing, encoding and
//! decoding in one task each), which held the ring to about a fifth of loopback TCP on the
//! 16-core GPU host (BENCHMARKS.md, session 18). With `stripes` = S > 1 the buffer is cut into
//! S contiguous stripes, each reduced by the ring above over a connection of its own, all at
//! once. The stripe boundaries depend only on the length and S, so every replica sums the
//! same elements in the same order.

use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

use bytes::Bytes;
use scipad_proto::v1::collective_client::CollectiveClient;
use scipad_proto::v1::collective_server::{Collective, CollectiveServer};
use scipad_proto::v1::{RingAck, RingChunk};
use tokio::sync::{mpsc, Mutex};
use tokio_stream::wrappers::ReceiverStream;
use tokio_stream::StreamExt;
use tonic::{Request, Response, Status, Streaming};

use crate::error::{DistError, Result};
use crate::security::{AuthChannel, Security};

/// Elements per chunk: 1 MiB of float32.
pub const CHUNK_ELEMENTS: usize = 1 << 18;

/// The most stripes (connections per ring link) a ring may use; every inbox has this many
/// queues, so a worker can receive any striping the coordinator picks.
pub const MAX_RING_STRIPES: usize = 16;

/// Whether a ring can have `stripes` connections per link (1 ..= [`MAX_RING_STRIPES`]);
/// the error says the range.
pub fn check_stripes(stripes: usize) -> std::result::Result<(), String> {
    if (1..=MAX_RING_STRIPES).contains(&stripes) {
        Ok(())
    } else {
        Err(format!(
            "{stripes} ring stripes: between 1 and {MAX_RING_STRIPES} connections per ring link are possible"
        ))
    }
}

/// HTTP/2 flow-control windows. The 64 KiB default caps a stream at one window per round
/// trip (~30 MB/s on loopback); megabytes in flight keep the link busy.
pub const HTTP2_STREAM_WINDOW: u32 = 16 << 20;
pub const HTTP2_CONNECTION_WINDOW: u32 = 32 << 20;
/// Frames of 1 MiB instead of HTTP/2's 16 KiB default: fewer frames per chunk.
pub const HTTP2_MAX_FRAME: u32 = 1 << 20;

/// How often a client pings an HTTP/2 connection, and how long it waits for the answer
/// before failing the calls on it.
pub const KEEPALIVE_INTERVAL: Duration = Duration::from_secs(10);
pub const KEEPALIVE_TIMEOUT: Duration = Duration::from_secs(20);

/// A tonic server builder with scipad's HTTP/2 windows (use it for every scipad server).
pub fn server_builder() -> tonic::transport::Server {
    tonic::transport::Server::builder()
        .tcp_nodelay(true)
        .initial_stream_window_size(Some(HTTP2_STREAM_WINDOW))
        .initial_connection_window_size(Some(HTTP2_CONNECTION_WINDOW))
        .max_frame_size(HTTP2_MAX_FRAME)
}

/// The largest gRPC message a Collective service decodes (and a ring client encodes): one
/// chunk of [`CHUNK_ELEMENTS`] float32 plus 64 KiB for the other fields. A longer message is
/// refused by tonic with RESOURCE_EXHAUSTED before it is buffered whole, so a hostile peer
/// cannot make a worker allocate more than this per message.
pub const RING_MAX_MESSAGE_BYTES: usize = CHUNK_ELEMENTS * 4 + (64 << 10);

/// What the ring service checks every chunk against once the worker has joined
/// ([`RingInbox::expect`]).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
struct Expected {
    generation: u64,
    world: usize,
    rank: usize,
    stripes: usize,
}

/// The receiving half: the gRPC service that puts the previous rank's chunks in an inbox.
///
/// Each chunk is checked before it reaches the inbox, so hostile or confused traffic ends the
/// sender's stream with a clear status and never reaches the reducer: `data` must be a
/// non-empty whole number of float32 values (INVALID_ARGUMENT) of at most [`CHUNK_ELEMENTS`]
/// (OUT_OF_RANGE), and `stripe` below [`MAX_RING_STRIPES`] (OUT_OF_RANGE); once
/// [`RingInbox::expect`] has been called, `generation` must be this ring's
/// (FAILED_PRECONDITION), `from_rank` the previous rank (INVALID_ARGUMENT), and `phase` below
/// 2·(world − 1) and `stripe` below the ring's stripes (OUT_OF_RANGE). Step, offset and the exact length are checked by the
/// receiving [`RingMember`] against the segment it expects, with an error naming the peer.
#[derive(Clone)]
pub struct RingInbox {
    /// One queue per stripe.
    tx: Vec<mpsc::UnboundedSender<RingChunk>>,
    expected: Arc<std::sync::RwLock<Option<Expected>>>,
}

/// The receiving ends of a [`RingInbox`]'s queues, one per stripe, which the ring member
/// reads (shared with the rings of later generations after a re-formed world).
pub struct RingReceivers(Vec<Mutex<mpsc::UnboundedReceiver<RingChunk>>>);

impl RingReceivers {
    /// A chunk waiting in `stripe`'s queue, if there is one and no ring member is reading it
    /// (for probes of the service).
    pub fn try_recv(&self, stripe: usize) -> Option<RingChunk> {
        self.0[stripe].try_lock().ok()?.try_recv().ok()
    }
}

/// The stateless and (once known) membership checks of one incoming chunk.
fn validate_chunk(c: &RingChunk, expected: Option<&Expected>) -> std::result::Result<(), Status> {
    let bytes = c.data.len();
    if bytes == 0 || !bytes.is_multiple_of(4) {
        return Err(Status::invalid_argument(format!(
            "ring chunk from rank {}: data is {bytes} bytes, expected a non-zero multiple of 4 (little-endian float32)",
            c.from_rank
        )));
    }
    if bytes > CHUNK_ELEMENTS * 4 {
        return Err(Status::out_of_range(format!(
            "ring chunk from rank {}: data is {bytes} bytes, at most {} expected ({CHUNK_ELEMENTS} float32)",
            c.from_rank,
            CHUNK_ELEMENTS * 4
        )));
    }
    // Never above the inbox's queues, whatever the coordinator said (the ring refuses that).
    let stripes = expected.map_or(MAX_RING_STRIPES, |e| e.stripes.min(MAX_RING_STRIPES));
    if c.stripe as usize >= stripes {
        return Err(Status::out_of_range(format!(
            "ring chunk from rank {}: stripe {} is outside 0..{stripes}",
            c.from_rank, c.stripe
        )));
    }
    if let Some(e) = expected {
        if c.generation != e.generation {
            return Err(Status::failed_precondition(format!(
                "ring chunk from rank {}: generation {} is not this ring's generation {}",
                c.from_rank, c.generation, e.generation
            )));
        }
        let prev = (e.rank + e.world - 1) % e.world;
        if c.from_rank as usize != prev {
            return Err(Status::invalid_argument(format!(
                "ring chunk: from_rank {} is not rank {}'s previous rank {prev} (world {})",
                c.from_rank, e.rank, e.world
            )));
        }
        let phases = 2 * (e.world.max(1) - 1);
        if c.phase as usize >= phases {
            return Err(Status::out_of_range(format!(
                "ring chunk from rank {}: phase {} is outside 0..{phases} (world {})",
                c.from_rank, c.phase, e.world
            )));
        }
        if c.offset > u64::MAX / 8 {
            return Err(Status::out_of_range(format!(
                "ring chunk from rank {}: offset {} is not an element offset",
                c.from_rank, c.offset
            )));
        }
    }
    Ok(())
}

#[tonic::async_trait]
impl Collective for RingInbox {
    async fn ring(
        &self,
        request: Request<Streaming<RingChunk>>,
    ) -> std::result::Result<Response<RingAck>, Status> {
        let mut stream = request.into_inner();
        let mut chunks = 0u64;
        while let Some(chunk) = stream.next().await {
            // tonic refuses a message above the decoding limit from its 5-byte length prefix,
            // before buffering it, with OUT_OF_RANGE; the ring reports it as the exhaustion
            // of its limit.
            let chunk = chunk.map_err(|s| {
                if s.code() == tonic::Code::OutOfRange && s.message().contains("too large") {
                    Status::resource_exhausted(format!(
                        "ring chunk refused: {} (RING_MAX_MESSAGE_BYTES)",
                        s.message()
                    ))
                } else {
                    s
                }
            })?;
            let expected = *self.expected.read().unwrap();
            validate_chunk(&chunk, expected.as_ref()).inspect_err(|s| {
                tracing::warn!(error = s.message(), "refused a ring chunk");
            })?;
            chunks += 1;
            // The inbox is unbounded so the sender is never blocked by a slow reducer: a
            // step's traffic is at most twice the buffer.
            if self.tx[chunk.stripe as usize].send(chunk).is_err() {
                return Err(Status::unavailable("this worker is shutting down"));
            }
        }
        Ok(Response::new(RingAck { chunks }))
    }
}

impl RingInbox {
    /// A new inbox and the receivers the ring member reads from.
    pub fn new() -> (Self, RingReceivers) {
        let (tx, rx): (Vec<_>, Vec<_>) = (0..MAX_RING_STRIPES)
            .map(|_| mpsc::unbounded_channel())
            .unzip();
        (
            RingInbox {
                tx,
                expected: Arc::new(std::sync::RwLock::new(None)),
            },
            RingReceivers(rx.into_iter().map(Mutex::new).collect()),
        )
    }

    /// From now on, refuse chunks of another generation, from another rank than the previous
    /// one, or of a phase or stripe the ring of `world` and `stripes` does not have (set
    /// after joining, and again each time the world is re-formed). Clones share the setting.
    pub fn expect(&self, generation: u64, world: usize, rank: usize, stripes: usize) {
        *self.expected.write().unwrap() = Some(Expected {
            generation,
            world,
            rank,
            stripes,
        });
    }

    /// The tonic service, with the ring's message size limit ([`RING_MAX_MESSAGE_BYTES`]).
    pub fn into_service(self) -> CollectiveServer<Self> {
        CollectiveServer::new(self)
            .max_decoding_message_size(RING_MAX_MESSAGE_BYTES)
            .max_encoding_message_size(RING_MAX_MESSAGE_BYTES)
    }
}

/// What one all-reduce cost.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct AllReduceStats {
    pub seconds: f64,
    /// Bytes this rank sent.
    pub bytes_sent: u64,
}

/// [`RingMember::receive_timeout`]'s default (`scipad-worker --allreduce-timeout`).
pub const RECEIVE_TIMEOUT: Duration = Duration::from_secs(120);
/// [`RingMember::first_receive_timeout`]'s default (`--first-allreduce-timeout`).
pub const FIRST_RECEIVE_TIMEOUT: Duration = Duration::from_secs(3600);

/// One rank's end of the ring.
pub struct RingMember {
    pub rank: usize,
    pub world: usize,
    pub generation: u64,
    /// One client per stripe, each on a connection of its own (empty when alone).
    next: Vec<CollectiveClient<AuthChannel>>,
    next_address: String,
    inbox: Arc<RingReceivers>,
    /// How long to wait for the previous rank's next chunk before giving up.
    pub receive_timeout: Duration,
    /// The same for this ring's first all-reduce, which waits for every member's first step
    /// of the world: a fresh worker's first step tunes and compiles its GPU kernels (minutes
    /// on CUDA), so it is far longer than any later one. A dead or stopped peer is still
    /// found by the coordinator's heartbeats ([`RingMember::newest_generation`]).
    pub first_receive_timeout: Duration,
    /// Whether an all-reduce of this ring has completed (later ones wait `receive_timeout`).
    reduced: AtomicBool,
    /// Set when the run is over elsewhere (the coordinator said so): a waiting receive
    /// gives up within a second instead of waiting out `receive_timeout`.
    pub abort: Arc<AtomicBool>,
    /// The run's newest generation as the heartbeats report it: above this ring's, the world
    /// is being re-formed and a waiting receive gives up within a second
    /// ([`DistError::Reformed`]).
    pub newest_generation: Arc<AtomicU64>,
}

/// Connects to `address` (a `host:port`), retrying with back-off for up to `patience`; with
/// `security`'s TLS settings, and its token on every request.
pub async fn connect_channel(
    address: &str,
    patience: Duration,
    security: &Security,
) -> Result<AuthChannel> {
    let url = security.url(address);
    let endpoint = tonic::transport::Endpoint::from_shared(url.clone())
        .map_err(|e| DistError::Connect {
            address: address.to_string(),
            message: e.to_string(),
        })?
        .connect_timeout(Duration::from_secs(5))
        .tcp_nodelay(true)
        // HTTP/2 pings: a peer whose host vanished without closing the connection (a node
        // lost, a cable pulled) fails the calls waiting on it within about 30 s, not after
        // the kernel's TCP timeout (hours). A standby's Join waits on one for as long as
        // the run is whole.
        .http2_keep_alive_interval(KEEPALIVE_INTERVAL)
        .keep_alive_timeout(KEEPALIVE_TIMEOUT)
        .keep_alive_while_idle(true)
        .initial_stream_window_size(Some(HTTP2_STREAM_WINDOW))
        .initial_connection_window_size(Some(HTTP2_CONNECTION_WINDOW))
        .max_frame_size(HTTP2_MAX_FRAME);
    let endpoint = security.endpoint(endpoint)?;
    let started = Instant::now();
    let mut wait = Duration::from_millis(100);
    loop {
        match endpoint.connect().await {
            Ok(ch) => {
                return Ok(tonic::service::interceptor::InterceptedService::new(
                    ch,
                    security.attach(),
                ))
            }
            Err(e) if started.elapsed() < patience => {
                tracing::debug!(address, error = %e, retry_in_ms = wait.as_millis() as u64, "connect failed, retrying");
                tokio::time::sleep(wait).await;
                wait = (wait * 2).min(Duration::from_secs(2));
            }
            Err(e) => {
                return Err(DistError::Connect {
                    address: address.to_string(),
                    message: format!(
                        "{e} (after {:.0} s of retries)",
                        started.elapsed().as_secs_f64()
                    ),
                })
            }
        }
    }
}

/// Where a ring joins: this rank, the world, its generation, every rank's collective
/// address and the stripes per link.
#[derive(Debug, Clone)]
pub struct RingPlace<'a> {
    pub rank: usize,
    pub world: usize,
    pub generation: u64,
    pub peers: &'a [String],
    /// Connections per link, 1 ..= [`MAX_RING_STRIPES`]; the same on every rank.
    pub stripes: usize,
}

impl RingMember {
    /// Joins the ring: connects to the next rank's Collective service (`peers[rank + 1]`),
    /// once per stripe.
    pub async fn connect(
        place: RingPlace<'_>,
        inbox: RingReceivers,
        patience: Duration,
        security: &Security,
    ) -> Result<Self> {
        Self::connect_with_inbox(place, Arc::new(inbox), patience, security).await
    }

    /// Joins the ring with an inbox shared with the rings of earlier generations (a
    /// re-formed world): chunks of older generations still in it are dropped.
    pub async fn connect_with_inbox(
        place: RingPlace<'_>,
        inbox: Arc<RingReceivers>,
        patience: Duration,
        security: &Security,
    ) -> Result<Self> {
        let RingPlace {
            rank,
            world,
            generation,
            peers,
            stripes,
        } = place;
        assert_eq!(peers.len(), world, "one collective address per rank");
        check_stripes(stripes).map_err(DistError::Ring)?;
        let next_address = peers[(rank + 1) % world].clone();
        let mut next = Vec::new();
        // A channel per stripe is a connection per stripe: tonic's channels share none.
        for _ in 0..if world > 1 { stripes } else { 0 } {
            let ch = connect_channel(&next_address, patience, security).await?;
            next.push(
                CollectiveClient::new(ch)
                    .max_decoding_message_size(RING_MAX_MESSAGE_BYTES)
                    .max_encoding_message_size(RING_MAX_MESSAGE_BYTES),
            );
        }
        Ok(RingMember {
            rank,
            world,
            generation,
            next,
            next_address,
            inbox,
            receive_timeout: RECEIVE_TIMEOUT,
            first_receive_timeout: FIRST_RECEIVE_TIMEOUT,
            reduced: AtomicBool::new(false),
            abort: Arc::new(AtomicBool::new(false)),
            newest_generation: Arc::new(AtomicU64::new(generation)),
        })
    }

    /// Sums `data` over all ranks in place (every rank passes a buffer of the same length).
    /// `step` tags the traffic, so chunks of another step are an error, never mixed in.
    pub async fn all_reduce_sum(&self, step: u64, data: &mut [f32]) -> Result<AllReduceStats> {
        self.all_reduce(step, data, true).await
    }

    /// [`Self::all_reduce_sum`] of a step's synchronised-BatchNorm statistics: `tag` must
    /// differ from every step number and from the step's other tags. These do not end the
    /// first all-reduce's patience: the first step's later layers may still be compiling
    /// their kernels on another replica.
    pub async fn all_reduce_statistics(
        &self,
        tag: u64,
        data: &mut [f32],
    ) -> Result<AllReduceStats> {
        self.all_reduce(tag, data, false).await
    }

    /// The stripes a buffer of `len` elements is cut into: the ring's, but never a stripe of
    /// less than one chunk (a BatchNorm layer's statistics travel as one), so it depends only
    /// on `len` and is the same on every replica.
    pub fn stripes_for(&self, len: usize) -> usize {
        self.next.len().min(len / CHUNK_ELEMENTS).max(1)
    }

    async fn all_reduce(
        &self,
        step: u64,
        data: &mut [f32],
        gradient: bool,
    ) -> Result<AllReduceStats> {
        let started = Instant::now();
        if self.world == 1 {
            return Ok(AllReduceStats::default());
        }
        let (limit, flag) = if self.reduced.load(Ordering::SeqCst) {
            (self.receive_timeout, "--allreduce-timeout")
        } else {
            (self.first_receive_timeout, "--first-allreduce-timeout")
        };
        // Stripe s is data[s·len/S .. (s+1)·len/S]; all S rings run at once, on this task
        // (their connections' framing and coding run in tonic's and hyper's own tasks).
        let len = data.len();
        let stripes = self.stripes_for(len);
        let mut rest = data;
        let mut rings = Vec::with_capacity(stripes);
        for s in 0..stripes {
            let (start, end) = (s * len / stripes, (s + 1) * len / stripes);
            let (part, tail) = std::mem::take(&mut rest).split_at_mut(end - start);
            rest = tail;
            rings.push(self.reduce_stripe(s, start, step, part, limit, flag));
        }
        let bytes_sent = futures_util::future::try_join_all(rings)
            .await?
            .iter()
            .sum();
        if gradient {
            self.reduced.store(true, Ordering::SeqCst);
        }
        Ok(AllReduceStats {
            seconds: started.elapsed().as_secs_f64(),
            bytes_sent,
        })
    }

    /// The ring all-reduce of one stripe, `data`, which starts at element `base` of the
    /// buffer (the chunks' offsets are the buffer's); returns the bytes sent.
    async fn reduce_stripe(
        &self,
        stripe: usize,
        base: usize,
        step: u64,
        data: &mut [f32],
        limit: Duration,
        flag: &str,
    ) -> Result<u64> {
        let n = self.world;
        let r = self.rank;
        let len = data.len();
        let segment = |j: usize| (j * len / n)..((j + 1) * len / n);
        let (tx, rx) = mpsc::channel::<RingChunk>(4);
        let mut client = self.next[stripe].clone();
        let call = tokio::spawn(async move { client.ring(ReceiverStream::new(rx)).await });
        let mut inbox = self.inbox.0[stripe].lock().await;
        let mut bytes_sent = 0u64;
        let prev = (r + n - 1) % n;
        for phase in 0..2 * (n - 1) {
            let reduce = phase < n - 1;
            // Reduce-scatter sends (r − p), all-gather sends (r + 1 − p'), p' = phase − (n − 1).
            let k = if reduce { phase } else { phase - (n - 1) };
            let (send_seg, recv_seg) = if reduce {
                ((r + n - k) % n, (r + 2 * n - k - 1) % n)
            } else {
                ((r + 1 + n - k) % n, (r + n - k) % n)
            };
            let send = segment(send_seg);
            let recv = segment(recv_seg);
            let send_chunks = send.len().div_ceil(CHUNK_ELEMENTS);
            let recv_chunks = recv.len().div_ceil(CHUNK_ELEMENTS);
            for c in 0..send_chunks.max(recv_chunks) {
                if c < send_chunks {
                    let lo = send.start + c * CHUNK_ELEMENTS;
                    let hi = (lo + CHUNK_ELEMENTS).min(send.end);
                    let payload =
                        Bytes::copy_from_slice(bytemuck::cast_slice::<f32, u8>(&data[lo..hi]));
                    bytes_sent += payload.len() as u64;
                    let chunk = RingChunk {
                        generation: self.generation,
                        from_rank: r as u32,
                        step,
                        phase: phase as u32,
                        offset: (base + lo) as u64,
                        data: payload,
                        stripe: stripe as u32,
                    };
                    if tx.send(chunk).await.is_err() {
                        return Err(self.send_failed(call.await));
                    }
                    if phase == 0 && c == 0 && stripe == 0 {
                        crate::fault::point("allreduce", step);
                    }
                }
                if c < recv_chunks {
                    let lo = recv.start + c * CHUNK_ELEMENTS;
                    let hi = (lo + CHUNK_ELEMENTS).min(recv.end);
                    let waiting = Instant::now();
                    let chunk = loop {
                        match tokio::time::timeout(Duration::from_secs(1), inbox.recv()).await {
                            // Left over from a world that was re-formed since.
                            Ok(Some(chunk)) if chunk.generation < self.generation => {}
                            Ok(Some(chunk)) => break chunk,
                            Ok(None) => {
                                return Err(DistError::Ring(format!("rank {r}: the inbox closed")))
                            }
                            Err(_) if self.newest_generation.load(Ordering::SeqCst) > self.generation => {
                                return Err(DistError::Reformed(self.newest_generation.load(Ordering::SeqCst)))
                            }
                            Err(_) if self.abort.load(Ordering::SeqCst) => {
                                return Err(DistError::RunFailed(format!(
                                    "rank {r}: the run ended elsewhere during the all-reduce of step {step}"
                                )))
                            }
                            Err(_) if waiting.elapsed() >= limit => {
                                return Err(DistError::Ring(format!(
                                    "rank {r}: no ring traffic from rank {prev} for {} s (step {step}, phase {phase}, stripe {stripe}; the worker's {flag})",
                                    limit.as_secs()
                                )))
                            }
                            Err(_) => {}
                        }
                    };
                    self.check(&chunk, step, phase, base + lo, hi - lo, prev)?;
                    let dst = &mut data[lo..hi];
                    if reduce {
                        for (d, b) in dst.iter_mut().zip(chunk.data.chunks_exact(4)) {
                            *d += f32::from_le_bytes([b[0], b[1], b[2], b[3]]);
                        }
                    } else {
                        for (d, b) in dst.iter_mut().zip(chunk.data.chunks_exact(4)) {
                            *d = f32::from_le_bytes([b[0], b[1], b[2], b[3]]);
                        }
                    }
                }
            }
        }
        drop(tx);
        match call.await {
            Ok(Ok(_)) => {}
            other => return Err(self.send_failed(other)),
        }
        Ok(bytes_sent)
    }

    fn check(
        &self,
        c: &RingChunk,
        step: u64,
        phase: usize,
        offset: usize,
        len: usize,
        prev: usize,
    ) -> Result<()> {
        let fields: [(&str, u64, u64); 6] = [
            ("generation", c.generation, self.generation),
            ("from_rank", c.from_rank as u64, prev as u64),
            ("step", c.step, step),
            ("phase", c.phase as u64, phase as u64),
            ("offset", c.offset, offset as u64),
            ("data bytes", c.data.len() as u64, (len * 4) as u64),
        ];
        if let Some((name, got, want)) = fields.iter().find(|(_, g, w)| g != w) {
            return Err(DistError::Ring(format!(
                "rank {}: unexpected ring chunk from rank {prev}: {name} {got}, expected {want} (step {step}, phase {phase}, offset {offset}, {len} elements)",
                self.rank
            )));
        }
        Ok(())
    }

    fn send_failed(
        &self,
        outcome: std::result::Result<
            std::result::Result<Response<RingAck>, Status>,
            tokio::task::JoinError,
        >,
    ) -> DistError {
        let why = match outcome {
            Ok(Err(status)) => status.message().to_string(),
            Ok(Ok(_)) => "the stream ended early".to_string(),
            Err(e) => e.to_string(),
        };
        DistError::Ring(format!(
            "rank {}: sending to rank {} at {} failed: {why}",
            self.rank,
            (self.rank + 1) % self.world,
            self.next_address
        ))
    }
}

/// Synchronised BatchNorm's statistics summed over the ring (`model.batch_norm = "sync"`):
/// the [`ReplicaSum`] a worker opens its step's [`scipad_model::sync_bn::scope`] with.
///
/// Each call is one small all-reduce, tagged with the step and its place in the step (the
/// top bit keeps the tags apart from the gradients' step numbers), so a replica whose layers
/// came in another order fails with the tags in the error instead of mixing two layers'
/// sums. A failure is kept and the step's later calls return at once;
/// [`RingStatistics::finish_step`] reports it.
pub struct RingStatistics {
    ring: Arc<RingMember>,
    runtime: tokio::runtime::Handle,
    step: AtomicU64,
    calls: AtomicU64,
    seconds: std::sync::Mutex<f64>,
    failure: std::sync::Mutex<Option<DistError>>,
}

/// Marks a statistics tag: `STATISTICS_TAG | step << 20 | call`.
pub const STATISTICS_TAG: u64 = 1 << 63;

impl RingStatistics {
    pub fn new(ring: Arc<RingMember>, runtime: tokio::runtime::Handle) -> Arc<Self> {
        Arc::new(RingStatistics {
            ring,
            runtime,
            step: AtomicU64::new(0),
            calls: AtomicU64::new(0),
            seconds: std::sync::Mutex::new(0.0),
            failure: std::sync::Mutex::new(None),
        })
    }

    /// Starts counting the calls of `step` (before its forward pass).
    pub fn begin_step(&self, step: u64) {
        self.step.store(step, Ordering::SeqCst);
        self.calls.store(0, Ordering::SeqCst);
        *self.seconds.lock().unwrap() = 0.0;
        *self.failure.lock().unwrap() = None;
    }

    /// After the step's backward pass: its number of all-reduces and their time, or the
    /// first failure.
    pub fn finish_step(&self) -> Result<(u64, f64)> {
        if let Some(e) = self.failure.lock().unwrap().take() {
            return Err(e);
        }
        Ok((
            self.calls.load(Ordering::SeqCst),
            *self.seconds.lock().unwrap(),
        ))
    }
}

impl scipad_model::sync_bn::ReplicaSum for RingStatistics {
    fn sum(&self, values: &mut [f32]) {
        if self.failure.lock().unwrap().is_some() {
            return;
        }
        let call = self.calls.fetch_add(1, Ordering::SeqCst);
        let step = self.step.load(Ordering::SeqCst);
        let tag = STATISTICS_TAG | (step << 20) | (call & ((1 << 20) - 1));
        match self
            .runtime
            .block_on(self.ring.all_reduce_statistics(tag, values))
        {
            Ok(stats) => *self.seconds.lock().unwrap() += stats.seconds,
            Err(e) => {
                *self.failure.lock().unwrap() = Some(DistError::Ring(format!(
                    "synchronised BatchNorm, step {step}, all-reduce {call} of the step: {e}"
                )))
            }
        }
    }
}
