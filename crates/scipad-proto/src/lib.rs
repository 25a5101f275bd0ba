//! scipad's gRPC API: the generated messages, clients and servers of `proto/scipad/v1`.

/// Version 1 of the API (package `scipad.v1`).
pub mod v1 {
    tonic::include_proto!("scipad.v1");
}

/// The protocol version a worker sends in `JoinRequest`; the coordinator refuses others.
pub const PROTOCOL_VERSION: u32 = 1;

/// gRPC message size limit on both sides: above tonic's 4 MiB default, for weight and
/// gradient chunks with headroom.
pub const MAX_MESSAGE_BYTES: usize = 64 << 20;
