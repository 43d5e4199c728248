//! `marsloc evaluate --shard I/N` and `--merge`: shards run as separate
//! processes (by flag, by a Slurm array's variables, by a Kubernetes
//! indexed job's) and merged give the report of one unsharded run.

mod common;

use common::{data, marsloc};
use predicates::str::contains;
use std::path::Path;

/// `report.json` without the wall times, which differ from run to run.
fn report_without_times(dir: &Path) -> serde_json::Value {
    let mut v: serde_json::Value =
        serde_json::from_slice(&std::fs::read(dir.join("report.json")).unwrap()).unwrap();
    for f in v["fixes"].as_array_mut().unwrap() {
        f.as_object_mut().unwrap().remove("ms");
    }
    for s in v["summary"].as_array_mut().unwrap() {
        s.as_object_mut().unwrap().remove("median_ms");
    }
    v
}

#[test]
fn three_shards_merged_give_the_unsharded_report() {
    let dir = tempfile::tempdir().unwrap();
    let run = |out: &Path, seed: &str, extra: &[&str], env: &[(&str, &str)]| {
        let mut cmd = marsloc();
        cmd.args(["evaluate", "--dem"])
            .arg(data("gale_hirise_1m.tif"))
            .args([
                "--count",
                "7",
                "--methods",
                "ncc,census",
                "--search",
                "particles",
            ])
            .args(["--seed", seed])
            .args(extra)
            .arg("-o")
            .arg(out);
        for (k, v) in env {
            cmd.env(k, v);
        }
        cmd.assert()
    };
    let whole = dir.path().join("whole");
    run(&whole, "3", &[], &[]).success();
    let parts = dir.path().join("parts");
    run(&parts, "3", &["--shard", "0/3"], &[])
        .success()
        .stdout(contains("shard 0/3: cases 0..3 of 7"));
    // Not every shard has run: the merge says which are missing.
    marsloc()
        .args(["evaluate", "--merge", "-o"])
        .arg(&parts)
        .assert()
        .failure()
        .stderr(contains("shards [1, 2] of 3 have not written"));
    // A Slurm array numbered from 1 and a Kubernetes indexed job.
    run(
        &parts,
        "3",
        &[],
        &[
            ("SLURM_ARRAY_TASK_ID", "2"),
            ("SLURM_ARRAY_TASK_MIN", "1"),
            ("SLURM_ARRAY_TASK_COUNT", "3"),
        ],
    )
    .success()
    .stderr(contains("shard 1/3 from the Slurm array"));
    run(
        &parts,
        "3",
        &["--shards", "3"],
        &[("JOB_COMPLETION_INDEX", "2")],
    )
    .success();
    assert!(!parts.join("report.json").exists());
    marsloc()
        .args(["evaluate", "--merge", "-o"])
        .arg(&parts)
        .assert()
        .success()
        .stdout(contains("| census |"));
    assert_eq!(report_without_times(&parts), report_without_times(&whole));
    // The same pictures (the error plots; a particle search keeps no
    // score map for heatmaps).
    let pictures = |d: &Path| {
        let mut v: Vec<String> = std::fs::read_dir(d)
            .unwrap()
            .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
            .filter(|n| n.ends_with(".png"))
            .collect();
        v.sort();
        v
    };
    assert_eq!(pictures(&parts), pictures(&whole));
    assert!(pictures(&whole).contains(&"errors_cdf.png".to_string()));
    // With the full search, the shards holding the first three cases
    // write their heatmaps, numbered as in the whole run.
    let full = dir.path().join("full");
    for i in 0..2 {
        marsloc()
            .args(["evaluate", "--dem"])
            .arg(data("gale_hirise_1m.tif"))
            .args([
                "--count",
                "4",
                "--methods",
                "census",
                "--shard",
                &format!("{i}/2"),
                "-o",
            ])
            .arg(&full)
            .assert()
            .success();
    }
    marsloc()
        .args(["evaluate", "--merge", "-o"])
        .arg(&full)
        .assert()
        .success();
    let maps: Vec<String> = pictures(&full)
        .into_iter()
        .filter(|n| n.starts_with("heatmap_"))
        .collect();
    assert_eq!(
        maps,
        [
            "heatmap_census_1.png",
            "heatmap_census_2.png",
            "heatmap_census_3.png"
        ]
    );

    // A part of another evaluation in the directory is refused by name.
    let other = dir.path().join("other");
    run(&other, "4", &["--shard", "1/3"], &[]).success();
    std::fs::copy(
        other.join("evaluation-part-1-of-3.json"),
        parts.join("evaluation-part-1-of-3.json"),
    )
    .unwrap();
    marsloc()
        .args(["evaluate", "--merge", "-o"])
        .arg(&parts)
        .assert()
        .failure()
        .stderr(contains(
            "evaluation-part-1-of-3.json: from another evaluation",
        ));
    // More shards than cases, or a bad shard, are refused before any work.
    run(&dir.path().join("x"), "3", &["--shard", "7/9"], &[])
        .failure()
        .stderr(contains("holds none of the 7 cases"));
    run(&dir.path().join("y"), "3", &["--shard", "3/3"], &[])
        .failure()
        .stderr(contains("--shard"));
}
