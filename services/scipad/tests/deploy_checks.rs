//! The offline checks of deploy/ (issue 10): the Helm chart (lint --strict, template), strict
//! Kubernetes schema validation of everything it renders and of the plain manifests, the
//! custom resources (TrainJob, JobSet, Volcano, Kueue) against their documented fields, the
//! Dockerfile (hadolint, COPY sources), the Compose file (docker-compose config, images and
//! files from this repository), the Slurm script, and every flag they pass to a scipad
//! binary against that binary's --help. tests/deploy/check.py does the work; it needs PyPI
//! tools (.ci/run installs them). Without them this test is skipped with the reason printed,
//! and fails instead when SCIPAD_REQUIRE_PY=1 (CI).
//!
//! scipad-decode's flags are read from the binary beside scipad-worker, which `cargo test
//! --workspace` builds (scipad-decode's own tests need it).

use std::path::Path;
use std::process::Command;

#[test]
fn deploy_files_pass_the_offline_checks() {
    let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("../..");
    let script = root.join("tests/deploy/check.py");
    let bin_dir = Path::new(env!("CARGO_BIN_EXE_scipad-worker"))
        .parent()
        .expect("binary folder");
    let require = std::env::var("SCIPAD_REQUIRE_PY").is_ok_and(|v| v == "1");
    let skip_or_fail = |reason: String| {
        if require {
            panic!("SCIPAD_REQUIRE_PY=1 but the deploy checks cannot run: {reason}");
        }
        eprintln!("deploy checks skipped: {reason}");
    };
    let out = match Command::new("python3")
        .arg(&script)
        .arg("--bin-dir")
        .arg(bin_dir)
        .current_dir(&root)
        .output()
    {
        Ok(out) => out,
        Err(e) => return skip_or_fail(format!("python3 cannot be started: {e}")),
    };
    let stdout = String::from_utf8_lossy(&out.stdout);
    let stderr = String::from_utf8_lossy(&out.stderr);
    match out.status.code() {
        Some(0) => println!("{stdout}"),
        // check.py's "a tool is missing" status; stdout names each one and how to install it.
        Some(77) => skip_or_fail(stdout.into_owned()),
        _ => panic!("deploy checks failed ({}):\n{stdout}\n{stderr}", out.status),
    }
}
