//! Checkpoints against `memory://` and a local folder: round trip, visibility, conditional
//! create, corruption, multipart, evaluation results and retention, the blocking facade,
//! and a writer process killed during a multipart upload.

mod common;

use std::io::{BufRead, BufReader};
use std::sync::{Arc, Mutex};

use common::*;
use scipad_store::{open_store, BlockingStore, Store, StoreKind, StoreOptions, StoreUrl};

fn block<T>(f: impl std::future::Future<Output = T>) -> T {
    tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
        .unwrap()
        .block_on(f)
}

/// Small multipart threshold and chunks so that the tests exercise multipart cheaply
/// (memory and local folders have no minimum part size).
fn small_multipart() -> StoreOptions {
    StoreOptions {
        multipart_threshold: 256 << 10,
        multipart_chunk: 100 << 10,
        ..Default::default()
    }
}

fn memory(name: &str) -> Store {
    open_store(&format!("memory://{name}/pre/fix"), &small_multipart()).unwrap()
}

fn local(dir: &std::path::Path) -> Store {
    open_store(&dir.display().to_string(), &small_multipart()).unwrap()
}

#[test]
fn urls() {
    let u = StoreUrl::parse("s3://bucket/a/b/").unwrap();
    assert_eq!(
        u.kind(),
        &StoreKind::S3 {
            bucket: "bucket".into()
        }
    );
    assert_eq!(u.prefix(), "a/b");
    assert_eq!(u.join("runs/x"), "s3://bucket/a/b/runs/x");
    let u = StoreUrl::parse("file:///tmp/x").unwrap();
    assert_eq!(u.kind(), &StoreKind::Local("/tmp/x".into()));
    let u = StoreUrl::parse("relative/dir").unwrap();
    assert_eq!(u.kind(), &StoreKind::Local("relative/dir".into()));
    assert_eq!(
        StoreUrl::parse("memory://t/p").unwrap().kind(),
        &StoreKind::Memory { name: "t".into() }
    );
    for bad in [
        "ftp://h/x",
        "s3:///nobucket",
        "memory:///x",
        "",
        "s3://b/../x",
    ] {
        let err = StoreUrl::parse(bad).unwrap_err();
        assert!(err.to_string().contains(&format!("`{bad}`")), "{err}");
    }
    // A local folder that cannot be created: the error names the URL.
    let f = tempfile::NamedTempFile::new().unwrap();
    let url = format!("{}/sub", f.path().display());
    let err = open_store(&url, &StoreOptions::default()).unwrap_err();
    assert!(err.to_string().contains(&url), "{err}");
}

#[test]
fn memory_round_trip_and_visibility() {
    let store = memory("ckpt-roundtrip");
    // 300 KiB model: above the 256 KiB threshold, so a multipart upload of 3 chunks.
    block(round_trip_and_visibility(&store, "r1", 300 << 10));
    // The URL's prefix is honoured: keys live under pre/fix/ in the raw store.
    let raw = scipad_store::memory_store("ckpt-roundtrip");
    assert!(block(async {
        use object_store::ObjectStore;
        raw.get_opts(
            &"pre/fix/runs/r1/checkpoints/0000000100/manifest.json".into(),
            Default::default(),
        )
        .await
        .is_ok()
    }));
}

#[test]
fn local_round_trip_and_visibility() {
    let dir = tempfile::tempdir().unwrap();
    let root = dir.path().join("not/yet/there");
    let store = local(&root);
    block(round_trip_and_visibility(&store, "r1", 300 << 10));
    assert!(root
        .join("runs/r1/checkpoints/0000000100/manifest.json")
        .is_file());
    // file:// URLs open the same folder.
    let again = open_store(&format!("file://{}", root.display()), &small_multipart()).unwrap();
    assert_eq!(block(again.list_checkpoints("r1")).unwrap().len(), 2);
}

#[test]
fn streamed_parts_small_and_multipart() {
    let dir = tempfile::tempdir().unwrap();
    for store in [memory("ckpt-stream"), local(dir.path())] {
        // 1 MiB in 64 KiB writes (multipart after 256 KiB), and 10 KiB (one put).
        block(streamed_part(&store, "big", 1 << 20, 64 << 10));
        block(streamed_part(&store, "small", 10 << 10, 1000));
    }
}

/// Captures what `tracing` logs while `f` runs on this thread.
fn capture_logs(f: impl FnOnce()) -> String {
    #[derive(Clone, Default)]
    struct Buf(Arc<Mutex<Vec<u8>>>);
    impl std::io::Write for Buf {
        fn write(&mut self, b: &[u8]) -> std::io::Result<usize> {
            self.0.lock().unwrap().extend_from_slice(b);
            Ok(b.len())
        }
        fn flush(&mut self) -> std::io::Result<()> {
            Ok(())
        }
    }
    let buf = Buf::default();
    let writer = buf.clone();
    let sub = tracing_subscriber::fmt()
        .with_writer(move || writer.clone())
        .with_ansi(false)
        .finish();
    tracing::subscriber::with_default(sub, f);
    let out = buf.0.lock().unwrap().clone();
    String::from_utf8(out).unwrap()
}

#[test]
fn memory_corruption_is_caught_and_skipped_with_a_warning() {
    let store = memory("ckpt-corrupt");
    let logs = capture_logs(|| block(corruption(&store, "r1")));
    assert!(
        logs.contains("WARN")
            && logs.contains(
                "skipping checkpoint memory://ckpt-corrupt/pre/fix/runs/r1/checkpoints/0000000300"
            )
            && logs.contains("optimizer.bin"),
        "{logs}"
    );
}

#[test]
fn local_corruption_is_caught_and_skipped() {
    let dir = tempfile::tempdir().unwrap();
    block(corruption(&local(dir.path()), "r1"));
}

#[test]
fn memory_eval_and_retention() {
    // memory supports conditional update (PutMode::Update) of the index.
    block(eval_and_retention(&memory("ckpt-retention"), "r1"));
}

#[test]
fn local_eval_and_retention() {
    // LocalFileSystem has no PutMode::Update: the index falls back to overwrite.
    let dir = tempfile::tempdir().unwrap();
    block(eval_and_retention(&local(dir.path()), "r1"));
    assert!(
        !dir.path().join("runs/r1/checkpoints/0000000500").exists(),
        "emptied folders are removed"
    );
}

#[test]
fn blocking_facade() {
    let dir = tempfile::tempdir().unwrap();
    let store =
        BlockingStore::open(&dir.path().display().to_string(), &StoreOptions::default()).unwrap();
    let m = store
        .write_checkpoint(meta("r", 5), trainer_parts(5, 100))
        .unwrap();
    assert_eq!(m.parts.len(), 4);
    assert_eq!(store.list_checkpoints("r").unwrap().len(), 1);
    let c = store.read_checkpoint("r", 5).unwrap();
    assert_eq!(c.part("model.bpk").unwrap().len(), 100);
    assert_eq!(
        store
            .latest_valid("r")
            .unwrap()
            .checkpoint
            .unwrap()
            .info
            .step,
        5
    );
    let info = &store.list_checkpoints("r").unwrap()[0];
    let r = scipad_store::EvalResult::new(info, [("abs_rel".to_string(), 0.1)].into());
    store.write_eval_result(&r).unwrap();
    assert!(store.write_eval_result(&r).unwrap_err().is_already_exists());
    let r2 = r.clone();
    store
        .update_eval_index("r", move |i| i.insert(&r2))
        .unwrap();
    assert_eq!(store.read_eval_result("r", 5).unwrap(), Some(r));
    assert_eq!(
        store
            .read_eval_index("r")
            .unwrap()
            .unwrap()
            .metric("abs_rel")[&5],
        0.1
    );
    let report = store
        .apply_retention("r", &Default::default(), None)
        .unwrap();
    assert_eq!(report.kept, [5]);
    // Works from inside another runtime too (blocks that thread).
    let rt = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(1)
        .build()
        .unwrap();
    let n = rt.block_on(async { store.list_checkpoints("r").unwrap().len() });
    assert_eq!(n, 1);
}

// ---------------------------------------------------------------------------------------
// A real process killed with SIGKILL in the middle of a multipart upload.

/// Marker the child prints once its multipart upload is under way.
const UPLOADING: &str = "SCIPAD-STORE-UPLOADING";

/// Not a test: the writer process of `kill_during_upload_*`, run by re-executing this test
/// binary with `--ignored --exact kill_child` and `SCIPAD_STORE_KILL_URL` set. It commits
/// nothing: it starts checkpoint 2 (a small part, then a large part as a multipart upload),
/// prints the marker and keeps uploading slowly until killed.
#[test]
#[ignore]
fn kill_child() {
    let Ok(url) = std::env::var("SCIPAD_STORE_KILL_URL") else {
        return;
    };
    // Endpoint and keys come from the AWS_* environment (exercises that path too).
    let opts = StoreOptions {
        multipart_threshold: 5 << 20,
        multipart_chunk: 5 << 20,
        upload_concurrency: 1,
        ..Default::default()
    };
    let store = open_store(&url, &opts).unwrap();
    block(async {
        let mut w = store.begin_checkpoint(meta("run", 2)).await.unwrap();
        w.put_part("state.json", b"{\"step\":2}".to_vec())
            .await
            .unwrap();
        let mut p = w.part("model.bpk").unwrap();
        let chunk = bytes_of(1 << 20, 2);
        for i in 0..2000 {
            p.write(&chunk).await.unwrap();
            if i == 11 {
                // Two 5 MiB chunks are up (or going up) as parts of the multipart upload.
                println!("{UPLOADING}");
            }
            if i > 11 {
                tokio::time::sleep(std::time::Duration::from_millis(50)).await;
            }
        }
        panic!("kill_child was not killed");
    });
}

/// Runs `kill_child` against `url` with `env`, kills it with SIGKILL mid-upload, and checks
/// that only checkpoint 1 is visible.
pub fn kill_during_upload(store: &Store, url: &str, env: &[(&str, String)]) {
    block(store.write_checkpoint(meta("run", 1), trainer_parts(1, 1000))).unwrap();
    let mut cmd = std::process::Command::new(std::env::current_exe().unwrap());
    cmd.args([
        "kill_child",
        "--exact",
        "--ignored",
        "--nocapture",
        "--test-threads=1",
    ])
    .env("SCIPAD_STORE_KILL_URL", url)
    .stdout(std::process::Stdio::piped())
    .stderr(std::process::Stdio::piped());
    for (k, v) in env {
        cmd.env(k, v);
    }
    let mut child = cmd.spawn().unwrap();
    let stdout = child.stdout.take().unwrap();
    let mut seen = false;
    for line in BufReader::new(stdout).lines() {
        if line.unwrap().contains(UPLOADING) {
            seen = true;
            break;
        }
    }
    if !seen {
        let out = child.wait_with_output().unwrap();
        panic!(
            "writer exited before uploading: {}",
            String::from_utf8_lossy(&out.stderr)
        );
    }
    std::thread::sleep(std::time::Duration::from_millis(300));
    child.kill().unwrap(); // SIGKILL
    let status = child.wait().unwrap();
    assert!(!status.success());

    // The small part of checkpoint 2 is in the store, but no manifest: invisible.
    assert!(block(exists(
        store,
        &scipad_store::layout::part_key("run", 2, "state.json")
    )));
    let steps: Vec<u64> = block(store.list_checkpoints("run"))
        .unwrap()
        .iter()
        .map(|c| c.step)
        .collect();
    assert_eq!(steps, [1]);
    let latest = block(store.latest_valid("run")).unwrap();
    assert_eq!(latest.checkpoint.unwrap().info.step, 1);
    assert!(latest.skipped.is_empty());
    // Retention leaves the newer uncommitted folder alone (it could be an upload in
    // progress); once a newer checkpoint exists, it sweeps it.
    let report = block(store.apply_retention("run", &Default::default(), None)).unwrap();
    assert!(report.orphans_removed.is_empty());
    block(store.write_checkpoint(meta("run", 3), trainer_parts(3, 1000))).unwrap();
    let report = block(store.apply_retention("run", &Default::default(), None)).unwrap();
    assert_eq!(report.orphans_removed, [2]);
    assert_eq!(report.kept, [1, 3]);
}

#[test]
fn kill_during_upload_local_folder() {
    let dir = tempfile::tempdir().unwrap();
    let url = dir.path().display().to_string();
    kill_during_upload(&local(dir.path()), &url, &[]);
}

// ---------------------------------------------------------------------------------------
// A real S3 server: SeaweedFS bound to 127.0.0.1 with an access key (skipped with a message
// when `weed` is missing, unless SCIPAD_REQUIRE_S3 is set). One server for all S3 checks.

#[test]
fn seaweedfs_s3() {
    let Some(server) = Seaweed::start("seaweedfs_s3") else {
        return;
    };
    let url = format!("s3://{BUCKET}/scipad-tests");
    let store = open_store(&url, &options(&server)).unwrap();
    assert_eq!(store.options().multipart_threshold, 8 << 20);

    // Put, multipart (a 12 MiB model: 8 MiB threshold, 8 MiB chunks → 2 parts), conditional
    // create, list, read/verify.
    block(round_trip_and_visibility(&store, "r1", 12 << 20));
    let etag = block(async {
        use object_store::ObjectStore;
        store
            .object_store()
            .get_opts(
                &scipad_store::layout::part_key("r1", 100, "model.bpk")
                    .as_str()
                    .into(),
                object_store::GetOptions::new().with_head(true),
            )
            .await
            .unwrap()
            .meta
            .e_tag
            .unwrap()
    });
    // S3 ETags of multipart objects are `"<md5 of part md5s>-<parts>"`.
    assert!(
        etag.trim_matches('"').ends_with("-2"),
        "not a 2-part upload: {etag}"
    );
    // Streaming writer: 11 MiB in 1 MiB writes (multipart after 8 MiB, 8 MiB chunks).
    block(streamed_part(&store, "stream", 11 << 20, 1 << 20));

    // Conditional create, directly: SeaweedFS honours If-None-Match: * on PutObject.
    block(async {
        use object_store::{ObjectStore, PutMode, PutOptions};
        let key: object_store::path::Path = "cond/once.txt".into();
        let create = || PutOptions {
            mode: PutMode::Create,
            ..Default::default()
        };
        let first = store
            .object_store()
            .put_opts(&key, bytes::Bytes::from_static(b"first").into(), create())
            .await
            .unwrap();
        let second = store
            .object_store()
            .put_opts(&key, bytes::Bytes::from_static(b"second").into(), create())
            .await;
        assert!(
            matches!(second, Err(object_store::Error::AlreadyExists { .. })),
            "{second:?}"
        );
        let got = store
            .object_store()
            .get_opts(&key, Default::default())
            .await
            .unwrap();
        assert_eq!(got.bytes().await.unwrap().as_ref(), b"first");
        // Conditional update (If-Match on the ETag), used for the eval index.
        let v1: object_store::UpdateVersion = first.into();
        let updated = store
            .object_store()
            .put_opts(
                &key,
                bytes::Bytes::from_static(b"update").into(),
                PutOptions {
                    mode: PutMode::Update(v1.clone()),
                    ..Default::default()
                },
            )
            .await;
        assert!(updated.is_ok(), "{updated:?}");
        let stale = store
            .object_store()
            .put_opts(
                &key,
                bytes::Bytes::from_static(b"stale").into(),
                PutOptions {
                    mode: PutMode::Update(v1),
                    ..Default::default()
                },
            )
            .await;
        assert!(
            matches!(stale, Err(object_store::Error::Precondition { .. })),
            "a stale ETag must be refused: {stale:?}"
        );
        let got = store
            .object_store()
            .get_opts(&key, Default::default())
            .await
            .unwrap();
        assert_eq!(got.bytes().await.unwrap().as_ref(), b"update");
    });

    block(corruption(&store, "r2"));
    block(eval_and_retention(&store, "r3"));

    // Unauthenticated requests are refused: wrong secret, and no signature at all.
    for (what, opts) in [
        (
            "wrong secret",
            StoreOptions {
                secret_access_key: Some("not-the-secret".into()),
                ..options(&server)
            },
        ),
        (
            "unknown key",
            StoreOptions {
                access_key_id: Some("nobody".into()),
                ..options(&server)
            },
        ),
        (
            "anonymous",
            StoreOptions {
                anonymous: true,
                access_key_id: None,
                secret_access_key: None,
                ..options(&server)
            },
        ),
    ] {
        let bad = open_store(&url, &opts).unwrap();
        let list = block(bad.list_checkpoints("r1"));
        let err = list.expect_err(what);
        assert!(err.to_string().contains(&url), "{what}: {err}");
        let read = block(bad.read_checkpoint("r1", 100));
        assert!(read.is_err(), "{what}: read allowed");
        let put = block(bad.write_checkpoint(meta("intruder", 1), trainer_parts(1, 10)));
        assert!(put.is_err(), "{what}: write allowed");
        println!("{what}: refused: {err}");
    }
    assert!(block(store.list_checkpoints("intruder"))
        .unwrap()
        .is_empty());

    // A writer process killed with SIGKILL during a multipart upload to S3. Its endpoint and
    // keys come from the AWS_* environment variables.
    let env = [
        ("AWS_ENDPOINT_URL", server.endpoint.clone()),
        ("AWS_ACCESS_KEY_ID", ACCESS_KEY.to_string()),
        ("AWS_SECRET_ACCESS_KEY", SECRET_KEY.to_string()),
        ("AWS_REGION", "us-east-1".to_string()),
        ("AWS_ALLOW_HTTP", "true".to_string()),
    ];
    let kill_url = format!("s3://{BUCKET}/kill");
    let kill_store = open_store(&kill_url, &options(&server)).unwrap();
    kill_during_upload(&kill_store, &kill_url, &env);
}
