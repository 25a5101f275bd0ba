//! Issue 11, hostile input to a real `scipad-coord` process on loopback, from a raw tonic
//! client that joins as the only worker: out-of-order and wrong-generation requests (a commit
//! of a step that was never leased, a commit for a step ahead, a lease for step 0, a rank
//! outside the world, a heartbeat of another generation) get a clear status naming the field
//! and the expected value; a message above the 64 MiB decoding limit is refused before it is
//! buffered; garbage bytes and a truncated gRPC body on the port leave the coordinator
//! serving, and the run then leases and commits its first step.

mod observe;

use std::io::Write;
use std::path::Path;
use std::time::Duration;

use observe::*;
use scipad_proto::v1::coordinator_client::CoordinatorClient;
use scipad_proto::v1::*;
use scipad_proto::MAX_MESSAGE_BYTES;
use tonic::transport::{Channel, Endpoint};
use tonic::Code;

const COORD: &str = env!("CARGO_BIN_EXE_scipad-coord");
const LIMIT: Duration = Duration::from_secs(120);

fn coordinator(d: &Path, addr: &str) -> Proc {
    let mut args: Vec<String> = TINY.iter().map(|s| s.to_string()).collect();
    for a in [
        "--listen",
        addr,
        "--workers",
        "1",
        "--data",
        "synth",
        "--store",
        "store",
        "--max-steps",
        "2",
        "--set",
        "optim.batch_size=1",
        "--set",
        "run.name=hostile",
        "--join-timeout",
        "240",
        "--insecure",
    ] {
        args.push(a.to_string());
    }
    let p = Proc::start("coordinator", COORD, &args, d);
    wait_for(
        LIMIT,
        || format!("the coordinator to listen:\n{}", p.output()),
        || {
            let lines = p.stdout.lock().unwrap();
            lines
                .iter()
                .any(|l| l.starts_with("scipad-coord: listening on"))
                .then_some(())
        },
    );
    p
}

async fn channel(addr: &str) -> Channel {
    let e = Endpoint::from_shared(format!("http://{addr}")).unwrap();
    for _ in 0..600 {
        if let Ok(ch) = e.connect().await {
            return ch;
        }
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
    panic!("{addr} never accepted a connection");
}

fn assert_status<T: std::fmt::Debug>(
    r: Result<tonic::Response<T>, tonic::Status>,
    code: Code,
    needles: &[&str],
    case: &str,
) {
    let s = r.expect_err(case);
    assert_eq!(s.code(), code, "{case}: {}", s.message());
    for n in needles {
        assert!(
            s.message().contains(n),
            "{case}: {:?} lacks {n:?}",
            s.message()
        );
    }
}

fn write_and_close(addr: &str, bytes: &[u8]) {
    let mut s = std::net::TcpStream::connect(addr).unwrap();
    let _ = s.write_all(bytes);
    std::thread::sleep(Duration::from_millis(50));
}

/// An HTTP/2 call to /scipad.v1.Coordinator/Heartbeat by hand whose gRPC length prefix says
/// 1000 bytes but 10 follow, then END_STREAM (`end`) or just the connection closing.
fn truncated_call(end: bool) -> Vec<u8> {
    fn frame(out: &mut Vec<u8>, kind: u8, flags: u8, stream: u32, payload: &[u8]) {
        let n = payload.len() as u32;
        out.extend_from_slice(&[(n >> 16) as u8, (n >> 8) as u8, n as u8, kind, flags]);
        out.extend_from_slice(&stream.to_be_bytes());
        out.extend_from_slice(payload);
    }
    let lit = |out: &mut Vec<u8>, s: &str| {
        out.push(s.len() as u8);
        out.extend_from_slice(s.as_bytes());
    };
    let mut hpack = vec![0x83, 0x86, 0x04];
    lit(&mut hpack, "/scipad.v1.Coordinator/Heartbeat");
    hpack.push(0x01);
    lit(&mut hpack, "localhost");
    hpack.extend_from_slice(&[0x0f, 0x10]);
    lit(&mut hpack, "application/grpc");
    hpack.push(0x00);
    lit(&mut hpack, "te");
    lit(&mut hpack, "trailers");
    let mut body = vec![0u8, 0, 0, 0x03, 0xe8];
    body.extend_from_slice(&[0x08; 10]);
    let mut out = b"PRI * HTTP/2.0\r\n\r\nSM\r\n\r\n".to_vec();
    frame(&mut out, 0x4, 0, 0, &[]);
    frame(&mut out, 0x1, 0x4, 1, &hpack);
    frame(&mut out, 0x0, if end { 0x1 } else { 0 }, 1, &body);
    out
}

#[test]
fn the_coordinator_refuses_hostile_requests_clearly_and_keeps_serving() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    synth(d, 1, 6);
    let addr = format!("127.0.0.1:{}", free_port());
    let coord = coordinator(d, &addr);
    let rt = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
        .unwrap();
    rt.block_on(async {
        let mut c = CoordinatorClient::new(channel(&addr).await)
            .max_decoding_message_size(MAX_MESSAGE_BYTES);
        let joined = c
            .join(JoinRequest {
                protocol_version: scipad_proto::PROTOCOL_VERSION,
                code_version: scipad_dist::CODE_VERSION.to_string(),
                requested_rank: -1,
                collective_address: "127.0.0.1:1".into(),
                ..Default::default()
            })
            .await
            .unwrap()
            .into_inner();
        let g = joined.generation;
        let commit = |step: u64, generation: u64| CommitRequest {
            generation,
            rank: 0,
            step,
            ..Default::default()
        };
        // Out of order: a step ahead, a step never leased, a lease for step 0.
        assert_status(
            c.commit(commit(5, g)).await,
            Code::FailedPrecondition,
            &["rank 0 commits step 5", "the next step is 1"],
            "commit ahead",
        );
        assert_status(
            c.commit(commit(1, g)).await,
            Code::FailedPrecondition,
            &["commits step 1 without the lease of its data rank 0"],
            "commit never leased",
        );
        assert_status(
            c.lease(LeaseRequest {
                generation: g,
                rank: 0,
                step: 0,
                data_rank: None,
            })
            .await,
            Code::InvalidArgument,
            &["step 0", "count from 1"],
            "lease step 0",
        );
        // Another generation, a rank outside the world.
        assert_status(
            c.commit(commit(1, g + 1)).await,
            Code::FailedPrecondition,
            &[&format!("generation {}", g + 1), &format!("generation {g}")],
            "commit of another generation",
        );
        assert_status(
            c.lease(LeaseRequest {
                generation: g,
                rank: 3,
                step: 1,
                data_rank: None,
            })
            .await,
            Code::InvalidArgument,
            &["rank 3", "world of 1"],
            "lease for rank 3",
        );
        // Someone else's data: a data rank this worker does not compute.
        assert_status(
            c.lease(LeaseRequest {
                generation: g,
                rank: 0,
                step: 1,
                data_rank: Some(2),
            })
            .await,
            Code::InvalidArgument,
            &["rank 0", "data rank 2", "not one of its data ranks [0]"],
            "lease of another data rank",
        );
        assert_status(
            c.heartbeat(HeartbeatRequest {
                generation: g + 9,
                rank: 0,
                step: 0,
            })
            .await,
            Code::FailedPrecondition,
            &[
                &format!("generation {}", g + 9),
                &format!("the run's generation {g}"),
            ],
            "heartbeat of another generation",
        );
        // Above the decoding limit: refused from the length prefix (tonic's OUT_OF_RANGE,
        // naming the size and the limit), not buffered.
        let mut big = commit(1, g);
        big.parameter_checksum = Some("x".repeat(MAX_MESSAGE_BYTES + 1));
        assert_status(
            c.commit(big).await,
            Code::OutOfRange,
            &["too large", &format!("limit is: {MAX_MESSAGE_BYTES}")],
            "oversized commit",
        );
        // Garbage and truncated bodies on the port.
        write_and_close(&addr, b"GET / HTTP/1.1\r\nHost: x\r\n\r\n\x00\xff garbage");
        write_and_close(&addr, &truncated_call(true));
        write_and_close(&addr, &truncated_call(false));
        // Still serving, and the run goes on: heartbeat, lease and commit step 1.
        let hb = c
            .heartbeat(HeartbeatRequest {
                generation: g,
                rank: 0,
                step: 0,
            })
            .await
            .unwrap()
            .into_inner();
        assert!(hb.running, "{}", hb.error);
        let lease = c
            .lease(LeaseRequest {
                generation: g,
                rank: 0,
                step: 1,
                data_rank: None,
            })
            .await
            .unwrap()
            .into_inner();
        assert!(!lease.done && !lease.snippets.is_empty());
        let reply = c.commit(commit(1, g)).await.unwrap().into_inner();
        assert_eq!(reply.committed_step, 1);
    });
    drop(coord);
}
