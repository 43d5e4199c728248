//! Sizes past the documented limits are refused before any work, with one
//! line naming the flag and the size, exit code 1 and nothing written: an
//! absurd argument must never abort on an allocation or fill a disk.

mod common;

use common::{data, files_in, marsloc};
use predicates::prelude::*;
use std::path::Path;

/// Runs `args`, expecting exit 1 with every one of `what` in one line of
/// stderr, and no new file in `dir`.
fn refused(dir: &Path, args: &[&str], what: &[&str]) {
    let before = files_in(dir);
    let out = marsloc()
        .current_dir(dir)
        .args(args)
        .timeout(std::time::Duration::from_secs(60))
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(1), "{args:?}: {err}");
    assert_eq!(err.trim().lines().count(), 1, "{args:?}: {err}");
    for w in what {
        assert!(err.contains(w), "{args:?}: {err} lacks {w}");
    }
    assert_eq!(files_in(dir), before, "{args:?} left files behind");
}

#[test]
fn absurd_sizes_are_refused_before_any_work() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    // Terrain with cells so large that it would hold ~1e20 craters, or so
    // many cells that it would need hundreds of GB.
    refused(
        d,
        &[
            "sim",
            "terrain",
            "--size",
            "64",
            "--resolution",
            "1e9",
            "-o",
            "x.tif",
        ],
        &["craters and rocks", "over the limit"],
    );
    refused(
        d,
        &["sim", "terrain", "--size", "200000", "-o", "x.tif"],
        &["200000 x 200000 terrain", "over the limit of 4 GiB"],
    );
    // A point cloud rasterized at 1 cm.
    let ply = data("quebec_lidar_points.ply");
    refused(
        d,
        &[
            "dem",
            "convert",
            ply.to_str().unwrap(),
            "--resolution",
            "0.01",
            "-o",
            "x.tif",
        ],
        &[
            "quebec_lidar_points.ply",
            "over the limit of 4 GiB",
            "coarser --resolution",
        ],
    );
    // A raster resampled to 1 mm.
    let gale = data("gale_hirise_1m.tif");
    refused(
        d,
        &[
            "dem",
            "convert",
            gale.to_str().unwrap(),
            "--resolution",
            "0.001",
            "-o",
            "x.tif",
        ],
        &["resampling to 0.001 m", "over the limit"],
    );
    // A search window of a million kilometres.
    marsloc()
        .current_dir(d)
        .args([
            "sim", "terrain", "--size", "80", "--seed", "2", "-o", "l.tif",
        ])
        .assert()
        .success();
    refused(
        d,
        &[
            "localize",
            "--dem",
            gale.to_str().unwrap(),
            "--local",
            "l.tif",
            "--prior",
            "8142745,-276785",
            "--window",
            "1e9",
        ],
        &[
            "search window is 1000000000 orbital cells a side",
            "the most is 4096",
        ],
    );
    // An export of 100 million pairs (over 5 TB).
    refused(
        d,
        &[
            "dataset",
            "export",
            "--dem",
            gale.to_str().unwrap(),
            "--count",
            "100000000",
            "-o",
            "pairs",
        ],
        &[
            "--count 100000000",
            "GB",
            "over the 16 GiB limit",
            "--force",
        ],
    );
    assert_eq!(files_in(d), ["l.tif"]);
}

#[test]
fn the_limits_leave_real_work_alone() {
    // The point cloud rasterized at 1 m, as a user converts it, is well
    // inside the limit.
    let dir = tempfile::tempdir().unwrap();
    marsloc()
        .args(["dem", "convert"])
        .arg(data("quebec_lidar_points.ply"))
        .args(["--resolution", "1", "-o"])
        .arg(dir.path().join("q.tif"))
        .assert()
        .success()
        .stderr(predicate::str::contains("wrote"));
}

#[test]
fn a_missing_dem_is_named_once() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    for args in [
        &[
            "localize",
            "--dem",
            "no-such.tif",
            "--local",
            "l.tif",
            "--prior",
            "0,0",
        ][..],
        &[
            "evaluate",
            "--dem",
            "no-such.tif",
            "--methods",
            "ncc",
            "--count",
            "2",
            "-o",
            "out",
        ][..],
    ] {
        refused(d, args, &["no-such.tif"]);
        let out = marsloc().current_dir(d).args(args).output().unwrap();
        let err = String::from_utf8_lossy(&out.stderr);
        assert_eq!(err.matches("no-such.tif").count(), 1, "{args:?}: {err}");
    }
}
