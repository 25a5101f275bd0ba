//! A fault-injecting TCP proxy on loopback for the reliability tests: no privileges, no
//! `tc`/`iptables`. It forwards `127.0.0.1:<port>` to a target and, on command, holds the
//! traffic (a partition: bytes stop flowing both ways, connections stay open) or resets
//! every connection it carries.

use std::io::{Read, Write};
use std::net::{Shutdown, TcpListener, TcpStream};
use std::sync::atomic::{AtomicU64, AtomicU8, Ordering};
use std::sync::{Arc, Mutex};
use std::thread;
use std::time::Duration;

const PASS: u8 = 0;
const HOLD: u8 = 1;

pub struct FaultProxy {
    pub port: u16,
    mode: Arc<AtomicU8>,
    /// Reads that arrived while holding: traffic the partition is keeping back.
    held: Arc<AtomicU64>,
    open: Arc<Mutex<Vec<TcpStream>>>,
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
        };
        let (mode, held, open) = (proxy.mode.clone(), proxy.held.clone(), proxy.open.clone());
        thread::spawn(move || {
            for client in listener.incoming() {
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
                for (from, to) in [
                    (client.try_clone().unwrap(), server.try_clone().unwrap()),
                    (server, client),
                ] {
                    let (mode, held) = (mode.clone(), held.clone());
                    thread::spawn(move || copy(from, to, &mode, &held));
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

    /// Resets every connection carried so far (both ends see the stream break); new
    /// connections are forwarded as before.
    pub fn reset(&self) {
        for s in self.open.lock().unwrap().drain(..) {
            let _ = s.shutdown(Shutdown::Both);
        }
    }
}

fn copy(mut from: TcpStream, mut to: TcpStream, mode: &AtomicU8, held: &AtomicU64) {
    let mut buf = vec![0u8; 64 << 10];
    loop {
        let n = match from.read(&mut buf) {
            Ok(0) | Err(_) => break,
            Ok(n) => n,
        };
        if mode.load(Ordering::SeqCst) == HOLD {
            held.fetch_add(1, Ordering::SeqCst);
            while mode.load(Ordering::SeqCst) == HOLD {
                thread::sleep(Duration::from_millis(10));
            }
        }
        if to.write_all(&buf[..n]).is_err() {
            break;
        }
    }
    let _ = to.shutdown(Shutdown::Both);
    let _ = from.shutdown(Shutdown::Both);
}
