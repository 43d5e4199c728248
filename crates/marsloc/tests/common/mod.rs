//! Helpers shared by the CLI tests.
#![allow(dead_code)]

use assert_cmd::Command;
use std::path::{Path, PathBuf};

/// A file of `../shared/data` (or of `$MARSLOC_SHARED_DATA`).
pub fn data(name: &str) -> PathBuf {
    let root = std::env::var_os("MARSLOC_SHARED_DATA")
        .map(PathBuf::from)
        .unwrap_or_else(|| PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../../shared/data"));
    root.join(name)
}

/// The `marsloc` binary under test, without the scheduler variables that
/// would make `evaluate` run as one shard when the tests themselves run
/// inside a Slurm array or a Kubernetes indexed job.
pub fn marsloc() -> Command {
    let mut cmd = Command::cargo_bin("marsloc").unwrap();
    for v in [
        "SLURM_ARRAY_TASK_ID",
        "SLURM_ARRAY_TASK_MIN",
        "SLURM_ARRAY_TASK_COUNT",
        "JOB_COMPLETION_INDEX",
    ] {
        cmd.env_remove(v);
    }
    cmd
}

/// `marsloc sim terrain --size SIZE --seed SEED -o PATH`, which must
/// succeed: a synthesized DEM for a test to work on.
pub fn terrain(path: &Path, size: usize, seed: u64) {
    marsloc()
        .args([
            "sim",
            "terrain",
            "--size",
            &size.to_string(),
            "--seed",
            &seed.to_string(),
            "-o",
        ])
        .arg(path)
        .assert()
        .success();
}

/// `marsloc dem info --json PATH EXTRA...`, parsed.
pub fn info_json(path: &Path, extra: &[&str]) -> serde_json::Value {
    json_of(
        marsloc()
            .args(["dem", "info", "--json"])
            .arg(path)
            .args(extra),
    )
}

/// Runs a command that prints JSON and parses it; a failure fails the test
/// with the command's stderr.
pub fn json_of(cmd: &mut Command) -> serde_json::Value {
    let out = cmd.output().unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    serde_json::from_slice(&out.stdout).unwrap()
}

/// Asserts that two fixes (`localize --json`) are the same: the same
/// decision and positions within `tol_m`. A cache's scores differ from the
/// network's by rounding (f16, int8), which moves the peak between cells by
/// far less than a cell, never its best candidate.
pub fn assert_same_fix(a: &serde_json::Value, b: &serde_json::Value, tol_m: f64) {
    let at = |v: &serde_json::Value| (v["x"].as_f64().unwrap(), v["y"].as_f64().unwrap());
    let ((ax, ay), (bx, by)) = (at(a), at(b));
    assert!((ax - bx).hypot(ay - by) <= tol_m, "{a} {b}");
    assert_eq!(a["accepted"], b["accepted"], "{a} {b}");
}

/// The names in a directory, sorted: to check that a verb left nothing behind.
pub fn files_in(dir: &Path) -> Vec<String> {
    let mut v: Vec<String> = std::fs::read_dir(dir)
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .collect();
    v.sort();
    v
}
