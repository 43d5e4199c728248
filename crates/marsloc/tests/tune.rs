//! `marsloc tune` on a small real grid (killed midway and resumed) and
//! `marsloc resources` on two widths.

mod common;

use common::{data, marsloc};
use predicates::prelude::PredicateBooleanExt;
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

fn grid(dir: &std::path::Path) -> std::path::PathBuf {
    grid_with(dir, 2, r#"["symconv", "conv"]"#)
}

/// The test grid with `repeats` and the model inputs `inputs` (a TOML list).
fn grid_with(dir: &std::path::Path, repeats: usize, inputs: &str) -> std::path::PathBuf {
    let text = format!(
        r#"repeats = {repeats}
seed = 5
[model]
alpha = 0.35
local_cells = 32
global_cells = 32
input = {inputs}
[sim]
map_length_m = 32.0
shift_std_m = 6.0
[train]
optimizer = "adam"
learning_rate = [1e-3, 1e-4]
batch_size = 4
epochs = 2
steps_per_epoch = 2
validation_pairs = 8
[data]
train = ["synth:1"]
validation = "{}"
synth_cells = 128
"#,
        data("gale_hirise_1m.tif").display()
    );
    let p = dir.join(format!("grid-{repeats}.toml"));
    std::fs::write(&p, text).unwrap();
    p
}

#[test]
fn a_killed_search_resumes_without_redoing_finished_runs() {
    let dir = tempfile::tempdir().unwrap();
    let g = grid(dir.path());
    let out = dir.path().join("tune");
    let mut child = Command::new(assert_cmd::cargo::cargo_bin("marsloc"))
        .args(["tune", "--grid"])
        .arg(&g)
        .arg("--out")
        .arg(&out)
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .unwrap();
    let first = out.join("runs/001-r1/model/model.toml");
    let t = Instant::now();
    while !first.exists() {
        assert!(t.elapsed() < Duration::from_secs(300), "no run finished");
        std::thread::sleep(Duration::from_millis(20));
    }
    child.kill().unwrap();
    child.wait().unwrap();
    let stamp = std::fs::metadata(&first).unwrap().modified().unwrap();
    let res = marsloc()
        .args(["tune", "--grid"])
        .arg(&g)
        .arg("--out")
        .arg(&out)
        .output()
        .unwrap();
    let stdout = String::from_utf8_lossy(&res.stdout);
    assert!(
        res.status.success(),
        "{}",
        String::from_utf8_lossy(&res.stderr)
    );
    assert!(stdout.contains("8 runs"), "{stdout}");
    let reused: usize = stdout
        .split(" runs (")
        .nth(1)
        .unwrap()
        .split(' ')
        .next()
        .unwrap()
        .parse()
        .unwrap();
    assert!(reused >= 1, "{stdout}");
    // The finished run was not trained again.
    assert_eq!(
        std::fs::metadata(&first).unwrap().modified().unwrap(),
        stamp
    );
    let csv = std::fs::read_to_string(out.join("results.csv")).unwrap();
    assert_eq!(csv.lines().count(), 9, "{csv}");
    assert!(
        csv.starts_with("run,model.input,train.learning_rate,repeat,final_val_loss"),
        "{csv}"
    );
    for f in [
        "results.md",
        "boxplot_model_input.png",
        "boxplot_train_learning_rate.png",
    ] {
        assert!(out.join(f).is_file(), "{f}");
    }
}

#[test]
fn a_search_in_shards_merges_into_the_results_of_an_unsharded_one() {
    let dir = tempfile::tempdir().unwrap();
    // Two inputs x two learning rates, once each: four runs.
    let g = grid_with(dir.path(), 1, r#"["symconv", "conv"]"#);
    let tune = |out: &std::path::Path| {
        let mut cmd = marsloc();
        cmd.args(["--threads", "1", "tune", "--grid"])
            .arg(&g)
            .arg("-o")
            .arg(out);
        cmd
    };
    let whole = dir.path().join("whole");
    tune(&whole).assert().success();
    let sharded = dir.path().join("sharded");
    // Three shards as separate processes: by flag, by Slurm's variables, by Kubernetes's.
    tune(&sharded)
        .args(["--shard", "0/3"])
        .assert()
        .success()
        .stdout(
            predicates::str::contains("shard 0/3: 2 runs")
                .and(predicates::str::contains("tune --merge")),
        );
    assert!(!sharded.join("results.csv").exists());
    tune(&sharded)
        .env("SLURM_ARRAY_TASK_ID", "1")
        .env("SLURM_ARRAY_TASK_COUNT", "3")
        .assert()
        .success()
        .stderr(predicates::str::contains("shard 1/3 from the Slurm array"));
    let merge = || {
        let mut cmd = marsloc();
        cmd.args(["tune", "--merge", "--grid"])
            .arg(&g)
            .arg("-o")
            .arg(&sharded);
        cmd
    };
    merge().assert().code(1).stderr(predicates::str::contains(
        "runs 004-r1 of 4 have not finished",
    ));
    tune(&sharded)
        .env("JOB_COMPLETION_INDEX", "2")
        .args(["--shards", "3"])
        .assert()
        .success();
    merge()
        .assert()
        .success()
        .stdout(predicates::str::contains("4 runs (4 read back"));
    // The same results but for the wall times (training is bit-reproducible at one thread).
    let table = |out: &std::path::Path| -> Vec<Vec<String>> {
        let csv = std::fs::read_to_string(out.join("results.csv")).unwrap();
        let mut rows = csv
            .lines()
            .map(|l| l.split(',').map(String::from).collect::<Vec<_>>());
        let head = rows.next().unwrap();
        let seconds = head.iter().position(|h| h == "seconds").unwrap();
        rows.map(|mut r| {
            r.remove(seconds);
            r
        })
        .collect()
    };
    assert_eq!(table(&sharded), table(&whole));
    assert_eq!(table(&whole).len(), 4);
    // More shards than runs leave one with nothing to do.
    tune(&sharded)
        .args(["--shard", "4/5"])
        .assert()
        .code(1)
        .stderr(predicates::str::contains("use at most 4 shards"));
}

#[test]
fn resources_reproduce_table_4_1_and_time_predictions() {
    let dir = tempfile::tempdir().unwrap();
    let out = marsloc()
        .args([
            "resources",
            "--alphas",
            "1.0,0.35",
            "--layer-sizes",
            "1000,0",
            "--repeats",
            "3",
            "-o",
        ])
        .arg(dir.path())
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let md = String::from_utf8_lossy(&out.stdout);
    assert!(md.contains("| 1 | 3.54 | 2.26 |"), "{md}");
    assert!(md.contains("| 0.35 | 1.69 | 0.41 |"), "{md}");
    let csv = std::fs::read_to_string(dir.path().join("resources.csv")).unwrap();
    let rows: Vec<Vec<f64>> = csv
        .lines()
        .skip(1)
        .map(|l| l.split(',').map(|x| x.parse().unwrap()).collect())
        .collect();
    assert_eq!(rows.len(), 4);
    for r in &rows {
        // f16 halves the f32 file; int8 (the file `marsloc export` writes:
        // per-channel scales, batch norm kept f32) makes it a third to a
        // quarter (a dense layer adds weights but no batch norm).
        assert!((r[4] / r[3] - 0.5).abs() < 0.02, "{r:?}");
        assert!(r[5] / r[3] > 0.25 && r[5] / r[3] < 0.36, "{r:?}");
        assert!(r[6] > 0.0);
    }
    assert!(dir.path().join("latency.png").is_file());
}
