//! One policy for every verb: everything is checked before anything is
//! created, and an interrupted verb removes what it had begun. Each case
//! runs in an empty directory that must stay empty.

mod common;

use common::{data, files_in, marsloc};
use std::path::Path;
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

/// Runs `args` in `dir`, expecting exit 1, `what` in the one-line error and
/// `dir` as it was.
fn fails_and_leaves_nothing(dir: &Path, args: &[&str], what: &str) {
    let before = files_in(dir);
    let out = marsloc().current_dir(dir).args(args).output().unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(1), "{args:?}: {err}");
    assert!(err.contains(what), "{args:?}: {err}");
    assert_eq!(err.trim().lines().count(), 1, "{args:?}: {err}");
    assert_eq!(files_in(dir), before, "{args:?} left files behind");
}

#[test]
fn a_failing_verb_creates_nothing() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    let gale = data("gale_hirise_1m.tif");
    let gale = gale.to_str().unwrap();
    // A bad second output: the first is not written either.
    fails_and_leaves_nothing(
        d,
        &[
            "sim",
            "terrain",
            "--size",
            "64",
            "-o",
            "ok.tif",
            "--preview",
            "nodir/x.png",
        ],
        "nodir/x.png: the directory nodir does not exist",
    );
    // An evaluation that fails on its first fix leaves no empty directory.
    fails_and_leaves_nothing(
        d,
        &[
            "evaluate",
            "--dem",
            gale,
            "--methods",
            "ncc",
            "--count",
            "2",
            "--window",
            "50",
            "-o",
            "ev",
        ],
        "larger than the 50 m search window",
    );
    // Training: a missing DEM, a device not built in, a resume of nothing.
    std::fs::write(d.join("bad.toml"), "[data]\ntrain = [\"missing.tif\"]\n").unwrap();
    fails_and_leaves_nothing(
        d,
        &["train", "--config", "bad.toml", "-o", "r1"],
        "missing.tif",
    );
    fails_and_leaves_nothing(
        d,
        &[
            "train",
            "--device",
            "no-such-device",
            "--epochs",
            "1",
            "-o",
            "r2",
        ],
        "no-such-device",
    );
    fails_and_leaves_nothing(
        d,
        &["train", "--resume", "-o", "r3"],
        "r3: no run to resume here",
    );
    // An export that fails after making its directory (no valid pair on a
    // map a 1 cm mast barely sees) removes the directory again.
    marsloc()
        .current_dir(d)
        .args([
            "sim", "terrain", "--size", "300", "--seed", "2", "-o", "t.tif",
        ])
        .assert()
        .success();
    marsloc()
        .current_dir(d)
        .args([
            "sim",
            "occlude",
            "t.tif",
            "-o",
            "dark.tif",
            "--mast-height",
            "0.01",
        ])
        .assert()
        .success();
    fails_and_leaves_nothing(
        d,
        &[
            "dataset", "export", "--dem", "dark.tif", "--count", "5", "-o", "pairs",
        ],
        "no valid pair",
    );
    assert_eq!(files_in(d), ["bad.toml", "dark.tif", "t.tif"]);
}

#[test]
fn an_interrupted_export_removes_its_partial_files_and_exits_130() {
    for signal in ["INT", "TERM"] {
        let dir = tempfile::tempdir().unwrap();
        let out = dir.path().join("pairs");
        let mut child = Command::new(assert_cmd::cargo::cargo_bin("marsloc"))
            .args(["dataset", "export", "--count", "200000", "--dem"])
            .arg(data("gale_hirise_1m.tif"))
            .arg("-o")
            .arg(&out)
            .stderr(Stdio::null())
            .spawn()
            .unwrap();
        // Wait until it is writing, then interrupt it.
        let started = Instant::now();
        while !(out.is_dir() && files_in(&out).iter().any(|f| f.ends_with(".tmp"))) {
            assert!(
                started.elapsed() < Duration::from_secs(60),
                "export never started"
            );
            std::thread::sleep(Duration::from_millis(20));
        }
        let killed = Command::new("kill")
            .args([format!("-{signal}"), child.id().to_string()])
            .status()
            .unwrap();
        assert!(killed.success());
        let status = child.wait().unwrap();
        assert_eq!(status.code(), Some(130), "SIG{signal}");
        assert!(
            files_in(dir.path()).is_empty(),
            "SIG{signal} left {:?}",
            files_in(dir.path())
        );
    }
}
