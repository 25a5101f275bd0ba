//! What crosses the process boundary: service and node names, the sample header, the task.
//!
//! # Services of a pool named `P`
//! - `P/samples`: publish-subscribe `[u8]` with a [`SampleHeader`] user header. Every decoder
//!   is a publisher, the pool the one subscriber. Payload: the planes of
//!   [`crate::layout::Layout`] as f32 (64-byte aligned), or a UTF-8 error message.
//!   No safe overflow (nothing is ever dropped); publishers `RetryUntilDelivered`.
//! - `P/tasks/<slot>`: publish-subscribe [`Task`], one service per decoder slot. The pool
//!   publishes, the decoder in that slot subscribes. At most `window` tasks are
//!   outstanding per decoder, so the buffer never fills.
//!
//! # Nodes
//! `P/pool` (the consumer) and `P/decoder/<slot>` (one per decoder process): the names let
//! each side find the other in `Node::list` to tell alive from dead.

use iceoryx2::node::NodeView;
use iceoryx2::port::publisher::Publisher;
use iceoryx2::port::subscriber::Subscriber;
use iceoryx2::prelude::*;
use iceoryx2::service::port_factory::publish_subscribe::PortFactory;

use crate::error::{ipc, DecodeError, Result};

/// Most frames per snippet the header describes.
pub const MAX_FRAMES: usize = 8;
/// Payload alignment in shared memory (f32 needs 4; 64 is a cache line, for SIMD copies).
pub const PAYLOAD_ALIGNMENT: usize = 64;

/// [`SampleHeader::kind`]: a decoder announces itself (after its ports exist).
pub const KIND_READY: u32 = 1;
/// A decoded snippet; the payload is the planes.
pub const KIND_SAMPLE: u32 = 2;
/// A snippet that could not be decoded; the payload is the message (it names the frame).
pub const KIND_ERROR: u32 = 3;
/// The decoder cannot work at all (dataset does not open); the payload is the message.
pub const KIND_FATAL: u32 = 4;

/// [`Task::seq`] that tells a decoder to exit.
pub const SEQ_SHUTDOWN: u64 = u64::MAX;

/// Header of every message on `P/samples`.
#[derive(Debug, Clone, Copy, Default, PartialEq, ZeroCopySend)]
#[repr(C)]
pub struct SampleHeader {
    /// `KIND_*`.
    pub kind: u32,
    /// The decoder's slot (0..K).
    pub slot: u32,
    /// The decoder's incarnation in its slot (spawned: counts restarts; sidecar: its pid).
    pub generation: u32,
    pub pid: u32,
    /// The pool's request sequence number (yield order).
    pub seq: u64,
    /// Dataset index of the snippet.
    pub index: u64,
    /// The epoch the pool tagged the request with.
    pub epoch: u64,
    /// [`crate::DecodeConfig::digest`] of the decoder's configuration.
    pub config_digest: u64,
    /// Snippets in the decoder's dataset.
    pub dataset_len: u64,
    pub n_frames: u32,
    pub height: u32,
    pub width: u32,
    /// 1 when the payload ends with the target pyramid.
    pub pyramid: u32,
    /// Frame offsets, target first (`n_frames` used).
    pub offsets: [i32; MAX_FRAMES],
    /// Monodepth2's 4x4 K at the training size, row-major.
    pub k: [f32; 16],
    pub flipped: u32,
    pub has_jitter: u32,
    /// Brightness, contrast, saturation, hue factors of the colour jitter.
    pub jitter: [f32; 4],
    /// The jitter's application order (torchvision's `fn_idx`).
    pub jitter_order: [u32; 4],
    /// Payload bytes used.
    pub payload_bytes: u64,
    /// [`payload_checksum`] of the payload, 0 when not computed.
    pub checksum: u64,
    /// Time the decoder spent reading, decoding, resizing and augmenting (microseconds).
    pub decode_us: u64,
}

/// One assignment: decode snippet `index` for request `seq`.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, ZeroCopySend)]
#[repr(C)]
pub struct Task {
    pub seq: u64,
    pub index: u64,
    pub epoch: u64,
}

pub type IpcNode = Node<ipc::Service>;
pub type SamplesService = PortFactory<ipc::Service, [u8], SampleHeader>;
pub type SamplesPublisher = Publisher<ipc::Service, [u8], SampleHeader>;
pub type SamplesSubscriber = Subscriber<ipc::Service, [u8], SampleHeader>;
pub type TasksService = PortFactory<ipc::Service, Task, ()>;
pub type TasksPublisher = Publisher<ipc::Service, Task, ()>;
pub type TasksSubscriber = Subscriber<ipc::Service, Task, ()>;

pub fn samples_service_name(pool: &str) -> Result<ServiceName> {
    ServiceName::new(&format!("{pool}/samples"))
        .map_err(|e| ipc(format!("service name {pool}/samples"), e))
}

pub fn tasks_service_name(pool: &str, slot: u32) -> Result<ServiceName> {
    ServiceName::new(&format!("{pool}/tasks/{slot}"))
        .map_err(|e| ipc(format!("service name {pool}/tasks/{slot}"), e))
}

pub fn pool_node_name(pool: &str) -> String {
    format!("{pool}/pool")
}

pub fn decoder_node_name(pool: &str, slot: u32) -> String {
    format!("{pool}/decoder/{slot}")
}

/// A node with iceoryx2's signal handling off (the trainer keeps its own Ctrl-C handling).
pub fn create_node(name: &str) -> Result<IpcNode> {
    let node_name = NodeName::new(name).map_err(|e| ipc(format!("node name {name}"), e))?;
    NodeBuilder::new()
        .name(&node_name)
        .signal_handling_mode(SignalHandlingMode::Disabled)
        .create::<ipc::Service>()
        .map_err(|e| ipc(format!("node {name}"), e))
}

/// Quiet iceoryx2's own logger unless `IOX2_LOG_LEVEL` says otherwise.
pub fn init_ipc_logging() {
    iceoryx2::prelude::set_log_level_from_env_or(LogLevel::Error);
}

/// Process id and node id of every alive node called `name`, and whether a dead one exists.
pub fn find_nodes(name: &str) -> (Vec<(u32, iceoryx2::identifiers::UniqueNodeId)>, usize) {
    init_ipc_logging();
    let mut alive = Vec::new();
    let mut dead = 0;
    let _ = Node::<ipc::Service>::list(Config::global_config(), |state| {
        match &state {
            NodeState::Alive(view) => {
                if let Some(d) = view.details() {
                    if d.name().as_str() == name {
                        alive.push((d.process_id().value() as u32, *view.id()));
                    }
                }
            }
            NodeState::Dead(view) => {
                if let Some(d) = view.details() {
                    if d.name().as_str() == name {
                        dead += 1;
                    }
                }
            }
            _ => {}
        }
        CallbackProgression::Continue
    });
    (alive, dead)
}

/// Whether the node `id` is still alive.
pub fn node_alive(id: iceoryx2::identifiers::UniqueNodeId) -> bool {
    matches!(
        Node::<ipc::Service>::state_of(Config::global_config(), id),
        Ok(Some(NodeState::Alive(_)))
    )
}

/// A cheap 64-bit checksum of a payload (word-wise multiply-xor; for debugging, not security).
pub fn payload_checksum(bytes: &[u8]) -> u64 {
    let mut h = 0x9e37_79b9_7f4a_7c15u64 ^ bytes.len() as u64;
    let mut words = bytes.chunks_exact(8);
    for w in &mut words {
        let v = u64::from_le_bytes(w.try_into().unwrap());
        h = (h ^ v).wrapping_mul(0x100_0000_01b3).rotate_left(29);
    }
    for &b in words.remainder() {
        h = (h ^ b as u64).wrapping_mul(0x100_0000_01b3);
    }
    h | 1 // never 0 ("not computed")
}

/// Sizes the pool creates `P/samples` with; decoders open it with these as minimums.
#[derive(Debug, Clone, Copy)]
pub struct SamplesLimits {
    pub max_publishers: usize,
    pub buffer: usize,
}

pub fn create_samples_service(
    node: &IpcNode,
    pool: &str,
    limits: SamplesLimits,
) -> Result<SamplesService> {
    node.service_builder(&samples_service_name(pool)?)
        .publish_subscribe::<[u8]>()
        .user_header::<SampleHeader>()
        .payload_alignment(Alignment::new(PAYLOAD_ALIGNMENT).expect("a power of two"))
        .enable_safe_overflow(false)
        .history_size(0)
        .max_subscribers(2)
        .max_publishers(limits.max_publishers)
        .max_nodes(limits.max_publishers + 4)
        .subscriber_max_buffer_size(limits.buffer)
        .subscriber_max_borrowed_samples(limits.buffer)
        .create()
        .map_err(|e| {
            ipc(
                format!("creating service {pool}/samples (is another pool using this name?)"),
                e,
            )
        })
}

pub fn open_samples_service(node: &IpcNode, pool: &str) -> Result<Option<SamplesService>> {
    match node
        .service_builder(&samples_service_name(pool)?)
        .publish_subscribe::<[u8]>()
        .user_header::<SampleHeader>()
        .payload_alignment(Alignment::new(PAYLOAD_ALIGNMENT).expect("a power of two"))
        .enable_safe_overflow(false)
        .open()
    {
        Ok(s) => Ok(Some(s)),
        Err(
            iceoryx2::service::builder::publish_subscribe::PublishSubscribeOpenError::DoesNotExist,
        ) => Ok(None),
        Err(e) => Err(ipc(format!("opening service {pool}/samples"), e)),
    }
}

pub fn create_tasks_service(
    node: &IpcNode,
    pool: &str,
    slot: u32,
    window: usize,
) -> Result<TasksService> {
    node.service_builder(&tasks_service_name(pool, slot)?)
        .publish_subscribe::<Task>()
        .enable_safe_overflow(false)
        .history_size(0)
        .max_publishers(1)
        .max_subscribers(2)
        .max_nodes(4)
        .subscriber_max_buffer_size(window.max(1))
        .subscriber_max_borrowed_samples(1)
        .create()
        .map_err(|e| ipc(format!("creating service {pool}/tasks/{slot}"), e))
}

pub fn open_tasks_service(node: &IpcNode, pool: &str, slot: u32) -> Result<Option<TasksService>> {
    match node
        .service_builder(&tasks_service_name(pool, slot)?)
        .publish_subscribe::<Task>()
        .enable_safe_overflow(false)
        .open()
    {
        Ok(s) => Ok(Some(s)),
        Err(
            iceoryx2::service::builder::publish_subscribe::PublishSubscribeOpenError::DoesNotExist,
        ) => Ok(None),
        Err(e) => Err(ipc(format!("opening service {pool}/tasks/{slot}"), e)),
    }
}

/// Checks a pool name: non-empty, `[A-Za-z0-9_.-/]`, short enough for iceoryx2's names.
pub fn check_pool_name(name: &str) -> Result<()> {
    let ok = !name.is_empty()
        && name.len() <= 100
        && name
            .chars()
            .all(|c| c.is_ascii_alphanumeric() || matches!(c, '_' | '-' | '.' | '/'));
    if ok {
        Ok(())
    } else {
        Err(DecodeError::Config(format!(
            "pool name `{name}`: 1 to 100 characters of [A-Za-z0-9_.-/]"
        )))
    }
}
