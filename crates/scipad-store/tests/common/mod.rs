//! Test helpers: the real S3 server (scipad-testkit's SeaweedFS) with store options for it,
//! fault injection on stored objects, and the scenarios run against every kind of store.

#![allow(dead_code)]

use scipad_store::StoreOptions;
pub use scipad_testkit::seaweed::{Seaweed, ACCESS_KEY, BUCKET, SECRET_KEY};

/// Options with the server's endpoint and keys.
pub fn options(server: &Seaweed) -> StoreOptions {
    StoreOptions {
        endpoint: Some(server.endpoint.clone()),
        region: Some("us-east-1".into()),
        access_key_id: Some(ACCESS_KEY.into()),
        secret_access_key: Some(SECRET_KEY.into()),
        allow_http: Some(true),
        ..Default::default()
    }
}

/// Flips one byte of an object in place (read, modify, overwrite).
pub async fn flip_byte(store: &scipad_store::Store, key: &str, at: usize) {
    use object_store::ObjectStore;
    let path = object_store::path::Path::from(key);
    let mut bytes = store
        .object_store()
        .get_opts(&path, Default::default())
        .await
        .unwrap()
        .bytes()
        .await
        .unwrap()
        .to_vec();
    bytes[at] ^= 0x01;
    store
        .object_store()
        .put_opts(&path, bytes::Bytes::from(bytes).into(), Default::default())
        .await
        .unwrap();
}

/// Cuts an object to its first `len` bytes.
pub async fn truncate(store: &scipad_store::Store, key: &str, len: usize) {
    use object_store::ObjectStore;
    let path = object_store::path::Path::from(key);
    let bytes = store
        .object_store()
        .get_opts(&path, Default::default())
        .await
        .unwrap()
        .bytes()
        .await
        .unwrap();
    store
        .object_store()
        .put_opts(&path, bytes.slice(..len).into(), Default::default())
        .await
        .unwrap();
}

/// Metadata for a test checkpoint.
pub fn meta(run: &str, step: u64) -> scipad_store::CheckpointMeta {
    scipad_store::CheckpointMeta {
        run: run.into(),
        step,
        epoch: step / 100,
        world_size: 2,
        config_digest: "sha256:0123".into(),
        code_version: "test".into(),
    }
}

/// Deterministic pseudo-random bytes.
pub fn bytes_of(len: usize, seed: u64) -> Vec<u8> {
    let mut x = seed.wrapping_mul(0x9E37_79B9_7F4A_7C15) | 1;
    (0..len)
        .map(|_| {
            x ^= x << 13;
            x ^= x >> 7;
            x ^= x << 17;
            (x >> 24) as u8
        })
        .collect()
}

// ---------------------------------------------------------------------------------------
// Scenarios run against every kind of store (memory, local folder, SeaweedFS).

use std::collections::BTreeMap;

use scipad_store::{
    layout, plan_retention, EvalResult, Goal, KeepBest, RetentionPolicy, Store, StoreError,
};

/// The four parts the trainer writes, `model_len` bytes of weights.
pub fn trainer_parts(step: u64, model_len: usize) -> Vec<(String, bytes::Bytes)> {
    vec![
        ("model.bpk".into(), bytes_of(model_len, step).into()),
        (
            "optimizer.bin".into(),
            bytes_of(2 * 1024 + 7, step + 1).into(),
        ),
        (
            "config.toml".into(),
            b"[run]\nname = \"t\"\n".to_vec().into(),
        ),
        (
            "state.json".into(),
            format!("{{\"step\":{step},\"epoch\":{}}}", step / 100)
                .into_bytes()
                .into(),
        ),
    ]
}

pub async fn exists(store: &Store, key: &str) -> bool {
    use object_store::ObjectStore;
    let head = object_store::GetOptions::new().with_head(true);
    store
        .object_store()
        .get_opts(&key.into(), head)
        .await
        .is_ok()
}

/// Write, list, read back; an uncommitted checkpoint is invisible; a second commit of a
/// step fails cleanly and leaves the first intact.
pub async fn round_trip_and_visibility(store: &Store, run: &str, model_len: usize) {
    assert!(store.list_checkpoints(run).await.unwrap().is_empty());
    assert!(store.latest_valid(run).await.unwrap().checkpoint.is_none());

    let parts = trainer_parts(100, model_len);
    let m = store
        .write_checkpoint(meta(run, 100), parts.clone())
        .await
        .unwrap();
    assert_eq!(
        (
            m.format_version,
            m.run.as_str(),
            m.step,
            m.epoch,
            m.world_size
        ),
        (1, run, 100, 1, 2)
    );
    assert_eq!(m.config_digest, "sha256:0123");
    assert_eq!(m.code_version, "test");
    assert!(
        m.created.ends_with('Z') && m.created.len() == 24,
        "{}",
        m.created
    );
    assert_eq!(m.parts["model.bpk"].size, model_len as u64);
    assert_eq!(
        m.parts["model.bpk"].sha256,
        scipad_store::sha256_hex(&parts[0].1)
    );

    // Parts uploaded, never committed: invisible (a writer killed before its manifest).
    let mut w = store.begin_checkpoint(meta(run, 200)).await.unwrap();
    w.put_part("model.bpk", bytes_of(1000, 200)).await.unwrap();
    w.put_part("state.json", b"{}".to_vec()).await.unwrap();
    drop(w);
    assert!(exists(store, &layout::part_key(run, 200, "model.bpk")).await);
    let listed = store.list_checkpoints(run).await.unwrap();
    assert_eq!(listed.iter().map(|c| c.step).collect::<Vec<_>>(), [100]);
    let err = store.read_checkpoint(run, 200).await.unwrap_err();
    assert!(matches!(err, StoreError::NotFound { .. }), "{err}");
    assert!(err.to_string().contains("0000000200"), "{err}");

    // Read back, verified.
    let c = store.read_checkpoint(run, 100).await.unwrap();
    for (name, bytes) in &parts {
        assert_eq!(c.part(name).unwrap(), bytes, "{name}");
    }
    assert!(c
        .part("nope")
        .unwrap_err()
        .to_string()
        .contains("model.bpk"));
    assert_eq!(listed[0].manifest, m);
    assert!(
        listed[0]
            .location
            .ends_with(&format!("runs/{run}/checkpoints/0000000100")),
        "{}",
        listed[0].location
    );

    // A committed step cannot be started again...
    let err = store.begin_checkpoint(meta(run, 100)).await.unwrap_err();
    assert!(err.is_already_exists(), "{err}");
    assert!(err.to_string().contains("manifest.json"), "{err}");
    // ...and of two writers racing for one step, the second commit fails (conditional
    // create of the manifest), leaving the first manifest as it was.
    let mut a = store.begin_checkpoint(meta(run, 300)).await.unwrap();
    let mut b = store.begin_checkpoint(meta(run, 300)).await.unwrap();
    a.put_part("state.json", b"{\"by\":\"a\"}".to_vec())
        .await
        .unwrap();
    a.set_extra("writer", "a".into());
    let ma = a.commit().await.unwrap();
    b.put_part("other.bin", b"b".to_vec()).await.unwrap();
    b.set_extra("writer", "b".into());
    let err = b.commit().await.unwrap_err();
    assert!(err.is_already_exists(), "{err}");
    assert!(
        err.to_string()
            .contains(&format!("runs/{run}/checkpoints/0000000300/manifest.json")),
        "{err}"
    );
    let info = store.checkpoint_info(run, 300).await.unwrap();
    assert_eq!(info.manifest, ma);
    assert_eq!(info.manifest.extra["writer"], "a");

    // Usage errors.
    let mut w = store.begin_checkpoint(meta(run, 400)).await.unwrap();
    assert!(w.put_part("manifest.json", b"x".to_vec()).await.is_err());
    assert!(w.put_part("a/b", b"x".to_vec()).await.is_err());
    w.put_part("x", b"x".to_vec()).await.unwrap();
    assert!(
        w.put_part("x", b"y".to_vec()).await.is_err(),
        "duplicate part"
    );
    let empty = store.begin_checkpoint(meta(run, 401)).await.unwrap();
    assert!(empty.commit().await.is_err(), "no parts");
    assert!(store.list_checkpoints("bad/run").await.is_err());
}

/// A part streamed with `PartWriter` (multipart once above the threshold) reads back.
pub async fn streamed_part(store: &Store, run: &str, total: usize, write: usize) -> Vec<u8> {
    let data = bytes_of(total, 77);
    let mut w = store.begin_checkpoint(meta(run, 10)).await.unwrap();
    let mut p = w.part("model.bpk").unwrap();
    for chunk in data.chunks(write) {
        p.write(chunk).await.unwrap();
    }
    let info = p.finish().await.unwrap();
    assert_eq!(info.size, total as u64);
    assert_eq!(info.sha256, scipad_store::sha256_hex(&data));
    w.put_part("state.json", b"{}".to_vec()).await.unwrap();
    w.commit().await.unwrap();
    let c = store.read_checkpoint(run, 10).await.unwrap();
    assert_eq!(c.part("model.bpk").unwrap().as_ref(), &data[..]);
    data
}

/// A flipped byte and a truncated part are caught, named, and skipped by `latest_valid`;
/// so is an unreadable manifest.
pub async fn corruption(store: &Store, run: &str) {
    for step in [100, 200, 300] {
        store
            .write_checkpoint(meta(run, step), trainer_parts(step, 5000))
            .await
            .unwrap();
    }
    flip_byte(store, &layout::part_key(run, 300, "optimizer.bin"), 1000).await;
    let err = store.read_checkpoint(run, 300).await.unwrap_err();
    assert!(err.is_corrupt(), "{err}");
    let msg = err.to_string();
    assert!(msg.contains("part `optimizer.bin`"), "{msg}");
    assert!(msg.contains("SHA-256"), "{msg}");
    assert!(
        msg.contains(&format!("runs/{run}/checkpoints/0000000300")),
        "{msg}"
    );
    let info = store.checkpoint_info(run, 300).await.unwrap();
    let verr = store.verify_checkpoint(&info).await.unwrap_err();
    assert!(verr.to_string().contains("optimizer.bin"), "{verr}");

    let latest = store.latest_valid(run).await.unwrap();
    assert_eq!(latest.checkpoint.as_ref().unwrap().info.step, 200);
    assert_eq!(latest.skipped.len(), 1);
    assert_eq!(latest.skipped[0].step, 300);
    assert!(latest.skipped[0].reason.contains("optimizer.bin"));

    truncate(store, &layout::part_key(run, 200, "model.bpk"), 4000).await;
    let err = store.read_checkpoint(run, 200).await.unwrap_err();
    assert!(err.to_string().contains("part `model.bpk`"), "{err}");
    assert!(err.to_string().contains("truncated"), "{err}");
    let info = store.checkpoint_info(run, 200).await.unwrap();
    let verr = store.verify_checkpoint(&info).await.unwrap_err();
    assert!(verr.to_string().contains("truncated"), "{verr}");

    // An unreadable manifest at a newer step: not listed, reported as skipped.
    store
        .object_store()
        .put_opts(
            &layout::manifest_key(run, 400).as_str().into(),
            bytes::Bytes::from_static(b"{ not json").into(),
            Default::default(),
        )
        .await
        .unwrap();
    let listed = store.list_checkpoints(run).await.unwrap();
    assert_eq!(
        listed.iter().map(|c| c.step).collect::<Vec<_>>(),
        [100, 200, 300]
    );
    let latest = store.latest_valid(run).await.unwrap();
    let c = latest.checkpoint.expect("step 100 is intact");
    assert_eq!(c.info.step, 100);
    assert_eq!(
        c.part("state.json").unwrap().as_ref(),
        b"{\"step\":100,\"epoch\":1}"
    );
    let skipped: Vec<u64> = latest.skipped.iter().map(|s| s.step).collect();
    assert_eq!(skipped, [400, 300, 200]);
    assert!(latest.skipped[2].reason.contains("truncated"));

    // A missing part counts as corrupt too; with nothing intact, no checkpoint.
    delete_key(store, &layout::part_key(run, 100, "config.toml")).await;
    let latest = store.latest_valid(run).await.unwrap();
    assert!(latest.checkpoint.is_none());
    assert!(
        latest.skipped[3].reason.contains("missing"),
        "{:?}",
        latest.skipped
    );
}

/// Deletes one object.
pub async fn delete_key(store: &Store, key: &str) {
    use object_store::ObjectStore;
    use tokio_stream::StreamExt;
    let mut s = store
        .object_store()
        .delete_stream(Box::pin(tokio_stream::once(Ok(key.into()))));
    while let Some(r) = s.next().await {
        r.unwrap();
    }
}

/// Evaluation results: written once, indexed, fed to retention; retention deletes what the
/// plan says (manifest first), protects the newest checkpoint that verifies, and removes
/// old uncommitted folders.
pub async fn eval_and_retention(store: &Store, run: &str) {
    let steps = [500u64, 1000, 1500, 2000, 2500, 3000];
    for &s in &steps {
        store
            .write_checkpoint(meta(run, s), trainer_parts(s, 3000))
            .await
            .unwrap();
    }
    let abs_rel = [
        (500u64, 0.20),
        (1000, 0.15),
        (1500, 0.11),
        (2000, 0.12),
        (2500, 0.13),
    ];
    for (step, v) in abs_rel {
        let info = store.checkpoint_info(run, step).await.unwrap();
        let mut r = EvalResult::new(&info, BTreeMap::from([("eigen/abs_rel".to_string(), v)]));
        r.details = serde_json::json!({"splits": ["eigen"]});
        store
            .put_eval_file(run, step, "report.md", format!("abs_rel {v}").into_bytes())
            .await
            .unwrap();
        store.write_eval_result(&r).await.unwrap();
        let again = store.write_eval_result(&r).await.unwrap_err();
        assert!(again.is_already_exists(), "evaluated once: {again}");
        let r2 = r.clone();
        let index = store
            .update_eval_index(run, move |i| i.insert(&r2))
            .await
            .unwrap();
        assert!(index.results.contains_key(&step));
        assert_eq!(store.read_eval_result(run, step).await.unwrap(), Some(r));
    }
    assert_eq!(store.read_eval_result(run, 3000).await.unwrap(), None);
    let index = store.read_eval_index(run).await.unwrap().unwrap();
    assert_eq!(index.results.len(), 5);
    assert_eq!(index.metric("eigen/abs_rel")[&1500], 0.11);
    assert!(store
        .put_eval_file(run, 500, "results.json", vec![])
        .await
        .is_err());

    // An uncommitted folder older than the newest checkpoint (a killed writer's parts) and
    // one newer (an upload in progress).
    let mut w = store.begin_checkpoint(meta(run, 1200)).await.unwrap();
    w.put_part("model.bpk", vec![1u8; 10]).await.unwrap();
    drop(w);
    let mut w = store.begin_checkpoint(meta(run, 9000)).await.unwrap();
    w.put_part("model.bpk", vec![1u8; 10]).await.unwrap();
    drop(w);

    let policy = RetentionPolicy {
        keep_last: 2,
        keep_every: Some(1000),
        keep_best: Some(KeepBest {
            n: 1,
            metric: "eigen/abs_rel".into(),
            goal: Goal::LowerIsBetter,
        }),
        keep_unevaluated: true,
    };
    let metrics = index.metric("eigen/abs_rel");
    assert_eq!(plan_retention(&steps, &policy, &metrics), [500]);
    // Metrics read from the index (None).
    let report = store.apply_retention(run, &policy, None).await.unwrap();
    assert_eq!(report.deleted, [500]);
    assert_eq!(report.kept, [1000, 1500, 2000, 2500, 3000]);
    assert_eq!(report.protected, Some(3000));
    assert_eq!(report.orphans_removed, [1200]);
    assert!(!exists(store, &layout::part_key(run, 500, "model.bpk")).await);
    assert!(!exists(store, &layout::eval_key(run, 500, "results.json")).await);
    assert!(!exists(store, &layout::part_key(run, 1200, "model.bpk")).await);
    assert!(exists(store, &layout::part_key(run, 9000, "model.bpk")).await);
    assert!(
        store
            .read_eval_index(run)
            .await
            .unwrap()
            .unwrap()
            .results
            .contains_key(&500),
        "the index keeps history"
    );

    // The newest checkpoint is corrupt: keep_last 1 would keep only it, but the newest one
    // that verifies (2500) is protected.
    flip_byte(store, &layout::part_key(run, 3000, "model.bpk"), 0).await;
    let last_one = RetentionPolicy {
        keep_last: 1,
        ..Default::default()
    };
    let report = store.apply_retention(run, &last_one, None).await.unwrap();
    assert_eq!(report.protected, Some(2500));
    assert_eq!(report.deleted, [1000, 1500, 2000]);
    assert_eq!(report.kept, [2500, 3000]);
    let left: Vec<u64> = store
        .list_checkpoints(run)
        .await
        .unwrap()
        .iter()
        .map(|c| c.step)
        .collect();
    assert_eq!(left, [2500, 3000]);
    assert_eq!(
        store
            .latest_valid(run)
            .await
            .unwrap()
            .checkpoint
            .unwrap()
            .info
            .step,
        2500
    );
}
