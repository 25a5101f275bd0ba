//! Shared by the observability tests (metrics.rs, status_page.rs, quickstart*.rs): real
//! processes on loopback, plain HTTP/1.1 requests, and waiting with deadlines; the browser
//! in `browser`, the quickstart's runs in `quickstart`.

#![allow(dead_code)]

pub mod browser;
pub mod quickstart;

use std::io::{BufRead, BufReader, Read, Write};
use std::net::SocketAddr;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use scipad_synth::{generate, SynthOptions};
use scipad_telemetry::exposition::{parse, Exposition};

/// The tiny run of the distributed tests: the tiny model at 64×192 on the synthetic set.
pub const TINY: [&str; 10] = [
    "--set",
    "model.size=tiny",
    "--set",
    "data.height=64",
    "--set",
    "data.width=192",
    "--set",
    "data.intrinsics=calibration",
    "--set",
    "run.log_every=1",
];

pub fn synth(dir: &Path, drives: usize, frames: usize) -> PathBuf {
    let mut synth = SynthOptions::new(dir.join("synth"));
    synth.drives = drives;
    synth.frames_per_drive = frames;
    synth.size = Some((192, 64));
    generate(&synth, &|_, _| {}).unwrap();
    dir.join("synth")
}

pub fn free_port() -> u16 {
    std::net::TcpListener::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap()
        .port()
}

/// A child process whose stdout lines are collected and whose stderr goes to a file; it is
/// killed when dropped, so a failing test leaves nothing running.
pub struct Proc {
    pub name: String,
    pub child: Child,
    pub stdout: Arc<Mutex<Vec<String>>>,
    pub stderr_path: PathBuf,
}

impl Proc {
    pub fn start(name: &str, bin: &str, args: &[String], cwd: &Path) -> Proc {
        let stderr_path = cwd.join(format!("{name}.stderr"));
        let stderr = std::fs::File::create(&stderr_path).unwrap();
        let mut child = Command::new(bin)
            .args(args)
            .current_dir(cwd)
            .env("RUST_LOG", "info")
            .env_remove("RANK")
            .env_remove("WORLD_SIZE")
            .env_remove("MASTER_ADDR")
            .stdout(Stdio::piped())
            .stderr(Stdio::from(stderr))
            .spawn()
            .unwrap_or_else(|e| panic!("{bin} starts: {e}"));
        let stdout = Arc::new(Mutex::new(Vec::new()));
        let out = child.stdout.take().unwrap();
        let lines = stdout.clone();
        std::thread::spawn(move || {
            for l in BufReader::new(out).lines().map_while(Result::ok) {
                lines.lock().unwrap().push(l);
            }
        });
        Proc {
            name: name.to_string(),
            child,
            stdout,
            stderr_path,
        }
    }

    /// Everything it printed so far, for failure messages.
    pub fn output(&self) -> String {
        format!(
            "--- {} stdout:\n{}\n--- {} stderr:\n{}",
            self.name,
            self.stdout.lock().unwrap().join("\n"),
            self.name,
            std::fs::read_to_string(&self.stderr_path).unwrap_or_default()
        )
    }

    /// Still running?
    pub fn running(&mut self) -> bool {
        self.child.try_wait().unwrap().is_none()
    }

    /// Waits for a successful exit within `limit`.
    pub fn finish(&mut self, limit: Duration) {
        let started = Instant::now();
        loop {
            if let Some(status) = self.child.try_wait().unwrap() {
                assert!(
                    status.success(),
                    "{} failed ({status}):\n{}",
                    self.name,
                    self.output()
                );
                return;
            }
            if started.elapsed() > limit {
                panic!(
                    "{} did not finish in {limit:?}:\n{}",
                    self.name,
                    self.output()
                );
            }
            std::thread::sleep(Duration::from_millis(50));
        }
    }
}

impl Drop for Proc {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

/// Polls `f` every 50 ms until it returns `Some`, or panics after `limit` with `what`.
pub fn wait_for<T>(
    limit: Duration,
    what: impl Fn() -> String,
    mut f: impl FnMut() -> Option<T>,
) -> T {
    let started = Instant::now();
    loop {
        if let Some(v) = f() {
            return v;
        }
        if started.elapsed() > limit {
            panic!("timed out after {limit:?} waiting for {}", what());
        }
        std::thread::sleep(Duration::from_millis(50));
    }
}

/// An HTTP/1.1 response.
pub struct Reply {
    pub status: u16,
    pub headers: Vec<(String, String)>,
    pub body: Vec<u8>,
}

impl Reply {
    pub fn header(&self, name: &str) -> Option<&str> {
        self.headers
            .iter()
            .find(|(k, _)| k.eq_ignore_ascii_case(name))
            .map(|(_, v)| v.as_str())
    }

    pub fn text(&self) -> String {
        String::from_utf8(self.body.clone()).expect("a UTF-8 body")
    }
}

/// `GET path` over a plain TCP connection (no HTTP library shared with the server).
pub fn get(address: SocketAddr, path: &str) -> std::io::Result<Reply> {
    get_with(address, path, &[])
}

/// [`get`] with extra request headers.
pub fn get_with(
    address: SocketAddr,
    path: &str,
    headers: &[(&str, &str)],
) -> std::io::Result<Reply> {
    let mut s = std::net::TcpStream::connect_timeout(&address, Duration::from_secs(5))?;
    s.set_read_timeout(Some(Duration::from_secs(30)))?;
    let extra: String = headers
        .iter()
        .map(|(k, v)| format!("{k}: {v}\r\n"))
        .collect();
    write!(
        s,
        "GET {path} HTTP/1.1\r\nHost: {address}\r\n{extra}Connection: close\r\n\r\n"
    )?;
    let mut raw = Vec::new();
    s.read_to_end(&mut raw)?;
    let split = raw
        .windows(4)
        .position(|w| w == b"\r\n\r\n")
        .ok_or_else(|| std::io::Error::other("no end of headers"))?;
    let head = String::from_utf8_lossy(&raw[..split]).to_string();
    let mut lines = head.split("\r\n");
    let status: u16 = lines
        .next()
        .and_then(|l| l.split(' ').nth(1))
        .and_then(|c| c.parse().ok())
        .ok_or_else(|| std::io::Error::other(format!("bad status line in {head:?}")))?;
    let headers: Vec<(String, String)> = lines
        .filter_map(|l| l.split_once(':'))
        .map(|(k, v)| (k.trim().to_string(), v.trim().to_string()))
        .collect();
    let body = raw[split + 4..].to_vec();
    let reply = Reply {
        status,
        headers,
        body,
    };
    if let Some(n) = reply.header("content-length") {
        assert_eq!(
            n.parse::<usize>().unwrap(),
            reply.body.len(),
            "{path}: truncated body"
        );
    }
    Ok(reply)
}

/// Scrapes and parses `/metrics` (asserting the content type of the text format).
pub fn scrape(address: SocketAddr) -> std::io::Result<(String, Exposition)> {
    let r = get(address, "/metrics")?;
    assert_eq!(r.status, 200, "/metrics: {}", r.text());
    let ct = r.header("content-type").unwrap_or_default();
    assert!(
        ct.starts_with("text/plain; version=0.0.4"),
        "content type {ct}"
    );
    let text = r.text();
    let parsed = parse(&text).unwrap_or_else(|e| panic!("/metrics does not parse: {e}\n{text}"));
    Ok((text, parsed))
}

/// The address a process printed as `<prefix>http://ADDR/...`.
pub fn printed_address(p: &Proc, prefix: &str) -> Option<SocketAddr> {
    p.stdout.lock().unwrap().iter().find_map(|l| {
        let rest = l.strip_prefix(prefix)?;
        let rest = rest.strip_prefix("http://")?;
        rest.split('/').next()?.parse().ok()
    })
}

/// One value of a scrape, with a message naming what is missing.
pub fn value(e: &Exposition, name: &str, labels: &[(&str, &str)], text: &str) -> f64 {
    e.value(name, labels)
        .unwrap_or_else(|| panic!("no sample {name} {labels:?} in:\n{text}"))
}
