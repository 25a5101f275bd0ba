//! Issue 11's security, with real processes on loopback: a coordinator with a token refuses
//! workers and raw gRPC clients without it (every RPC of the Coordinator service and of a
//! worker's Collective service answers Unauthenticated) and trains with it; plaintext only
//! with --insecure on loopback; a token file others can read is refused; mutual TLS with
//! certificates from scripts/dev-ca.sh trains, and a client certificate of another CA is
//! refused.

mod observe;

use std::os::unix::fs::PermissionsExt;
use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::Duration;

use observe::*;
use scipad_proto::v1::collective_client::CollectiveClient;
use scipad_proto::v1::coordinator_client::CoordinatorClient;
use scipad_proto::v1::*;
use tonic::transport::{Certificate, Channel, ClientTlsConfig, Endpoint, Identity};
use tonic::Code;

const LIMIT: Duration = Duration::from_secs(300);
const COORD: &str = env!("CARGO_BIN_EXE_scipad-coord");
const WORKER: &str = env!("CARGO_BIN_EXE_scipad-worker");
const EVAL: &str = env!("CARGO_BIN_EXE_scipad-eval");

fn s(v: &[&str]) -> Vec<String> {
    v.iter().map(|x| x.to_string()).collect()
}

fn token_file(dir: &Path, name: &str, secret: &str, mode: u32) -> PathBuf {
    let p = dir.join(name);
    std::fs::write(&p, format!("{secret}\n")).unwrap();
    std::fs::set_permissions(&p, std::fs::Permissions::from_mode(mode)).unwrap();
    p
}

/// The coordinator of a 2-step tiny run of `workers` workers on `addr`, with `extra` flags.
fn coordinator(d: &Path, addr: &str, workers: usize, extra: &[&str]) -> Proc {
    let mut args = s(&TINY);
    args.extend(s(&[
        "--listen",
        addr,
        "--workers",
        &workers.to_string(),
        "--data",
        "synth",
        "--store",
        "store",
        "--max-steps",
        "2",
        "--set",
        "optim.batch_size=1",
        "--set",
        "run.name=sec",
        "--join-timeout",
        "240",
    ]));
    args.extend(s(extra));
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

fn worker_args(addr: &str, extra: &[&str]) -> Vec<String> {
    let mut a = s(&[
        "--coord",
        addr,
        "--no-progress",
        "--data",
        "synth",
        "--store",
        "store",
        "--connect-timeout",
        "5",
    ]);
    a.extend(s(extra));
    a
}

/// Runs a worker that must fail; returns its output.
fn failing_worker(d: &Path, name: &str, args: &[String]) -> String {
    let mut w = Proc::start(name, WORKER, args, d);
    let started = std::time::Instant::now();
    let status = loop {
        if let Some(st) = w.child.try_wait().unwrap() {
            break st;
        }
        assert!(
            started.elapsed() < LIMIT,
            "{name} did not exit:\n{}",
            w.output()
        );
        std::thread::sleep(Duration::from_millis(50));
    };
    assert!(!status.success(), "{name} should fail:\n{}", w.output());
    w.output()
}

/// One binary run to its exit: (success, stdout + stderr).
fn run(bin: &str, args: &[String], d: &Path) -> (bool, String) {
    let out = Command::new(bin)
        .args(args)
        .current_dir(d)
        .env_remove("SCIPAD_AUTH_TOKEN_FILE")
        .env_remove("MASTER_ADDR")
        .output()
        .unwrap();
    (
        out.status.success(),
        format!(
            "{}{}",
            String::from_utf8_lossy(&out.stdout),
            String::from_utf8_lossy(&out.stderr)
        ),
    )
}

fn block_on<F: std::future::Future>(f: F) -> F::Output {
    tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
        .unwrap()
        .block_on(f)
}

/// Every RPC of the Coordinator service, through `ch` with an optional `authorization` value:
/// each status code (Ok never expected here).
async fn coordinator_rpcs(ch: Channel, auth: Option<&str>) -> Vec<(&'static str, Code, String)> {
    let auth = auth.map(|a| a.parse::<tonic::metadata::MetadataValue<_>>().unwrap());
    let mut c = CoordinatorClient::with_interceptor(ch, move |mut r: tonic::Request<()>| {
        if let Some(a) = &auth {
            r.metadata_mut().insert("authorization", a.clone());
        }
        Ok(r)
    });
    let code = |r: Result<(), tonic::Status>| match r {
        Ok(()) => (Code::Ok, String::new()),
        Err(s) => (s.code(), s.message().to_string()),
    };
    let mut out = Vec::new();
    let r = c.join(JoinRequest::default()).await.map(|_| ());
    out.push(("Join", code(r)));
    let r = c
        .initial_weights(WeightsRequest::default())
        .await
        .map(|_| ());
    out.push(("InitialWeights", code(r)));
    let r = c.lease(LeaseRequest::default()).await.map(|_| ());
    out.push(("Lease", code(r)));
    let r = c.commit(CommitRequest::default()).await.map(|_| ());
    out.push(("Commit", code(r)));
    let r = c.heartbeat(HeartbeatRequest::default()).await.map(|_| ());
    out.push(("Heartbeat", code(r)));
    let r = c.abort(AbortRequest::default()).await.map(|_| ());
    out.push(("Abort", code(r)));
    out.into_iter().map(|(n, (c, m))| (n, c, m)).collect()
}

async fn ring_rpc(ch: Channel, auth: Option<&str>) -> tonic::Status {
    let auth = auth.map(|a| a.parse::<tonic::metadata::MetadataValue<_>>().unwrap());
    let mut c = CollectiveClient::with_interceptor(ch, move |mut r: tonic::Request<()>| {
        if let Some(a) = &auth {
            r.metadata_mut().insert("authorization", a.clone());
        }
        Ok(r)
    });
    c.ring(tokio_stream::iter(vec![RingChunk::default()]))
        .await
        .expect_err("the ring must refuse")
}

fn assert_unauthenticated(results: &[(&str, Code, String)], secret: &str, context: &str) {
    for (rpc, code, message) in results {
        assert_eq!(*code, Code::Unauthenticated, "{context}: {rpc}: {message}");
        assert!(
            !message.contains(secret),
            "{context}: {rpc} names the token: {message}"
        );
    }
}

#[test]
fn a_token_run_refuses_every_rpc_without_it_and_trains_with_it() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    synth(d, 1, 6);
    let secret = "right-0123456789abcdef";
    let good = token_file(d, "token", secret, 0o600);
    let wrong = token_file(d, "wrong", "wrong-fedcba9876543210", 0o600);
    let good = good.to_str().unwrap();
    let addr = format!("127.0.0.1:{}", free_port());
    let status = format!("127.0.0.1:{}", free_port());
    let mut coord = coordinator(
        d,
        &addr,
        2,
        &["--auth-token-file", good, "--metrics", &status],
    );

    // Rank 0 joins with the token and waits for the world; its Collective service is up.
    let peer = format!("127.0.0.1:{}", free_port());
    let worker_metrics = format!("127.0.0.1:{}", free_port());
    let mut w0 = Proc::start(
        "worker0",
        WORKER,
        &worker_args(
            &addr,
            &[
                "--auth-token-file",
                good,
                "--listen",
                &peer,
                "--rank",
                "0",
                "--metrics",
                &worker_metrics,
            ],
        ),
        d,
    );

    // The evaluation service watching the run's store, its /metrics behind the same token.
    let eval_metrics = format!("127.0.0.1:{}", free_port());
    let _eval = Proc::start(
        "eval",
        EVAL,
        &s(&[
            "watch",
            "--store",
            "store",
            "--data",
            "synth",
            "--split",
            "synth",
            "--kind",
            "depth",
            "--metrics",
            &eval_metrics,
            "--auth-token-file",
            good,
        ]),
        d,
    );

    // The HTTP side: the coordinator's status page, its /metrics and report files, the
    // worker's and the evaluation service's /metrics need the token too (Bearer, or a Basic
    // password); /healthz does not.
    use base64::Engine;
    let basic = |user_pass: &str| {
        format!(
            "Basic {}",
            base64::engine::general_purpose::STANDARD.encode(user_pass)
        )
    };
    let (bearer, wrong_bearer) = (format!("Bearer {secret}"), "Bearer nope".to_string());
    let (basic_good, basic_bad) = (
        basic(&format!("me:{secret}")),
        basic(&format!("{secret}:x")),
    );
    for (at, paths) in [
        (&status, &["/", "/metrics", "/eval/1/results.json"][..]),
        (&worker_metrics, &["/metrics"][..]),
        (&eval_metrics, &["/metrics"][..]),
    ] {
        let at: std::net::SocketAddr = at.parse().unwrap();
        wait_for(
            LIMIT,
            || format!("{at} to serve"),
            || get(at, "/healthz").ok(),
        );
        assert_eq!(get(at, "/healthz").unwrap().status, 200);
        for path in paths {
            for auth in [None, Some(&wrong_bearer), Some(&basic_bad)] {
                let headers: Vec<(&str, &str)> =
                    auth.iter().map(|a| ("Authorization", a.as_str())).collect();
                let r = get_with(at, path, &headers).unwrap();
                assert_eq!(r.status, 401, "{at}{path} with {auth:?}: {}", r.text());
                assert!(
                    r.header("www-authenticate")
                        .is_some_and(|h| h.starts_with("Basic")),
                    "{at}{path}: no Basic challenge"
                );
                assert!(!r.text().contains("scipad_") && !r.text().contains(secret));
            }
        }
        for auth in [&bearer, &basic_good] {
            let r = get_with(at, "/metrics", &[("Authorization", auth)]).unwrap();
            assert_eq!(r.status, 200, "{at}/metrics with the token: {}", r.text());
            assert!(r.text().contains("scipad_"), "{}", r.text());
        }
    }
    let page = get_with(
        status.parse().unwrap(),
        "/",
        &[("Authorization", &basic_good)],
    )
    .unwrap();
    assert_eq!(page.status, 200);
    assert!(page.text().contains("<html"), "{}", page.text());

    block_on(async {
        let ch = Endpoint::from_shared(format!("http://{addr}"))
            .unwrap()
            .connect()
            .await
            .unwrap();
        let none = coordinator_rpcs(ch.clone(), None).await;
        assert_eq!(none.len(), 6);
        assert_unauthenticated(&none, secret, "no token");
        let bad = coordinator_rpcs(ch.clone(), Some("Bearer right-0123456789abcdeX")).await;
        assert_unauthenticated(&bad, secret, "wrong token");
        let raw = coordinator_rpcs(ch, Some(secret)).await;
        assert_unauthenticated(&raw, secret, "token without Bearer");

        let ch = wait_for_channel(&peer).await;
        for auth in [None, Some("Bearer nope")] {
            let st = ring_rpc(ch.clone(), auth).await;
            assert_eq!(
                st.code(),
                Code::Unauthenticated,
                "worker's ring, {auth:?}: {st}"
            );
            assert!(!st.message().contains(secret));
        }
    });

    // Workers with the wrong token or none (plaintext allowed on loopback) are refused.
    let out = failing_worker(
        d,
        "wrong",
        &worker_args(&addr, &["--auth-token-file", wrong.to_str().unwrap()]),
    );
    assert!(out.contains("unauthenticated"), "{out}");
    assert!(
        !out.contains(secret) && !out.contains("wrong-fedcba"),
        "{out}"
    );
    let out = failing_worker(d, "none", &worker_args(&addr, &["--insecure"]));
    assert!(out.contains("unauthenticated"), "{out}");

    // With the token, the run trains its 2 steps.
    let mut w1 = Proc::start(
        "worker1",
        WORKER,
        &worker_args(&addr, &["--auth-token-file", good, "--rank", "1"]),
        d,
    );
    coord.finish(LIMIT);
    w0.finish(LIMIT);
    w1.finish(LIMIT);
    let report = std::fs::read_to_string(d.join("store/runs/sec/coordinator.json")).unwrap();
    let report: serde_json::Value = serde_json::from_str(&report).unwrap();
    assert_eq!(report["committed_steps"], 2, "{report}");
    for p in [&coord, &w0, &w1] {
        assert!(!p.output().contains(secret), "{} logged the token", p.name);
    }
}

async fn wait_for_channel(addr: &str) -> Channel {
    let e = Endpoint::from_shared(format!("http://{addr}")).unwrap();
    for _ in 0..600 {
        if let Ok(ch) = e.connect().await {
            return ch;
        }
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
    panic!("{addr} never accepted a connection");
}

#[test]
fn plaintext_needs_insecure_and_loopback_and_token_files_must_be_private() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    let port = free_port();
    let base = |listen: &str, extra: &[&str]| {
        let mut a = s(&["--listen", listen, "--workers", "1", "--data", "synth"]);
        a.extend(s(extra));
        a
    };
    // `bin args` must fail, its output naming every one of `names`; returns the output.
    let refused = |bin: &str, args: &[String], names: &[&str]| {
        let (ok, out) = run(bin, args, d);
        assert!(!ok, "{bin} {args:?} must be refused: {out}");
        for name in names {
            assert!(out.contains(name), "{bin} {args:?}: no {name:?} in {out}");
        }
        out
    };
    // Nothing given: refused, naming the flag and the address.
    let lo = format!("127.0.0.1:{port}");
    refused(COORD, &base(&lo, &[]), &["--insecure", &lo]);
    // --insecure on all interfaces: refused.
    let any = format!("0.0.0.0:{port}");
    refused(COORD, &base(&any, &["--insecure"]), &["--insecure", &any]);
    let worker = s(&[
        "--coord",
        "127.0.0.1:1",
        "--listen",
        "0.0.0.0:0",
        "--insecure",
        "--data",
        "synth",
    ]);
    refused(WORKER, &worker, &["--insecure", "0.0.0.0:0"]);
    // An HTTP endpoint without the token (none given, or --metrics-open) only on loopback.
    let unauthenticated = ["--metrics 0.0.0.0:0", "without authentication"];
    let token = token_file(d, "token", "secret-value-2", 0o600);
    let token = token.to_str().unwrap();
    for extra in [
        &["--insecure"][..],
        &["--auth-token-file", token, "--metrics-open"][..],
    ] {
        let mut a = base(&lo, extra);
        a.extend(s(&["--metrics", "0.0.0.0:0"]));
        refused(COORD, &a, &unauthenticated);
        let mut a = s(&["--coord", &lo, "--metrics", "0.0.0.0:0", "--data", "synth"]);
        a.extend(s(extra));
        refused(WORKER, &a, &unauthenticated);
    }
    let watch = s(&[
        "watch",
        "--store",
        "store",
        "--data",
        "synth",
        "--once",
        "--metrics",
        "0.0.0.0:0",
    ]);
    refused(EVAL, &watch, &unauthenticated);
    // A token file group or others can read, or an empty one: refused, naming the file.
    let open = token_file(d, "open-token", "secret-value-1", 0o644);
    let open = open.to_str().unwrap();
    let out = refused(
        COORD,
        &base(&lo, &["--auth-token-file", open]),
        &[open, "644"],
    );
    assert!(!out.contains("secret-value-1"), "{out}");
    let empty = token_file(d, "empty-token", "", 0o600);
    let empty = empty.to_str().unwrap();
    refused(
        WORKER,
        &s(&["--coord", &lo, "--auth-token-file", empty]),
        &[empty, "empty"],
    );
    // The defaults are loopback, and --help says so.
    let (_, help) = run(COORD, &s(&["--help"]), d);
    assert!(help.contains("127.0.0.1:MASTER_PORT"), "{help}");
    let (_, help) = run(WORKER, &s(&["--help"]), d);
    assert!(help.contains("127.0.0.1:0, loopback only"), "{help}");
}

fn dev_ca(out: &Path, names: &[&str]) {
    let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../scripts/dev-ca.sh");
    let st = Command::new("bash")
        .arg(script)
        .arg(out)
        .args(names)
        .output()
        .unwrap();
    assert!(
        st.status.success(),
        "dev-ca.sh: {}",
        String::from_utf8_lossy(&st.stderr)
    );
}

fn tls_flags(ca: &Path, name: &str) -> Vec<String> {
    let p = |f: String| ca.join(f).to_str().unwrap().to_string();
    vec![
        "--tls-cert".into(),
        p(format!("{name}.pem")),
        "--tls-key".into(),
        p(format!("{name}-key.pem")),
        "--tls-ca".into(),
        p("ca.pem".into()),
    ]
}

#[test]
fn mutual_tls_trains_and_refuses_a_certificate_of_another_ca() {
    if Command::new("openssl").arg("version").output().is_err() {
        eprintln!("skipped: no openssl CLI");
        return;
    }
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    synth(d, 1, 6);
    let (ca, other) = (d.join("ca"), d.join("other-ca"));
    dev_ca(&ca, &["coord", "worker"]);
    dev_ca(&other, &["worker"]);
    let addr = format!("127.0.0.1:{}", free_port());
    let coord_tls = tls_flags(&ca, "coord");
    let flags: Vec<&str> = coord_tls.iter().map(String::as_str).collect();
    let mut coord = coordinator(d, &addr, 1, &flags);

    let pem = |p: PathBuf| std::fs::read(p).unwrap();
    block_on(async {
        let endpoint = |identity: Option<Identity>| {
            let mut tls = ClientTlsConfig::new()
                .ca_certificate(Certificate::from_pem(pem(ca.join("ca.pem"))));
            if let Some(i) = identity {
                tls = tls.identity(i);
            }
            Endpoint::from_shared(format!("https://{addr}"))
                .unwrap()
                .tls_config(tls)
                .unwrap()
        };
        // A client certificate signed by another CA, or none: no RPC gets through.
        let foreign = Identity::from_pem(
            pem(other.join("worker.pem")),
            pem(other.join("worker-key.pem")),
        );
        for (what, id) in [
            ("another CA's certificate", Some(foreign)),
            ("no certificate", None),
        ] {
            let refused = match endpoint(id).connect().await {
                Err(_) => true,
                Ok(ch) => coordinator_rpcs(ch, None)
                    .await
                    .iter()
                    .all(|(_, c, _)| *c != Code::Ok && *c != Code::InvalidArgument),
            };
            assert!(refused, "{what} must be refused");
        }
        // Plaintext to a TLS server: refused too.
        if let Ok(ch) = Endpoint::from_shared(format!("http://{addr}"))
            .unwrap()
            .connect()
            .await
        {
            let r = coordinator_rpcs(ch, None).await;
            assert!(
                r.iter().all(|(_, c, _)| *c == Code::Unavailable
                    || *c == Code::Unknown
                    || *c == Code::Internal),
                "{r:?}"
            );
        }
    });
    // A worker holding the other CA's certificate (and trusting only it) cannot join.
    let foreign = tls_flags(&other, "worker");
    let mut a = worker_args(&addr, &[]);
    a.extend(foreign);
    failing_worker(d, "foreign", &a);

    // The run's own certificates: it trains.
    let mut a = worker_args(&addr, &[]);
    a.extend(tls_flags(&ca, "worker"));
    let mut w = Proc::start("worker", WORKER, &a, d);
    coord.finish(LIMIT);
    w.finish(LIMIT);
    let report = std::fs::read_to_string(d.join("store/runs/sec/coordinator.json")).unwrap();
    let report: serde_json::Value = serde_json::from_str(&report).unwrap();
    assert_eq!(report["committed_steps"], 2, "{report}");
}
