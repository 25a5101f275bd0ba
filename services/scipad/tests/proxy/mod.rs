//! A fault-injecting TCP proxy on loopback for the reliability tests: no privileges, no
//! `tc`/`iptables`. It forwards `127.0.0.1:<port>` to a target and, on command, holds the
//! traffic (a partition: bytes stop flowing both ways, connections stay open), resets
//! every connection it carries, or impairs it: latency, and loss as TCP shows it to the
//! application (a lost segment is retransmitted after a timeout, and everything behind it
//! waits: head-of-line blocking), with writes split at random points.

use std::io::{Read, Write};
use std::net::{Shutdown, TcpListener, TcpStream};
use std::sync::atomic::{AtomicU64, AtomicU8, Ordering};
use std::sync::{mpsc, Arc, Mutex};
use std::thread;
use std::time::{Duration, Instant};

const PASS: u8 = 0;
const HOLD: u8 = 1;

pub struct FaultProxy {
    pub port: u16,
    mode: Arc<AtomicU8>,
    /// Reads that arrived while holding: traffic the partition is keeping back.
    held: Arc<AtomicU64>,
    open: Arc<Mutex<Vec<TcpStream>>>,
    impairment: Arc<Mutex<Impairment>>,
    tally: Arc<Tally>,
}

/// How a healthy but bad network treats the bytes: each read from one side is delivered
/// `latency` later; with probability `loss` it is "lost" and arrives `retransmit` later
/// still, holding back everything after it. Draws come from `seed` (one stream per
/// connection direction), so a failing run can be replayed.
#[derive(Clone, Copy, Debug, Default)]
pub struct Impairment {
    pub latency: Duration,
    pub loss: f64,
    pub retransmit: Duration,
    pub seed: u64,
}

/// Counts of what the impairment did, for the test to assert that it did something.
#[derive(Default)]
struct Tally {
    chunks: AtomicU64,
    lost: AtomicU64,
}

impl FaultProxy {
    /// Forwards a free loopback port to `target` (`host:port`).
    pub fn start(target: String) -> FaultProxy {
        let listener = TcpListener::bind("127.0.0.1:0").unwrap();
        let port = listener.local_addr().unwrap().port();
        let proxy = FaultProxy {
            port,
            mode: Arc::new(AtomicU8::new(PASS)),
            held: Arc::new(AtomicU64::new(0)),
            open: Arc::new(Mutex::new(Vec::new())),
            impairment: Arc::new(Mutex::new(Impairment::default())),
            tally: Arc::new(Tally::default()),
        };
        let (mode, held, open) = (proxy.mode.clone(), proxy.held.clone(), proxy.open.clone());
        let (impairment, tally) = (proxy.impairment.clone(), proxy.tally.clone());
        thread::spawn(move || {
            for (connection, client) in listener.incoming().enumerate() {
                let Ok(client) = client else { continue };
                // The target may not be up yet (a worker's port given before it listens):
                // retry briefly, then drop the client as a refused connection would.
                let mut server = None;
                for _ in 0..100 {
                    if let Ok(s) = TcpStream::connect(&target) {
                        server = Some(s);
                        break;
                    }
                    thread::sleep(Duration::from_millis(50));
                }
                let Some(server) = server else { continue };
                let _ = client.set_nodelay(true);
                let _ = server.set_nodelay(true);
                {
                    let mut o = open.lock().unwrap();
                    o.push(client.try_clone().unwrap());
                    o.push(server.try_clone().unwrap());
                }
                for (direction, (from, to)) in [
                    (client.try_clone().unwrap(), server.try_clone().unwrap()),
                    (server, client),
                ]
                .into_iter()
                .enumerate()
                {
                    let link = Link {
                        mode: mode.clone(),
                        held: held.clone(),
                        impairment: impairment.clone(),
                        tally: tally.clone(),
                        stream: (connection * 2 + direction) as u64,
                    };
                    thread::spawn(move || link.copy(from, to));
                }
            }
        });
        proxy
    }

    pub fn address(&self) -> String {
        format!("127.0.0.1:{}", self.port)
    }

    /// A partition: no byte passes either way until [`FaultProxy::heal`].
    pub fn hold(&self) {
        self.mode.store(HOLD, Ordering::SeqCst);
    }

    /// Reads kept back by [`FaultProxy::hold`] so far.
    pub fn held(&self) -> u64 {
        self.held.load(Ordering::SeqCst)
    }

    pub fn heal(&self) {
        self.mode.store(PASS, Ordering::SeqCst);
    }

    /// Impairs every connection from now on (the seed applies to connections opened later).
    pub fn impair(&self, impairment: Impairment) {
        *self.impairment.lock().unwrap() = impairment;
    }

    /// (chunks forwarded, chunks "lost" and retransmitted) so far.
    pub fn tally(&self) -> (u64, u64) {
        (
            self.tally.chunks.load(Ordering::SeqCst),
            self.tally.lost.load(Ordering::SeqCst),
        )
    }

    /// Resets every connection carried so far (both ends see the stream break); new
    /// connections are forwarded as before.
    pub fn reset(&self) {
        for s in self.open.lock().unwrap().drain(..) {
            let _ = s.shutdown(Shutdown::Both);
        }
    }
}

/// One direction of one connection.
struct Link {
    mode: Arc<AtomicU8>,
    held: Arc<AtomicU64>,
    impairment: Arc<Mutex<Impairment>>,
    tally: Arc<Tally>,
    stream: u64,
}

impl Link {
    /// Reads `from` and hands each chunk, stamped with when it may arrive, to a writer
    /// thread: latency delays bytes without capping throughput, as a long link does.
    fn copy(self, mut from: TcpStream, to: TcpStream) {
        let (tx, rx) = mpsc::channel::<(Instant, Vec<u8>)>();
        let seed = self.impairment.lock().unwrap().seed;
        let mut rng = SplitMix(seed ^ self.stream.wrapping_mul(0x9E37_79B9_7F4A_7C15));
        let writer = {
            let mut to = to.try_clone().unwrap();
            let mut splits = SplitMix(rng.next());
            thread::spawn(move || {
                for (due, bytes) in rx {
                    let now = Instant::now();
                    if due > now {
                        thread::sleep(due - now);
                    }
                    // Split each write at a random point: the peer's framing must not
                    // depend on how TCP segments the stream.
                    let cut = if bytes.len() > 1 {
                        1 + (splits.next() as usize) % (bytes.len() - 1)
                    } else {
                        bytes.len()
                    };
                    if to.write_all(&bytes[..cut]).is_err() || to.write_all(&bytes[cut..]).is_err()
                    {
                        break;
                    }
                }
                let _ = to.shutdown(Shutdown::Both);
            })
        };
        let mut buf = vec![0u8; 64 << 10];
        let mut last_due = Instant::now();
        loop {
            let n = match from.read(&mut buf) {
                Ok(0) | Err(_) => break,
                Ok(n) => n,
            };
            if self.mode.load(Ordering::SeqCst) == HOLD {
                self.held.fetch_add(1, Ordering::SeqCst);
                while self.mode.load(Ordering::SeqCst) == HOLD {
                    thread::sleep(Duration::from_millis(10));
                }
            }
            let imp = *self.impairment.lock().unwrap();
            let mut due = Instant::now() + imp.latency;
            self.tally.chunks.fetch_add(1, Ordering::SeqCst);
            if imp.loss > 0.0 && rng.unit() < imp.loss {
                self.tally.lost.fetch_add(1, Ordering::SeqCst);
                due += imp.retransmit;
            }
            // In order: a chunk never overtakes a retransmitted one before it.
            due = due.max(last_due);
            last_due = due;
            if tx.send((due, buf[..n].to_vec())).is_err() {
                break;
            }
        }
        drop(tx);
        let _ = writer.join();
        let _ = from.shutdown(Shutdown::Both);
    }
}

/// SplitMix64: a seeded stream of draws, enough for fault schedules.
struct SplitMix(u64);

impl SplitMix {
    fn next(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^ (z >> 31)
    }

    /// Uniform in [0, 1).
    fn unit(&mut self) -> f64 {
        (self.next() >> 11) as f64 / (1u64 << 53) as f64
    }
}
