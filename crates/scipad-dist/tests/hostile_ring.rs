//! Issue 11, hostile input to a worker's Collective (ring) service over real gRPC on
//! loopback: chunks of a bad length, another generation, another sender or a phase the ring
//! does not have are refused with a status naming the field and the expected value, and never
//! reach the reducer; a chunk whose length, step or offset does not match the segment the
//! receiver expects fails its all-reduce with an error naming the peer; a message above
//! RING_MAX_MESSAGE_BYTES is RESOURCE_EXHAUSTED; garbage bytes and a truncated HTTP/2 body
//! leave the server serving.

use std::io::Write;
use std::time::Duration;

use bytes::Bytes;
use scipad_dist::ring::{
    RingInbox, RingMember, RingPlace, RingReceivers, CHUNK_ELEMENTS, RING_MAX_MESSAGE_BYTES,
};
use scipad_dist::security::Security;
use scipad_proto::v1::collective_client::CollectiveClient;
use scipad_proto::v1::RingChunk;
use tokio_stream::wrappers::TcpListenerStream;
use tonic::transport::Channel;
use tonic::Code;

const GENERATION: u64 = 7;

/// A ring service on loopback that checks chunks for rank `rank` of `world`: its address and
/// its inbox's receiving end.
async fn server(rank: usize, world: usize) -> (String, RingReceivers) {
    let l = tokio::net::TcpListener::bind("127.0.0.1:0").await.unwrap();
    let addr = l.local_addr().unwrap().to_string();
    let (inbox, rx) = RingInbox::new();
    inbox.expect(GENERATION, world, rank, 1);
    tokio::spawn(
        scipad_dist::ring::server_builder()
            .add_service(inbox.into_service())
            .serve_with_incoming(TcpListenerStream::new(l)),
    );
    (addr, rx)
}

async fn member(rank: usize, peers: &[String], rx: RingReceivers) -> RingMember {
    let mut m = RingMember::connect(
        RingPlace {
            rank,
            world: peers.len(),
            generation: GENERATION,
            peers,
            stripes: 1,
        },
        rx,
        Duration::from_secs(10),
        &Security::insecure(),
    )
    .await
    .unwrap();
    m.receive_timeout = Duration::from_secs(5);
    m.first_receive_timeout = Duration::from_secs(5);
    m
}

/// A raw client, without the ring's own size limit on what it sends.
async fn raw(addr: &str) -> CollectiveClient<Channel> {
    CollectiveClient::connect(format!("http://{addr}"))
        .await
        .unwrap()
}

fn chunk(from_rank: u32, step: u64, phase: u32, offset: u64, elements: usize) -> RingChunk {
    RingChunk {
        generation: GENERATION,
        from_rank,
        step,
        phase,
        offset,
        data: Bytes::from(vec![0u8; elements * 4]),
        stripe: 0,
    }
}

/// Sends `chunks` as one Ring call: the status (or the acknowledged chunk count).
async fn send(
    c: &mut CollectiveClient<Channel>,
    chunks: Vec<RingChunk>,
) -> Result<u64, tonic::Status> {
    c.ring(tokio_stream::iter(chunks))
        .await
        .map(|r| r.into_inner().chunks)
}

fn assert_status(r: Result<u64, tonic::Status>, code: Code, needles: &[&str], case: &str) {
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

async fn sums_correctly(a: RingMember, b: RingMember, step: u64) {
    let ta = tokio::spawn(async move {
        let mut d: Vec<f32> = (0..1000).map(|i| i as f32).collect();
        a.all_reduce_sum(step, &mut d).await.map(|_| d)
    });
    let tb = tokio::spawn(async move {
        let mut d = vec![1.0f32; 1000];
        b.all_reduce_sum(step, &mut d).await.map(|_| d)
    });
    let (da, db) = (ta.await.unwrap().unwrap(), tb.await.unwrap().unwrap());
    assert_eq!(da, db);
    assert!(da.iter().enumerate().all(|(i, v)| *v == i as f32 + 1.0));
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn ring_service_refuses_malformed_chunks_and_stays_usable() {
    let (a0, rx0) = server(0, 2).await;
    let (a1, rx1) = server(1, 2).await;
    let peers = vec![a0, a1.clone()];
    let mut c = raw(&a1).await;
    let bytes = |n: usize| {
        let mut ch = chunk(0, 1, 0, 0, 0);
        ch.data = Bytes::from(vec![0u8; n]);
        ch
    };
    // Too short: no data, or not a whole float32.
    assert_status(
        send(&mut c, vec![bytes(0)]).await,
        Code::InvalidArgument,
        &["from rank 0", "0 bytes", "multiple of 4"],
        "empty",
    );
    assert_status(
        send(&mut c, vec![bytes(6)]).await,
        Code::InvalidArgument,
        &["6 bytes", "multiple of 4"],
        "6 bytes",
    );
    // Too long: more than one chunk of CHUNK_ELEMENTS (under the message limit).
    let long = CHUNK_ELEMENTS * 4 + 4;
    assert_status(
        send(&mut c, vec![bytes(long)]).await,
        Code::OutOfRange,
        &[
            &format!("{long} bytes"),
            &format!("at most {}", CHUNK_ELEMENTS * 4),
        ],
        "too long",
    );
    // A good chunk then a bad one in the same stream: the stream ends with the bad one's status.
    assert_status(
        send(&mut c, vec![chunk(0, 1, 0, 0, 10), bytes(7)]).await,
        Code::InvalidArgument,
        &["7 bytes"],
        "good then bad",
    );
    // Another generation, a rank claiming to be someone else's predecessor, a phase the ring of
    // two does not have.
    let mut g = chunk(0, 1, 0, 0, 10);
    g.generation = 6;
    assert_status(
        send(&mut c, vec![g]).await,
        Code::FailedPrecondition,
        &["generation 6", "generation 7"],
        "generation",
    );
    assert_status(
        send(&mut c, vec![chunk(1, 1, 0, 0, 10)]).await,
        Code::InvalidArgument,
        &["from_rank 1", "previous rank 0"],
        "from_rank",
    );
    assert_status(
        send(&mut c, vec![chunk(0, 1, 2, 0, 10)]).await,
        Code::OutOfRange,
        &["phase 2", "0..2"],
        "phase",
    );
    // A stripe the ring of one stripe does not have.
    let mut st = chunk(0, 1, 0, 0, 10);
    st.stripe = 1;
    assert_status(
        send(&mut c, vec![st]).await,
        Code::OutOfRange,
        &["stripe 1", "0..1"],
        "stripe",
    );
    // Only the one well-formed chunk reached the inbox; drain it, then the ring works.
    let first = rx1.try_recv(0).expect("the good chunk of the mixed stream");
    assert_eq!(first.data.len(), 40);
    assert!(
        rx1.try_recv(0).is_none(),
        "a refused chunk reached the inbox"
    );
    let m0 = member(0, &peers, rx0).await;
    let m1 = member(1, &peers, rx1).await;
    sums_correctly(m0, m1, 1).await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_chunk_that_does_not_fit_the_segment_fails_the_receiver_naming_the_peer() {
    // Rank 1 is real; "rank 0" is a raw client (its own service only absorbs rank 1's sends).
    let (a0, _rx0) = server(0, 2).await;
    let (a1, rx1) = server(1, 2).await;
    let peers = vec![a0, a1.clone()];
    let m1 = member(1, &peers, rx1).await;
    let mut c = raw(&a1).await;
    // Rank 1 receives segment 0 (elements 0..500 of 1000) in phase 0 of step 1.
    let cases = [
        (
            chunk(0, 1, 0, 0, 497),
            "data bytes 1988, expected 2000",
            "too short",
        ),
        (
            chunk(0, 1, 0, 0, 503),
            "data bytes 2012, expected 2000",
            "too long",
        ),
        (chunk(0, 2, 0, 0, 500), "step 2, expected 1", "a step ahead"),
        (
            chunk(0, 1, 1, 0, 500),
            "phase 1, expected 0",
            "out of order",
        ),
        (
            chunk(0, 1, 0, 5, 500),
            "offset 5, expected 0",
            "wrong offset",
        ),
        (
            chunk(0, 1, 0, 1 << 40, 500),
            "offset 1099511627776, expected 0",
            "offset past the end",
        ),
    ];
    for (bad, needle, case) in cases {
        assert_eq!(send(&mut c, vec![bad]).await.unwrap(), 1, "{case}");
        let started = std::time::Instant::now();
        let mut d = vec![1.0f32; 1000];
        let err = m1
            .all_reduce_sum(1, &mut d)
            .await
            .expect_err(case)
            .to_string();
        assert!(
            err.contains("unexpected ring chunk from rank 0") && err.contains(needle),
            "{case}: {err}"
        );
        assert!(
            started.elapsed() < Duration::from_secs(3),
            "{case}: took {:?}",
            started.elapsed()
        );
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn an_oversized_ring_message_is_resource_exhausted_and_the_server_keeps_serving() {
    let (a1, rx1) = server(1, 2).await;
    let mut c = raw(&a1).await;
    let mut big = chunk(0, 1, 0, 0, 0);
    big.data = Bytes::from(vec![0u8; RING_MAX_MESSAGE_BYTES + 1]);
    assert_status(
        send(&mut c, vec![big]).await,
        Code::ResourceExhausted,
        &["too large", &format!("limit is: {RING_MAX_MESSAGE_BYTES}")],
        "oversized",
    );
    // The same connection still serves a well-formed request.
    assert_eq!(send(&mut c, vec![chunk(0, 1, 0, 0, 10)]).await.unwrap(), 1);
    assert_eq!(rx1.try_recv(0).unwrap().data.len(), 40);
    // A fresh connection works too.
    let mut c2 = raw(&a1).await;
    assert_eq!(send(&mut c2, vec![chunk(0, 1, 0, 0, 3)]).await.unwrap(), 1);
}

/// An HTTP/2 connection by hand: the preface, empty SETTINGS, a HEADERS frame for
/// /scipad.v1.Collective/Ring, and DATA with `body` (END_STREAM when `end`).
fn http2_ring_call(body: &[u8], end: bool) -> Vec<u8> {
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
    let mut hpack = vec![0x83, 0x86]; // :method POST, :scheme http
    hpack.push(0x04); // :path, literal value
    lit(&mut hpack, "/scipad.v1.Collective/Ring");
    hpack.push(0x01); // :authority
    lit(&mut hpack, "localhost");
    hpack.extend_from_slice(&[0x0f, 0x10]); // content-type (static index 31)
    lit(&mut hpack, "application/grpc");
    hpack.push(0x00);
    lit(&mut hpack, "te");
    lit(&mut hpack, "trailers");
    let mut out = b"PRI * HTTP/2.0\r\n\r\nSM\r\n\r\n".to_vec();
    frame(&mut out, 0x4, 0, 0, &[]);
    frame(&mut out, 0x1, 0x4, 1, &hpack);
    frame(&mut out, 0x0, if end { 0x1 } else { 0 }, 1, body);
    out
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn garbage_and_truncated_http2_leave_the_ring_server_serving() {
    let (a1, rx1) = server(1, 2).await;
    let write_and_close = |bytes: Vec<u8>| {
        let mut s = std::net::TcpStream::connect(&a1).unwrap();
        let _ = s.write_all(&bytes);
        std::thread::sleep(Duration::from_millis(50));
        drop(s);
    };
    // Control: the hand-made HTTP/2 reaches the service. A RingChunk {generation 7, step 1,
    // 10 zero floats}, protobuf-encoded by hand, behind its 5-byte gRPC prefix.
    let mut good = vec![0x08, 0x07, 0x18, 0x01, 0x32, 40];
    good.extend_from_slice(&[0u8; 40]);
    let mut framed = vec![0u8, 0, 0, 0, good.len() as u8];
    framed.extend_from_slice(&good);
    write_and_close(http2_ring_call(&framed, true));
    let mut got = None;
    for _ in 0..100 {
        if let Some(c) = rx1.try_recv(0) {
            got = Some(c);
            break;
        }
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
    let got = got.expect("the hand-made HTTP/2 call never reached the ring service");
    assert_eq!((got.generation, got.step, got.data.len()), (7, 1, 40));
    // Not HTTP/2 at all.
    write_and_close(b"GET / HTTP/1.1\r\nHost: x\r\n\r\n\x00\xff\xfe garbage".to_vec());
    write_and_close(
        (0..4096u32)
            .map(|i| (i.wrapping_mul(2654435761) >> 24) as u8)
            .collect(),
    );
    // A gRPC frame whose length prefix (1000 bytes) exceeds the 10 bytes sent, ended; the same
    // cut off by closing the connection; a prefix of 4 GiB - 1 (above the limit).
    let mut short = vec![0u8, 0, 0, 0x03, 0xe8];
    short.extend_from_slice(&[0u8; 10]);
    write_and_close(http2_ring_call(&short, true));
    write_and_close(http2_ring_call(&short, false));
    let mut huge = vec![0u8, 0xff, 0xff, 0xff, 0xff];
    huge.extend_from_slice(&[0u8; 10]);
    write_and_close(http2_ring_call(&huge, true));
    // A prefix with an invalid compression flag.
    write_and_close(http2_ring_call(&[7u8, 0, 0, 0, 1, 0], true));
    tokio::time::sleep(Duration::from_millis(100)).await;
    assert!(
        rx1.try_recv(0).is_none(),
        "a broken message reached the inbox"
    );
    // Still serving a well-formed request.
    let mut c = raw(&a1).await;
    assert_eq!(send(&mut c, vec![chunk(0, 1, 0, 0, 10)]).await.unwrap(), 1);
    assert_eq!(rx1.try_recv(0).unwrap().data.len(), 40);
}
