//! Local maps at another cell size than the orbital map (the thesis's
//! future work), end to end from the CLI: `localize` and `evaluate` resample
//! them to what each method needs and say so, a network uses the cell sizes
//! it was trained at, and a rover log's pose localizes in the map frame
//! without hand arithmetic.

mod common;

use common::{data, files_in, json_of, marsloc};
use marsloc_core::io::{ReadOptions, read_dem, write_raster};
use marsloc_core::resample::resample_area;
use marsloc_core::window::window_at_world;
use predicates::str::contains;
use std::path::Path;

/// Gale's corner plus (170, -170) m: the prior of these tests.
const PRIOR: (f64, f64) = (8142406.0 + 170.0, -276455.0 - 170.0);

/// An 80 x 80 m crop of gale centred at `at`, written at `res` metres per cell.
fn local_at(at: (f64, f64), res: f64, out: &Path) {
    let g = read_dem(data("gale_hirise_1m.tif"), &ReadOptions::default())
        .unwrap()
        .raster;
    let crop = window_at_world(&g, at.0, at.1, 80, 80).unwrap();
    write_raster(&resample_area(&crop, res).unwrap(), out).unwrap();
}

#[test]
fn localize_resamples_a_local_map_of_any_cell_size_and_says_so() {
    let dir = tempfile::tempdir().unwrap();
    let truth = (PRIOR.0 + 12.0, PRIOR.1 - 9.0);
    let (prior, t) = (
        format!("{},{}", PRIOR.0, PRIOR.1),
        format!("{},{}", truth.0, truth.1),
    );
    for res in [0.5, 2.0] {
        let local = dir.path().join(format!("local_{res}.tif"));
        local_at(truth, res, &local);
        for method in ["ncc", "census"] {
            let v = json_of(
                marsloc()
                    .args(["localize", "--dem"])
                    .arg(data("gale_hirise_1m.tif"))
                    .arg("--local")
                    .arg(&local)
                    .args(["--prior", &prior, "--truth", &t, "--method", method])
                    .arg("--json"),
            );
            assert_eq!(v["accepted"], true, "{method} at {res} m: {v}");
            assert_eq!(v["resampled"]["from_m"], res, "{v}");
            assert_eq!(v["resampled"]["to_m"], 1.0, "{v}");
            // 2 m cells hold less detail: within one of them.
            let error = v["error_m"].as_f64().unwrap();
            assert!(error < 2.0 * res.max(1.0), "{method} at {res} m: {error}");
        }
    }
    // The text output says so too; a map at the DEM's own cells does not.
    marsloc()
        .args(["localize", "--dem"])
        .arg(data("gale_hirise_1m.tif"))
        .arg("--local")
        .arg(dir.path().join("local_0.5.tif"))
        .args(["--prior", &prior, "--method", "census"])
        .assert()
        .success()
        .stdout(contains("local map resampled from 0.5 m to 1 m"));
}

#[test]
fn evaluate_simulates_local_maps_and_the_orbital_map_at_the_configs_cells() {
    let dir = tempfile::tempdir().unwrap();
    let run = |config: &str, name: &str| {
        let cfg = dir.path().join(format!("{name}.toml"));
        std::fs::write(&cfg, config).unwrap();
        let out = dir.path().join(name);
        let status = marsloc()
            .args(["evaluate", "--dem"])
            .arg(data("gale_hirise_1m.tif"))
            .args(["--count", "6", "--seed", "3", "--methods", "census"])
            .arg("--config")
            .arg(&cfg)
            .arg("-o")
            .arg(&out)
            .output()
            .unwrap();
        (status, out)
    };
    // Local maps at 2 m on the 1 m DEM (the old code refused them).
    let (status, out) = run("map_length_m = 80.0\nresolution_m = 2.0\n", "coarse");
    assert!(
        status.status.success(),
        "{}",
        String::from_utf8_lossy(&status.stderr)
    );
    let report: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("report.json")).unwrap()).unwrap();
    assert!(
        report["described"]
            .as_str()
            .unwrap()
            .contains("at 2 m per cell"),
        "{report}"
    );
    assert_eq!(report["sim"]["resolution_m"], 2.0, "{report}");
    let census = &report["summary"][0];
    assert_eq!(census["fixes"], 6, "{report}");
    assert!(census["median_m"].as_f64().unwrap() < 3.0, "{report}");
    // An orbital map coarser than the DEM: resampled once, errors in its cells.
    let (status, out) = run(
        "[sim]\nmap_length_m = 80.0\nresolution_m = 1.0\nglobal_resolution_m = 2.0\n",
        "orbital",
    );
    assert!(
        status.status.success(),
        "{}",
        String::from_utf8_lossy(&status.stderr)
    );
    let md = std::fs::read_to_string(out.join("report.md")).unwrap();
    assert!(md.contains("on a 2 m orbital map"), "{md}");
    // A field evaluate does not use is refused by name, and leaves nothing.
    let (status, out) = run("map_length_m = 80.0\nshift_std_m = 15.0\n", "unused");
    assert!(!status.status.success());
    let err = String::from_utf8_lossy(&status.stderr);
    assert!(
        err.contains("sim.shift_std_m is not used by evaluate"),
        "{err}"
    );
    assert!(!out.exists());
    let (status, _) = run("[sim]\nmap_length_m = 80.0\n[train]\nepochs = 3\n", "table");
    assert!(!status.status.success());
    assert!(String::from_utf8_lossy(&status.stderr).contains("train is not used by evaluate"));
    assert!(
        files_in(dir.path())
            .iter()
            .all(|f| f.ends_with(".toml") || f == "coarse" || f == "orbital")
    );
}

#[test]
fn a_traverse_pose_localizes_in_the_map_frame_with_no_hand_arithmetic() {
    let dir = tempfile::tempdir().unwrap();
    let log = dir.path().join("log");
    marsloc()
        .args(["sim", "traverse", "--dem"])
        .arg(data("gale_hirise_1m.tif"))
        .arg("-o")
        .arg(&log)
        .args(["--traverses", "1", "--poses", "8", "--seed", "3"])
        .assert()
        .success();
    let mut accepted = 0;
    for pose in 1..8 {
        let v = json_of(marsloc().arg("localize").arg("--log").arg(&log).args([
            "--pose",
            &pose.to_string(),
            "--method",
            "census",
            "--json",
        ]));
        // The truth comes from the log, in the map frame: a fix lands on it.
        if v["accepted"] == true {
            accepted += 1;
            let e = v["error_m"].as_f64().unwrap();
            assert!(e < 2.0, "pose {pose}: {v}");
        }
    }
    assert!(accepted >= 4, "{accepted} of 7 poses accepted");
    // The log's files are inputs: a heatmap over its orbital map is refused.
    let global = std::fs::read(log.join("global.tif")).unwrap();
    marsloc()
        .arg("localize")
        .arg("--log")
        .arg(&log)
        .args(["--pose", "3", "--heatmap"])
        .arg(log.join("global.tif"))
        .assert()
        .failure()
        .stderr(contains("is the input"));
    assert_eq!(std::fs::read(log.join("global.tif")).unwrap(), global);
    marsloc()
        .arg("localize")
        .arg("--log")
        .arg(&log)
        .args(["--pose", "99"])
        .assert()
        .failure()
        .stderr(contains("no pose 99 in poses.csv"));
    marsloc()
        .arg("localize")
        .arg("--log")
        .arg(&log)
        .assert()
        .failure()
        .stderr(contains("--pose"));
}

#[test]
fn a_network_uses_the_cells_it_was_trained_at() {
    let dir = tempfile::tempdir().unwrap();
    // 0.5 m local maps (64 cells, 32 m) against 1 m orbital patches.
    let cfg = dir.path().join("fine.toml");
    std::fs::write(
        &cfg,
        format!(
            r#"seed = 5
[model]
alpha = 0.35
local_cells = 64
global_cells = 32
[sim]
map_length_m = 32.0
resolution_m = 0.5
global_resolution_m = 1.0
shift_std_m = 6.0
[train]
batch_size = 4
epochs = 1
steps_per_epoch = 2
validation_pairs = 4
[data]
train = ["synth:1"]
validation = "{}"
synth_cells = 128
"#,
            data("gale_hirise_1m.tif").display()
        ),
    )
    .unwrap();
    let run = dir.path().join("run");
    marsloc()
        .args(["train", "--quiet", "--config"])
        .arg(&cfg)
        .arg("-o")
        .arg(&run)
        .assert()
        .success();
    let model = run.join("model");
    let toml = std::fs::read_to_string(model.join("model.toml")).unwrap();
    assert!(toml.contains("[resolution]"), "{toml}");
    // A 1 m, 32 m local map: resampled to the model's 0.5 m.
    let g = read_dem(data("gale_hirise_1m.tif"), &ReadOptions::default())
        .unwrap()
        .raster;
    let local = dir.path().join("local.tif");
    write_raster(
        &window_at_world(&g, PRIOR.0 + 3.0, PRIOR.1, 32, 32).unwrap(),
        &local,
    )
    .unwrap();
    let prior = format!("{},{}", PRIOR.0, PRIOR.1);
    let v = json_of(
        marsloc()
            .args(["localize", "--dem"])
            .arg(data("gale_hirise_1m.tif"))
            .arg("--local")
            .arg(&local)
            .args(["--prior", &prior, "--window", "40", "--method", "nn"])
            .arg("--model")
            .arg(&model)
            .arg("--json"),
    );
    assert_eq!(v["resampled"]["from_m"], 1.0, "{v}");
    assert_eq!(v["resampled"]["to_m"], 0.5, "{v}");
    // An orbital map at other cells than the model's is refused, saying how to fix it.
    let coarse = dir.path().join("gale2.tif");
    write_raster(&resample_area(&g, 2.0).unwrap(), &coarse).unwrap();
    marsloc()
        .args(["localize", "--dem"])
        .arg(&coarse)
        .arg("--local")
        .arg(&local)
        .args(["--prior", &prior, "--window", "40", "--method", "nn"])
        .arg("--model")
        .arg(&model)
        .assert()
        .failure()
        .stderr(contains(
            "the model takes orbital patches at 1 m per cell and this orbital map is 2 m",
        ));
}
