//! Ring all-reduce bandwidth over loopback gRPC, next to raw loopback TCP.
//!
//! cargo bench -p scipad-dist --bench allreduce -- [--reps 5] [--stripes 1,4]
//!   [--runtimes shared,per-member,per-member-4] [--json FILE]
//!
//! For the SCIPaD model's gradient (27.0 M float32, 108 MB) and a ResNet-18-sized one
//! (11.7 M, 47 MB), with 2 and 4 ring members in this process (each with its own gRPC
//! server and client on 127.0.0.1). Bus bandwidth is NCCL's definition:
//! bytes × 2(N−1)/N / time, comparable with one link's bandwidth. Raw TCP: one std
//! TcpStream pair on loopback moving 1 GiB in 1 MiB writes; and a raw TCP ring: the same
//! per-rank traffic between N threads over plain sockets (what the cores allow with N
//! members sharing them).

use std::io::{Read, Write};
use std::time::{Duration, Instant};

use scipad_dist::ring::{RingInbox, RingMember, RingPlace, RingReceivers};
use tokio_stream::wrappers::TcpListenerStream;

fn arg<T: std::str::FromStr>(name: &str, default: T) -> T {
    let args: Vec<String> = std::env::args().collect();
    args.iter()
        .position(|a| a == name)
        .and_then(|i| args.get(i + 1))
        .and_then(|v| v.parse().ok())
        .unwrap_or(default)
}

fn raw_tcp_gbps() -> f64 {
    let listener = std::net::TcpListener::bind("127.0.0.1:0").unwrap();
    let addr = listener.local_addr().unwrap();
    let total: usize = 1 << 30;
    let reader = std::thread::spawn(move || {
        let (mut s, _) = listener.accept().unwrap();
        let mut buf = vec![0u8; 1 << 20];
        let mut got = 0;
        while got < total {
            let n = s.read(&mut buf).unwrap();
            assert!(n > 0);
            got += n;
        }
    });
    let mut s = std::net::TcpStream::connect(addr).unwrap();
    s.set_nodelay(true).unwrap();
    let buf = vec![1u8; 1 << 20];
    let t = Instant::now();
    for _ in 0..(total >> 20) {
        s.write_all(&buf).unwrap();
    }
    reader.join().unwrap();
    total as f64 / t.elapsed().as_secs_f64() / 1e9
}

/// The same ring traffic over plain loopback TCP, no gRPC and no arithmetic: `world` threads,
/// each writing 2(N−1)/N of `bytes` to the next while a reader drains the previous. The
/// upper bound for any ring all-reduce on this machine with `world` members sharing its cores.
fn raw_tcp_ring_bus_gbps(world: usize, bytes: usize) -> f64 {
    let per_rank = bytes * 2 * (world - 1) / world;
    let listeners: Vec<_> = (0..world)
        .map(|_| std::net::TcpListener::bind("127.0.0.1:0").unwrap())
        .collect();
    let addrs: Vec<_> = listeners.iter().map(|l| l.local_addr().unwrap()).collect();
    let readers: Vec<_> = listeners
        .into_iter()
        .map(|l| {
            std::thread::spawn(move || {
                let (mut s, _) = l.accept().unwrap();
                let mut buf = vec![0u8; 1 << 20];
                let mut got = 0;
                while got < per_rank {
                    let n = s.read(&mut buf).unwrap();
                    assert!(n > 0);
                    got += n;
                }
            })
        })
        .collect();
    let t = Instant::now();
    let writers: Vec<_> = (0..world)
        .map(|r| {
            let to = addrs[(r + 1) % world];
            std::thread::spawn(move || {
                let mut s = std::net::TcpStream::connect(to).unwrap();
                s.set_nodelay(true).unwrap();
                let buf = vec![1u8; 1 << 20];
                let mut sent = 0;
                while sent < per_rank {
                    let n = (per_rank - sent).min(buf.len());
                    s.write_all(&buf[..n]).unwrap();
                    sent += n;
                }
            })
        })
        .collect();
    for w in writers {
        w.join().unwrap();
    }
    for r in readers {
        r.join().unwrap();
    }
    per_rank as f64 / t.elapsed().as_secs_f64() / 1e9
}

async fn ring(world: usize, stripes: usize) -> Vec<RingMember> {
    let mut listeners = Vec::new();
    let mut peers = Vec::new();
    for _ in 0..world {
        let l = tokio::net::TcpListener::bind("127.0.0.1:0").await.unwrap();
        peers.push(l.local_addr().unwrap().to_string());
        listeners.push(l);
    }
    let mut rxs = Vec::new();
    for l in listeners {
        let (inbox, rx) = RingInbox::new();
        tokio::spawn(
            scipad_dist::ring::server_builder()
                .add_service(inbox.into_service())
                .serve_with_incoming(TcpListenerStream::new(l)),
        );
        rxs.push(rx);
    }
    let mut members = Vec::new();
    for (rank, rx) in rxs.into_iter().enumerate() {
        members.push(join(rank, &peers, stripes, rx).await);
    }
    members
}

/// Rank `rank`'s member of the ring over `peers` (loopback, no TLS).
async fn join(rank: usize, peers: &[String], stripes: usize, rx: RingReceivers) -> RingMember {
    let place = RingPlace {
        rank,
        world: peers.len(),
        generation: 1,
        peers,
        stripes,
    };
    let security = scipad_dist::security::Security::insecure();
    RingMember::connect(place, rx, Duration::from_secs(10), &security)
        .await
        .unwrap()
}

/// One member's seconds for each of `reps` all-reduces of `len` floats, after one warm-up.
async fn time_member(m: RingMember, len: usize, reps: usize) -> Vec<f64> {
    let mut data = vec![0.5f32; len];
    let mut times = Vec::new();
    for step in 0..=reps as u64 {
        let t = Instant::now();
        m.all_reduce_sum(step, &mut data).await.unwrap();
        if step > 0 {
            times.push(t.elapsed().as_secs_f64());
        }
    }
    times
}

/// The mean over repetitions of the slowest member's time: an all-reduce ends when its last
/// member's does.
fn mean_of_slowest(per_member: impl IntoIterator<Item = Vec<f64>>, reps: usize) -> f64 {
    let mut worst = vec![0.0f64; reps];
    for times in per_member {
        for (w, x) in worst.iter_mut().zip(times) {
            *w = w.max(x);
        }
    }
    worst.iter().sum::<f64>() / reps as f64
}

/// Mean seconds per all-reduce of `len` floats over `reps` repetitions (after one warm-up),
/// each link striped over `stripes` HTTP/2 connections (`scipad-coord --ring-stripes`).
async fn time_all_reduce(world: usize, len: usize, reps: usize, stripes: usize) -> f64 {
    let tasks: Vec<_> = ring(world, stripes)
        .await
        .into_iter()
        .map(|m| tokio::spawn(time_member(m, len, reps)))
        .collect();
    let mut per_member = Vec::new();
    for t in tasks {
        per_member.push(t.await.unwrap());
    }
    mean_of_slowest(per_member, reps)
}

/// The same as [`time_all_reduce`], but each member on a runtime of its own with `threads`
/// worker threads (a `scipad-worker` process has 2, `run_worker`), driven from a thread of
/// its own as the worker's trainer thread drives it: the members' gRPC tasks do not share
/// one scheduler, as they do not across machines.
fn time_all_reduce_per_member(
    world: usize,
    len: usize,
    reps: usize,
    stripes: usize,
    threads: usize,
) -> f64 {
    let runtimes: Vec<_> = (0..world)
        .map(|_| {
            tokio::runtime::Builder::new_multi_thread()
                .worker_threads(threads)
                .enable_all()
                .build()
                .unwrap()
        })
        .collect();
    let mut peers = Vec::new();
    let mut inboxes = Vec::new();
    for rt in &runtimes {
        let (address, rx) = rt.block_on(async {
            let l = tokio::net::TcpListener::bind("127.0.0.1:0").await.unwrap();
            let address = l.local_addr().unwrap().to_string();
            let (inbox, rx) = RingInbox::new();
            tokio::spawn(
                scipad_dist::ring::server_builder()
                    .add_service(inbox.into_service())
                    .serve_with_incoming(TcpListenerStream::new(l)),
            );
            (address, rx)
        });
        peers.push(address);
        inboxes.push(rx);
    }
    let threads: Vec<_> = runtimes
        .iter()
        .zip(inboxes)
        .enumerate()
        .map(|(rank, (rt, rx))| {
            let (handle, peers) = (rt.handle().clone(), peers.clone());
            std::thread::spawn(move || {
                handle.block_on(async move {
                    let m = join(rank, &peers, stripes, rx).await;
                    time_member(m, len, reps).await
                })
            })
        })
        .collect();
    mean_of_slowest(threads.into_iter().map(|t| t.join().unwrap()), reps)
}

fn main() {
    let reps: usize = arg("--reps", 5);
    let json: String = arg("--json", String::new());
    // `--stripes 1,4`: each row again with every link striped over that many connections.
    let stripes: Vec<usize> = arg("--stripes", "1".to_string())
        .split(',')
        .map(|v| v.parse().expect("--stripes: comma-separated counts"))
        .collect();
    // `--runtimes shared,per-member,per-member-4`: all members on this process's one runtime
    // (its threads = the cores: None), or each on its own runtime of 2 threads like a
    // scipad-worker process (`per-member`), or of N (`per-member-N`).
    let runtimes: Vec<Option<usize>> = arg("--runtimes", "shared".to_string())
        .split(',')
        .map(|v| match v {
            "shared" => None,
            "per-member" => Some(2),
            _ => Some(
                v.strip_prefix("per-member-")
                    .and_then(|n| n.parse().ok())
                    .filter(|&n| n > 0)
                    .unwrap_or_else(|| {
                        panic!("--runtimes: shared, per-member or per-member-N, not {v}")
                    }),
            ),
        })
        .collect();
    let tcp = raw_tcp_gbps();
    println!("raw loopback TCP (1 stream, 1 MiB writes): {tcp:.2} GB/s");
    let rt = tokio::runtime::Builder::new_multi_thread()
        .enable_all()
        .build()
        .unwrap();
    let mut rows = Vec::new();
    for (name, len) in [
        ("scipad gradient 27.0 M", 27_000_000usize),
        ("resnet-18-sized 11.7 M", 11_700_000),
    ] {
        let mut cases = Vec::new();
        for world in [2usize, 4] {
            for &s in &stripes {
                for &r in &runtimes {
                    cases.push((world, s, r));
                }
            }
        }
        for (world, stripes, threads) in cases {
            let (secs, runtime) = match threads {
                None => (
                    rt.block_on(time_all_reduce(world, len, reps, stripes)),
                    "shared".to_string(),
                ),
                Some(t) => (
                    time_all_reduce_per_member(world, len, reps, stripes, t),
                    format!("per-member-{t}"),
                ),
            };
            let bytes = (len * 4) as f64;
            let bus = bytes * 2.0 * (world - 1) as f64 / world as f64 / secs / 1e9;
            let raw_ring = raw_tcp_ring_bus_gbps(world, len * 4);
            println!(
                "{name:>24} ({:.0} MB) world {world}, {stripes} stripe(s), {runtime} runtime: {:.1} ms/all-reduce, bus bandwidth {bus:.2} GB/s \
                 = {:.0} % of raw TCP, {:.0} % of a raw TCP ring ({raw_ring:.2} GB/s)",
                bytes / 1e6,
                secs * 1e3,
                100.0 * bus / tcp,
                100.0 * bus / raw_ring
            );
            rows.push(serde_json::json!({
                "buffer": name, "megabytes": bytes / 1e6, "world": world, "stripes": stripes, "runtime": runtime, "ms": secs * 1e3,
                "bus_gbps": bus, "fraction_of_tcp": bus / tcp,
                "raw_tcp_ring_bus_gbps": raw_ring, "fraction_of_raw_ring": bus / raw_ring,
            }));
        }
    }
    if !json.is_empty() {
        let doc = serde_json::json!({"raw_tcp_gbps": tcp, "reps": reps, "rows": rows});
        std::fs::write(&json, serde_json::to_vec_pretty(&doc).unwrap()).unwrap();
    }
}
