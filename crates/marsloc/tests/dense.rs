//! `marsloc train` with a dense config and `localize --method dense`: the
//! shipped dense model finds a crop of the real DTM, models of the other
//! kind are refused with a clear error, and a tiny dense run trains from
//! the CLI.

mod common;

use common::{assert_same_fix, data, json_of, marsloc, terrain};
use marsloc_core::io::{ReadOptions, read_dem, write_raster};
use marsloc_core::window::window_at_world;
use predicates::prelude::PredicateBooleanExt;
use predicates::str::contains;
use std::path::PathBuf;

/// `localize --json` of `local` on `dem` with the shipped dense model, a
/// 70 m window around (100, 100), and the descriptor cache `embeddings`.
fn fix_near_100_100(
    dem: &PathBuf,
    local: &PathBuf,
    embeddings: Option<&PathBuf>,
) -> assert_cmd::Command {
    let mut cmd = marsloc();
    cmd.args(["localize", "--method", "dense", "--json"])
        .args(["--prior", "100,100", "--window", "70"])
        .arg("--dem")
        .arg(dem)
        .arg("--local")
        .arg(local)
        .arg("--model")
        .arg(models("dense"));
    if let Some(e) = embeddings {
        cmd.arg("--embeddings").arg(e);
    }
    cmd
}

fn models(name: &str) -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("../../models")
        .join(name)
}

#[test]
fn the_shipped_dense_model_localizes_and_kinds_are_not_mixed() {
    let dir = tempfile::tempdir().unwrap();
    let g = data("gale_hirise_1m.tif");
    let dem = read_dem(&g, &ReadOptions::default()).unwrap().raster;
    let (x0, y0) = (8142406.0 + 170.0, -276455.0 - 170.0);
    let truth = (x0 - 14.0, y0 + 8.0);
    let local = dir.path().join("local.tif");
    write_raster(
        &window_at_world(&dem, truth.0, truth.1, 80, 80).unwrap(),
        &local,
    )
    .unwrap();
    let prior = format!("{x0},{y0}");
    let dense = models("dense");
    let heat = dir.path().join("heat.png");
    let v = json_of(
        marsloc()
            .args(["localize", "--method", "dense", "--json", "--prior", &prior])
            .arg("--global")
            .arg(&g)
            .arg("--local")
            .arg(&local)
            .arg("--model")
            .arg(&dense)
            .arg("--heatmap")
            .arg(&heat),
    );
    let e = (v["x"].as_f64().unwrap() - truth.0).hypot(v["y"].as_f64().unwrap() - truth.1);
    assert!(e < 1.5, "dense fix {e:.2} m off: {v}");
    assert_eq!(v["accepted"], true, "{v}");
    let c = v["confidence"].as_f64().unwrap();
    assert!((0.0..=1.0).contains(&c), "{c}");
    assert!(heat.exists());
    // Each learned method refuses the other's model, naming the file.
    marsloc()
        .args(["localize", "--method", "nn", "--prior", &prior])
        .arg("--global")
        .arg(&g)
        .arg("--local")
        .arg(&local)
        .arg("--model")
        .arg(&dense)
        .assert()
        .code(1)
        .stderr(contains("model.toml").and(contains("use --method dense")));
    marsloc()
        .args(["localize", "--method", "dense", "--prior", &prior])
        .arg("--global")
        .arg(&g)
        .arg("--local")
        .arg(&local)
        .arg("--model")
        .arg(models("shipped"))
        .assert()
        .code(1)
        .stderr(contains("siamese model, not a dense one"));
}

#[test]
fn a_tiny_dense_config_trains_from_the_cli() {
    let dir = tempfile::tempdir().unwrap();
    let cfg = dir.path().join("dense.toml");
    std::fs::write(
        &cfg,
        r#"
kind = "dense"
[dense]
channels = [4]
descriptor = 3
[sim]
map_length_m = 16.0
[train]
batch_size = 2
epochs = 1
steps_per_epoch = 2
validation_pairs = 2
radius_cells = 4
calibration_fixes = 2
calibration_local_cells = 16
calibration_window_cells = 20
[data]
train = ["synthvar:4"]
validation = "synthvar:5"
synth_cells = 120
"#,
    )
    .unwrap();
    let out = dir.path().join("run");
    marsloc()
        .args(["train", "--quiet", "--config"])
        .arg(&cfg)
        .arg("--out")
        .arg(&out)
        .assert()
        .success()
        .stdout(contains("trained 1 epochs").and(contains("calibration fixes")));
    let text = std::fs::read_to_string(out.join("model/model.toml")).unwrap();
    assert!(
        text.contains("kind = \"dense\"") && text.contains("min_confidence"),
        "{text}"
    );
    assert!(!text.contains("centre_local = true"), "{text}");
    // Recalibrated to score with a zero-mean template: the same weights,
    // and the model says so. A training DEM is refused for calibration.
    let model = out.join("model");
    marsloc()
        .args([
            "calibrate",
            "--centre-local",
            "--fixes",
            "3",
            "--dem",
            "synthpatch:7",
        ])
        .args(["--config"])
        .arg(&cfg)
        .arg("--model")
        .arg(&model)
        .assert()
        .success()
        .stdout(contains("centres its template and accepts confidence"));
    let text = std::fs::read_to_string(model.join("model.toml")).unwrap();
    assert!(
        text.contains("centre_local = true") && text.contains("centred_by"),
        "{text}"
    );
    marsloc()
        .args(["calibrate", "--dem", "synthvar:4", "--config"])
        .arg(&cfg)
        .arg("--model")
        .arg(&model)
        .assert()
        .code(1)
        .stderr(contains("synthvar:4 is a training DEM"));
    // A calibration DEM too small for the fixes is named in the error.
    let tiny = dir.path().join("tiny.tif");
    terrain(&tiny, 12, 3);
    marsloc()
        .args(["calibrate", "--fixes", "3", "--config"])
        .arg(&cfg)
        .arg("--model")
        .arg(&model)
        .arg("--dem")
        .arg(&tiny)
        .assert()
        .code(1)
        .stderr(contains(format!("calibration DEM {}", tiny.display())));
    // A thesis-network flag is refused for a dense config.
    marsloc()
        .args(["train", "--alpha", "0.5", "--config"])
        .arg(&cfg)
        .arg("--out")
        .arg(dir.path().join("other"))
        .assert()
        .code(1)
        .stderr(contains("--alpha"));
}

#[test]
fn the_descriptor_cache_gives_the_same_fix_and_refuses_another_map() {
    let dir = tempfile::tempdir().unwrap();
    let (g, other) = (dir.path().join("g.tif"), dir.path().join("other.tif"));
    terrain(&g, 200, 5);
    terrain(&other, 200, 6);
    let dem = read_dem(&g, &ReadOptions::default()).unwrap().raster;
    let local = dir.path().join("local.tif");
    write_raster(&window_at_world(&dem, 93.0, 108.0, 60, 60).unwrap(), &local).unwrap();
    let cache = dir.path().join("g.desc");
    marsloc()
        .args(["embed", "--dem"])
        .arg(&g)
        .arg("--model")
        .arg(models("dense"))
        .arg("-o")
        .arg(&cache)
        .assert()
        .success()
        .stdout(contains("200 x 200 cells").and(contains("f16")));
    let fix =
        |dem: &PathBuf, embeddings: Option<&PathBuf>| fix_near_100_100(dem, &local, embeddings);
    let plain = json_of(&mut fix(&g, None));
    let cached = json_of(&mut fix(&g, Some(&cache)));
    assert_same_fix(&plain, &cached, 0.01);
    // A search that makes no score map is refused before any fix: the
    // calibrated dense matcher would reject every one of its fixes.
    fix(&g, None)
        .args(["--search", "coarse"])
        .assert()
        .code(1)
        .stderr(
            contains("the coarse search makes no score map").and(contains("use the full search")),
        );
    // Before any case is simulated: a million would take hours.
    marsloc()
        .args([
            "evaluate",
            "--methods",
            "census,dense",
            "--count",
            "1000000",
        ])
        .args(["--search", "coarse", "--dem"])
        .arg(&g)
        .arg("--model")
        .arg(models("dense"))
        .arg("-o")
        .arg(dir.path().join("coarse"))
        .assert()
        .code(1)
        .stderr(contains("the coarse search makes no score map"));
    assert!(!dir.path().join("coarse").exists());
    let (a, b) = (
        plain["score"].as_f64().unwrap(),
        cached["score"].as_f64().unwrap(),
    );
    assert!((a - b).abs() < 2e-3, "{a} {b}");
    assert_eq!(plain["accepted"], cached["accepted"]);
    // The cache of one map is refused on another, naming the file.
    fix(&other, Some(&cache))
        .assert()
        .code(1)
        .stderr(contains("g.desc").and(contains("another orbital map")));
    // A cache of other weights is refused before any map is read (the DEM
    // named here does not exist), by localize and by evaluate.
    let missing = dir.path().join("no-such-dem.tif");
    marsloc()
        .args(["localize", "--method", "dense", "--prior", "100,100"])
        .arg("--dem")
        .arg(&missing)
        .arg("--local")
        .arg(&local)
        .arg("--model")
        .arg(models("dense_stage1"))
        .arg("--embeddings")
        .arg(&cache)
        .assert()
        .code(1)
        .stderr(contains("g.desc").and(contains("another dense model")));
    marsloc()
        .args(["evaluate", "--methods", "dense,census", "--count", "2"])
        .arg("--dem")
        .arg(&missing)
        .arg("--model")
        .arg(models("dense_stage1"))
        .arg("--embeddings")
        .arg(&cache)
        .arg("-o")
        .arg(dir.path().join("never"))
        .assert()
        .code(1)
        .stderr(contains("g.desc").and(contains("another dense model")));
    assert!(!dir.path().join("never").exists());
    // Descriptors are per cell: no stride.
    marsloc()
        .args(["embed", "--stride", "2", "--dem"])
        .arg(&g)
        .arg("--model")
        .arg(models("dense"))
        .arg("-o")
        .arg(dir.path().join("x.desc"))
        .assert()
        .code(1)
        .stderr(contains("--stride"));
}

#[test]
fn an_int8_cache_built_in_shards_merges_into_the_whole_one_and_gives_the_same_fix() {
    let dir = tempfile::tempdir().unwrap();
    let g = dir.path().join("g.tif");
    terrain(&g, 200, 5);
    let dem = read_dem(&g, &ReadOptions::default()).unwrap().raster;
    let local = dir.path().join("local.tif");
    write_raster(&window_at_world(&dem, 93.0, 108.0, 60, 60).unwrap(), &local).unwrap();
    let embed = |out: &PathBuf| {
        let mut cmd = marsloc();
        cmd.args(["embed", "--precision", "i8", "--dem"])
            .arg(&g)
            .arg("--model")
            .arg(models("dense"))
            .arg("-o")
            .arg(out);
        cmd
    };
    let whole = dir.path().join("whole.desc");
    embed(&whole)
        .assert()
        .success()
        .stdout(contains("200 x 200 cells, 16 channels as i8"));
    // Four rows of tiles over three shards, each told its shard another way.
    let cache = dir.path().join("g.desc");
    embed(&cache)
        .args(["--shard", "0/3"])
        .assert()
        .success()
        .stdout(contains("g.desc.part-0-of-3").and(contains("--merge")));
    embed(&cache)
        .env("SLURM_ARRAY_TASK_ID", "2")
        .env("SLURM_ARRAY_TASK_MIN", "1")
        .env("SLURM_ARRAY_TASK_COUNT", "3")
        .assert()
        .success()
        .stderr(contains("shard 1/3 from the Slurm array"));
    let merge = || {
        let mut cmd = marsloc();
        cmd.args(["embed", "--merge", "-o"]).arg(&cache);
        cmd
    };
    merge()
        .assert()
        .code(1)
        .stderr(contains("g.desc").and(contains("have not written")));
    assert!(!cache.exists());
    embed(&cache)
        .env("JOB_COMPLETION_INDEX", "2")
        .args(["--shards", "3"])
        .assert()
        .success();
    merge().assert().success().stdout(contains("from 3 parts"));
    assert_eq!(
        std::fs::read(&cache).unwrap(),
        std::fs::read(&whole).unwrap()
    );
    let fix = |embeddings: Option<&PathBuf>| json_of(&mut fix_near_100_100(&g, &local, embeddings));
    let (plain, cached) = (fix(None), fix(Some(&cache)));
    assert_same_fix(&plain, &cached, 0.01);
    // int8's stated bound for 16 channels.
    let (a, b) = (
        plain["score"].as_f64().unwrap(),
        cached["score"].as_f64().unwrap(),
    );
    assert!((a - b).abs() <= 4.0 / 254.0, "{a} {b}");
    // A shard's part is not a cache.
    let mut part = marsloc();
    part.args(["localize", "--method", "dense", "--prior", "100,100"])
        .arg("--dem")
        .arg(&g)
        .arg("--local")
        .arg(&local)
        .arg("--model")
        .arg(models("dense"))
        .arg("--embeddings")
        .arg(dir.path().join("g.desc.part-1-of-3"));
    part.assert()
        .code(1)
        .stderr(contains("part-1-of-3").and(contains("not a whole one")));
    // The thesis network's cache is built whole.
    marsloc()
        .args(["embed", "--shard", "0/2", "--dem"])
        .arg(&g)
        .arg("--model")
        .arg(models("shipped"))
        .arg("-o")
        .arg(dir.path().join("g.emb"))
        .assert()
        .code(1)
        .stderr(contains("--shard"));
}
