//! The `scipad` binary end to end: render a tiny synthetic set, inspect it through the real
//! readers, and fail clearly on bad input.

use std::process::Command;

fn scipad() -> Command {
    let mut c = Command::new(env!("CARGO_BIN_EXE_scipad"));
    c.env("RUST_LOG", "warn");
    c
}

#[test]
fn synth_then_inspect_reads_the_dataset_back() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("ds");
    let synth = scipad()
        .args([
            "synth", "--preset", "tiny", "--drives", "1", "--frames", "5", "--seed", "3", "--out",
        ])
        .arg(&out)
        .output()
        .unwrap();
    assert!(
        synth.status.success(),
        "synth failed: {}",
        String::from_utf8_lossy(&synth.stderr)
    );
    let text = String::from_utf8_lossy(&synth.stdout);
    assert!(
        text.contains("1 drives x 5 frames"),
        "unexpected summary:\n{text}"
    );

    let inspect = scipad()
        .args(["inspect", "--size", "32x160", "--samples", "2"])
        .arg(&out)
        .output()
        .unwrap();
    let text = String::from_utf8_lossy(&inspect.stdout);
    assert!(
        inspect.status.success(),
        "inspect failed: {}",
        String::from_utf8_lossy(&inspect.stderr)
    );
    // 5 left frames, each snippet needs -1 and +1: frames 1..=3 qualify.
    assert!(
        text.contains("snippets: 3"),
        "unexpected inspect output:\n{text}"
    );
    assert!(
        text.contains("frames 3 x 160x32"),
        "unexpected inspect output:\n{text}"
    );
}

#[test]
fn inspect_of_a_missing_folder_names_it() {
    let dir = tempfile::tempdir().unwrap();
    let missing = dir.path().join("no-such-kitti");
    let out = scipad().arg("inspect").arg(&missing).output().unwrap();
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        err.contains("no-such-kitti"),
        "error does not name the folder:\n{err}"
    );
}

#[test]
fn bad_arguments_are_rejected_with_the_flag_named() {
    let out = scipad()
        .args(["synth", "--out", "x", "--preset", "huge"])
        .output()
        .unwrap();
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("--preset") && err.contains("huge"), "{err}");

    let out = scipad()
        .args(["inspect", "somewhere", "--size", "192by640"])
        .output()
        .unwrap();
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("--size"));
}

#[test]
fn params_prints_every_network() {
    let out = scipad()
        .args(["params", "--size", "tiny"])
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let text = String::from_utf8_lossy(&out.stdout);
    for name in ["DepthNet", "PoseNet"] {
        assert!(text.contains(name), "`{name}` missing from:\n{text}");
    }
}
