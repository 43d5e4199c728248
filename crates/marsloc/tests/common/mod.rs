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

/// The names in a directory, sorted: to check that a verb left nothing behind.
pub fn files_in(dir: &Path) -> Vec<String> {
    let mut v: Vec<String> = std::fs::read_dir(dir)
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .collect();
    v.sort();
    v
}
