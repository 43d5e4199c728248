//! `marsloc localize`, `evaluate` and `demo` on real and synthesized
//! terrain: fixes land on the true position, bad input is refused clearly,
//! and flat terrain is rejected rather than fixed with confidence.

mod common;

use common::{assert_same_fix, data, marsloc, terrain};
use marsloc_core::io::{ReadOptions, read_dem, write_raster};
use marsloc_core::window::window_at_world;
use predicates::prelude::PredicateBooleanExt;
use predicates::str::contains;
use std::path::Path;

/// Cuts an 80 x 80 local map of `global` centred at (x, y) into `out`.
fn cut_local(global: &Path, x: f64, y: f64, out: &Path, flatten: bool, all_nan: bool) {
    let g = read_dem(global, &ReadOptions::default()).unwrap().raster;
    let mut l = window_at_world(&g, x, y, 80, 80).unwrap();
    if flatten || all_nan {
        let v = if all_nan { f32::NAN } else { 1.0 };
        l = l.with_data(vec![v; 80 * 80]).unwrap();
    }
    write_raster(&l, out).unwrap();
}

fn fix_json(args: &[&str]) -> serde_json::Value {
    let out = marsloc().args(args).output().unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    serde_json::from_slice(&out.stdout).unwrap()
}

#[test]
fn localize_finds_a_crop_of_the_real_dtm_and_refuses_bad_input() {
    let dir = tempfile::tempdir().unwrap();
    let g = data("gale_hirise_1m.tif");
    let gs = g.to_str().unwrap();
    // A crop centred 12 m east and 9 m south of the prior.
    let (x0, y0) = (8142406.0 + 170.0, -276455.0 - 170.0);
    let truth = (x0 + 12.0, y0 - 9.0);
    let local = dir.path().join("local.tif");
    cut_local(&g, truth.0, truth.1, &local, false, false);
    let ls = local.to_str().unwrap();
    let prior = format!("{x0},{y0}");
    let t = format!("{},{}", truth.0, truth.1);
    let heat = dir.path().join("heat.png");
    for method in ["ncc", "census"] {
        for search in ["full", "coarse", "particles"] {
            let v = fix_json(&[
                "localize",
                "--global",
                gs,
                "--local",
                ls,
                "--prior",
                &prior,
                "--method",
                method,
                "--search",
                search,
                "--truth",
                &t,
                "--json",
                "--heatmap",
                heat.to_str().unwrap(),
            ]);
            let e = v["error_m"].as_f64().unwrap();
            assert!(e < 1.5, "{method}/{search}: {v}");
            assert_eq!(v["accepted"], true, "{method}/{search}: {v}");
            if search != "full" {
                assert!(v["evaluations"].as_u64().unwrap() < 10_000, "{v}");
            }
        }
    }
    assert!(heat.is_file());
    // Yaw search on the unrotated map still finds it.
    let v = fix_json(&[
        "localize",
        "--global",
        gs,
        "--local",
        ls,
        "--prior",
        &prior,
        "--yaw-range",
        "4",
        "--yaw-step",
        "2",
        "--truth",
        &t,
        "--json",
    ]);
    assert!(v["error_m"].as_f64().unwrap() < 1.5, "{v}");
    assert_eq!(v["yaw_deg"], 0.0, "{v}");
    assert_eq!(v["evaluations"], 5 * 10_000, "{v}");
    // Yaw works with the coarse search too (it used to be ignored there);
    // --dem is the orbital map's flag (--global, the old one, still works).
    let v = fix_json(&[
        "localize",
        "--dem",
        gs,
        "--local",
        ls,
        "--prior",
        &prior,
        "--search",
        "coarse",
        "--coarse-step",
        "3",
        "--yaw-range",
        "4",
        "--yaw-step",
        "2",
        "--truth",
        &t,
        "--json",
    ]);
    assert!(v["error_m"].as_f64().unwrap() < 1.5, "{v}");
    assert!(v["yaw_deg"].is_number(), "{v}");
    let n = v["evaluations"].as_u64().unwrap();
    assert!(n > 5 * 100 && n < 5 * 10_000, "{v}");
    // A method or a search that does not exist is a usage error naming the choices.
    marsloc()
        .args([
            "localize", "--global", gs, "--local", ls, "--prior", &prior, "--method", "sift",
        ])
        .assert()
        .code(2)
        .stderr(contains("census"));

    // Bad input: a window smaller than the local map, a prior outside the DEM, an all-NaN map.
    marsloc()
        .args([
            "localize", "--global", gs, "--local", ls, "--prior", &prior, "--window", "50",
        ])
        .assert()
        .failure()
        .stderr(contains("larger than the 50 m search window"));
    marsloc()
        .args(["localize", "--global", gs, "--local", ls, "--prior", "0,0"])
        .assert()
        .failure()
        .stderr(contains("lies outside the orbital map"));
    let nan = dir.path().join("nan.tif");
    cut_local(&g, truth.0, truth.1, &nan, false, true);
    marsloc()
        .args([
            "localize",
            "--global",
            gs,
            "--local",
            nan.to_str().unwrap(),
            "--prior",
            &prior,
        ])
        .assert()
        .failure()
        .stderr(contains("nan.tif").and(contains("no valid cell")));
    marsloc()
        .args([
            "localize", "--global", gs, "--local", ls, "--prior", &prior, "--method", "nn",
        ])
        .assert()
        .failure()
        .stderr(contains("--model"));
    // Flat terrain: rejected, never a confident fix.
    let flat = dir.path().join("flat.tif");
    cut_local(&g, truth.0, truth.1, &flat, true, false);
    // Without GA SLAM's feature criterion (`--min-feature-fraction 0`)
    // the flat map is tried, and the score map's own rules still reject it.
    for (method, criterion) in [
        ("ncc", "0.05"),
        ("census", "0.05"),
        ("ncc", "0"),
        ("census", "0"),
    ] {
        let v = fix_json(&[
            "localize",
            "--global",
            gs,
            "--local",
            flat.to_str().unwrap(),
            "--prior",
            &prior,
            "--method",
            method,
            "--min-feature-fraction",
            criterion,
            "--json",
        ]);
        assert_eq!(v["accepted"], false, "{v}");
        let relief = v["reason"].as_str().unwrap().contains("too little relief");
        assert_eq!(relief, criterion != "0", "{v}");
    }
    marsloc()
        .args(["localize", "--global", gs, "--local", ls, "--prior", &prior])
        .args(["--min-feature-fraction", "1.5"])
        .assert()
        .failure()
        .stderr(
            contains("--min-feature-fraction")
                .and(contains("must be a fraction from 0 to 1, got 1.5")),
        );
}

#[test]
fn evaluate_reports_every_method_and_demo_runs_without_files() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("report");
    marsloc()
        .args(["evaluate", "--dem"])
        .arg(data("gale_hirise_1m.tif"))
        .args(["--count", "6", "--methods", "ncc,census", "-o"])
        .arg(&out)
        .assert()
        .success()
        .stdout(contains("| ncc |").and(contains("| census |")));
    let v: serde_json::Value =
        serde_json::from_slice(&std::fs::read(out.join("report.json")).unwrap()).unwrap();
    assert_eq!(v["fixes"].as_array().unwrap().len(), 12);
    assert_eq!(v["summary"].as_array().unwrap().len(), 2);
    // The report says how it was made: version, seed, search, simulation.
    assert_eq!(v["version"], env!("CARGO_PKG_VERSION"));
    assert_eq!(v["seed"], 0);
    assert_eq!(
        v["search_config"]["strategy"]["kind"], "full",
        "{}",
        v["search_config"]
    );
    assert_eq!(v["sim"]["map_length_m"], 80.0, "{}", v["sim"]);
    for f in [
        "report.md",
        "errors_cdf.png",
        "errors_box.png",
        "heatmap_ncc_1.png",
    ] {
        assert!(out.join(f).is_file(), "{f}");
    }
    // census localizes real HiRISE local maps to within 2 m most of the time.
    let census = &v["summary"][1];
    assert!(census["within_2m"].as_f64().unwrap() >= 0.5, "{census}");
    // Acceptance other than the defaults is recorded and said.
    let lenient = dir.path().join("lenient");
    marsloc()
        .args(["evaluate", "--dem"])
        .arg(data("gale_hirise_1m.tif"))
        .args([
            "--count",
            "2",
            "--methods",
            "ncc",
            "--min-feature-fraction",
            "0",
            "--accept-window-edge",
            "-o",
        ])
        .arg(&lenient)
        .assert()
        .success()
        .stdout(contains(
            "Acceptance differs from the defaults: GA SLAM's feature criterion off; fixes on the \
             window's edge accepted.",
        ));
    let v: serde_json::Value =
        serde_json::from_slice(&std::fs::read(lenient.join("report.json")).unwrap()).unwrap();
    assert_eq!(v["acceptance"]["min_feature_fraction"], 0.0, "{v}");
    assert!(
        !std::fs::read_to_string(out.join("report.md"))
            .unwrap()
            .contains("Acceptance differs")
    );

    // A rover log: recorded local maps around drifted poses, scored
    // against the true positions the log keeps.
    let log = dir.path().join("log");
    marsloc()
        .args(["sim", "traverse", "--dem"])
        .arg(data("gale_hirise_1m.tif"))
        .args(["--traverses", "1", "--poses", "8", "--seed", "2", "-o"])
        .arg(&log)
        .assert()
        .success();
    let from_log = dir.path().join("from_log");
    marsloc()
        .args(["evaluate", "--log"])
        .arg(&log)
        .args(["--methods", "census", "-o"])
        .arg(&from_log)
        .assert()
        .success()
        .stdout(contains("recorded local maps of the rover log").and(contains("| census |")));
    let v: serde_json::Value =
        serde_json::from_slice(&std::fs::read(from_log.join("report.json")).unwrap()).unwrap();
    let census = &v["summary"][0];
    assert!(census["within_5m"].as_f64().unwrap() >= 0.5, "{census}");
    // --dem and --log together are refused.
    marsloc()
        .args(["evaluate", "--log"])
        .arg(&log)
        .arg("--dem")
        .arg(data("gale_hirise_1m.tif"))
        .args(["-o"])
        .arg(&from_log)
        .assert()
        .failure();

    let demo = dir.path().join("demo");
    marsloc()
        .args(["demo", "--count", "2", "-o"])
        .arg(&demo)
        .assert()
        .success()
        .stdout(
            contains("ncc: found")
                .and(contains("nn: found"))
                .and(contains("error")),
        );
    let v: serde_json::Value =
        serde_json::from_slice(&std::fs::read(demo.join("report.json")).unwrap()).unwrap();
    // The evaluation runs dense, ncc and census; the thesis network has
    // its one (coarse) fix, reported in report.md.
    let models = v["models"].as_array().unwrap();
    assert_eq!(models.len(), 1, "{}", v["models"]);
    assert_eq!(models[0]["method"], "dense");
    assert_eq!(
        models[0]["model"]["fingerprint"].as_str().unwrap().len(),
        16
    );
    for f in [
        "terrain.png",
        "window.png",
        "heatmap_dense.png",
        "heatmap_ncc.png",
        "heatmap_census.png",
        "model/model.toml",
        "model/model.safetensors",
        "dense-model/model.toml",
        "report.md",
    ] {
        assert!(demo.join(f).is_file(), "{f}");
    }
    let report = std::fs::read_to_string(demo.join("report.md")).unwrap();
    for part in [
        "## One fix",
        "](terrain.png)",
        "](window.png)",
        "[heatmap_census.png](heatmap_census.png)",
        "| nn | coarse",
        "## marsloc evaluation on synthesized terrain",
        "| census |",
    ] {
        assert!(report.contains(part), "{part} not in report.md:\n{report}");
    }
}

#[test]
fn the_embedding_cache_gives_the_same_fix_as_the_network() {
    let dir = tempfile::tempdir().unwrap();
    let cfg = dir.path().join("tiny.toml");
    std::fs::write(
        &cfg,
        format!(
            "[model]\nalpha = 0.35\nlocal_cells = 32\nglobal_cells = 32\n[sim]\nmap_length_m = 32.0\nshift_std_m = 6.0\n\
             [train]\nbatch_size = 4\nepochs = 1\nsteps_per_epoch = 2\nvalidation_pairs = 4\n\
             [data]\ntrain = [\"synth:1\"]\nvalidation = \"{}\"\nsynth_cells = 128\n",
            data("gale_hirise_1m.tif").display()
        ),
    )
    .unwrap();
    let run = dir.path().join("run");
    marsloc()
        .args(["train", "--quiet", "--config"])
        .arg(&cfg)
        .arg("--output")
        .arg(&run)
        .assert()
        .success();
    let g = dir.path().join("g.tif");
    terrain(&g, 72, 4);
    let local = dir.path().join("l.tif");
    cut_local_n(&g, 38.0, 33.0, &local, 32);
    let emb = dir.path().join("g.emb");
    let model = run.join("model");
    marsloc()
        .args(["embed", "--dem"])
        .arg(&g)
        .arg("--model")
        .arg(&model)
        .arg("-o")
        .arg(&emb)
        .assert()
        .success()
        .stdout(contains("72 x 72 candidates"));
    let base = [
        "localize",
        "--global",
        g.to_str().unwrap(),
        "--local",
        local.to_str().unwrap(),
        "--prior",
        "36,36",
        "--window",
        "40",
        "--method",
        "nn",
        "--model",
        model.to_str().unwrap(),
        "--min-score",
        "0",
        "--json",
    ];
    let plain = fix_json(&base);
    let mut with: Vec<&str> = base.to_vec();
    with.extend(["--embeddings", emb.to_str().unwrap()]);
    let cached = fix_json(&with);
    assert_same_fix(&plain, &cached, 0.01);
    let (a, b) = (
        plain["score"].as_f64().unwrap(),
        cached["score"].as_f64().unwrap(),
    );
    // The cache holds f16 values: scores move by a few 1e-4 at most.
    assert!((a - b).abs() < 2e-3, "{a} {b}");
    // Projected onto 8 principal directions: a fix from 9 values a candidate.
    let small = dir.path().join("g8.emb");
    marsloc()
        .args(["embed", "--dims", "8", "--dem"])
        .arg(&g)
        .arg("--model")
        .arg(&model)
        .arg("-o")
        .arg(&small)
        .assert()
        .success()
        .stdout(contains("9 values each").and(contains("projected from")));
    assert!(std::fs::metadata(&small).unwrap().len() < std::fs::metadata(&emb).unwrap().len() / 10);
    let mut projected: Vec<&str> = base.to_vec();
    projected.extend(["--embeddings", small.to_str().unwrap()]);
    let fix = fix_json(&projected);
    assert!(fix["score"].as_f64().unwrap() > 0.0, "{fix}");
    for (dims, why) in [("0", "within 1.."), ("100000", "within 1..")] {
        marsloc()
            .args(["embed", "--dims", dims, "--dem"])
            .arg(&g)
            .arg("--model")
            .arg(&model)
            .arg("-o")
            .arg(dir.path().join("never.emb"))
            .assert()
            .code(1)
            .stderr(contains("--dims").and(contains(why)));
    }
    // A cache of another model is refused before any map is read (the
    // DEM named here does not exist).
    let shipped = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../models/shipped");
    let missing = dir.path().join("no-such-dem.tif");
    let mut other: Vec<&str> = with.clone();
    other[2] = missing.to_str().unwrap();
    other[12] = shipped.to_str().unwrap();
    marsloc()
        .args(&other)
        .assert()
        .failure()
        .stderr(contains("g.emb").and(contains("made by another model")));
    // A damaged cache is refused, naming the file.
    std::fs::write(&emb, b"MLEMB1\n\x05\x00\x00\x00{oops").unwrap();
    marsloc()
        .args(&with)
        .assert()
        .failure()
        .stderr(contains("g.emb").and(contains("embedding file")));
    // A DEM smaller than the global patch has no candidate worth embedding.
    let tiny = dir.path().join("tiny.tif");
    marsloc()
        .args(["sim", "terrain", "--size", "20", "-o"])
        .arg(&tiny)
        .assert()
        .success();
    let never = dir.path().join("never.emb");
    marsloc()
        .args(["embed", "--dem"])
        .arg(&tiny)
        .arg("--model")
        .arg(&model)
        .arg("-o")
        .arg(&never)
        .assert()
        .code(1)
        .stderr(contains("20 x 20 cells, smaller than the model's 32 x 32"));
    assert!(!never.exists());
}

fn cut_local_n(global: &Path, x: f64, y: f64, out: &Path, n: usize) {
    let g = read_dem(global, &ReadOptions::default()).unwrap().raster;
    write_raster(&window_at_world(&g, x, y, n, n).unwrap(), out).unwrap();
}
