//! `marsloc train` and `marsloc predict` on real files: a tiny model trained
//! end to end, interrupted (Ctrl-C and kill -9) and resumed, then asked for
//! a distance; bad configs and models refused with clear errors.

mod common;

use common::{data, json_of, marsloc, terrain};
use predicates::str::contains;
use std::path::Path;
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

/// A tiny run: alpha 0.35, 32 x 32 maps, synthesized training terrain, the
/// real gale DTM for validation.
fn tiny_config(dir: &Path, epochs: usize, steps: usize) -> std::path::PathBuf {
    let text = format!(
        r#"seed = 5
[model]
alpha = 0.35
local_cells = 32
global_cells = 32
bn_momentum = 0.9
[sim]
map_length_m = 32.0
shift_std_m = 6.0
[train]
optimizer = "adam"
batch_size = 4
epochs = {epochs}
steps_per_epoch = {steps}
validation_pairs = 12
patience = 0
[data]
train = ["synth:1", "synth:2"]
validation = "{}"
synth_cells = 128
"#,
        data("gale_hirise_1m.tif").display()
    );
    let p = dir.join("tiny.toml");
    std::fs::write(&p, text).unwrap();
    p
}

fn metrics_rows(run: &Path) -> Vec<String> {
    std::fs::read_to_string(run.join("metrics.csv"))
        .unwrap_or_default()
        .lines()
        .skip(1)
        .map(String::from)
        .collect()
}

#[test]
fn the_final_model_records_the_epoch_its_weights_are_from() {
    // Only the first epoch can be best (no later one improves by 1e9), so
    // the final model holds epoch 1's weights and must say so.
    let dir = tempfile::tempdir().unwrap();
    let cfg = tiny_config(dir.path(), 2, 2);
    let text = std::fs::read_to_string(&cfg).unwrap();
    std::fs::write(
        &cfg,
        text.replace("patience = 0\n", "patience = 0\nmin_delta = 1e9\n"),
    )
    .unwrap();
    let run = dir.path().join("run");
    train_ok(&[], &cfg, &run, &[]);
    assert_eq!(metrics_rows(&run).len(), 2);
    let toml = std::fs::read_to_string(run.join("model/model.toml")).unwrap();
    // 1 epoch of 2 steps of 4 pairs.
    assert!(
        toml.contains("epochs = 1\n") && toml.contains("pairs_seen = 8\n"),
        "{toml}"
    );
    assert_eq!(
        std::fs::read(run.join("model/model.safetensors")).unwrap(),
        std::fs::read(run.join("best/model.safetensors")).unwrap()
    );
}

#[test]
fn calibrate_sets_the_distance_a_siamese_model_accepts_and_localize_applies_it() {
    let dir = tempfile::tempdir().unwrap();
    let cfg = tiny_config(dir.path(), 1, 2);
    // The training calibrates its final model when the config asks.
    let text = std::fs::read_to_string(&cfg).unwrap().replace(
        "patience = 0\n",
        "patience = 0\ncalibration_fixes = 3\ncalibration_dems = [\"synth:3301\"]\n\
         calibration_tile_cells = 96\ncalibration_window_cells = 40\n",
    );
    std::fs::write(&cfg, text).unwrap();
    let run = dir.path().join("run");
    marsloc()
        .args(["train", "--config"])
        .arg(&cfg)
        .arg("--out")
        .arg(&run)
        .assert()
        .success()
        .stdout(contains(
            "calibrated: accepts a best candidate predicted within",
        ));
    let model = run.join("model");
    let trained = std::fs::read_to_string(model.join("model.toml")).unwrap();
    assert!(
        trained.contains("[calibration]") && trained.contains("synth:3301"),
        "{trained}"
    );
    let calibrate = |extra: &[&str]| {
        let mut c = marsloc();
        c.args(["calibrate", "--config"])
            .arg(&cfg)
            .arg("--model")
            .arg(&model)
            .args(extra);
        c
    };
    let small = ["--tile-cells", "96", "--window-cells", "40", "--fixes", "6"];
    calibrate(&small)
        .args(["--dem", "synth:3300"])
        .assert()
        .success()
        .stdout(contains("accepts a best candidate predicted within"));
    let toml_path = model.join("model.toml");
    let text = std::fs::read_to_string(&toml_path).unwrap();
    assert!(
        text.contains("[calibration]")
            && text.contains("max_distance_m")
            && text.contains("synth:3300"),
        "{text}"
    );
    // Terrain it trained on, a dense-only flag and a window smaller than
    // the local map are refused, and the model is left as it was.
    calibrate(&small)
        .args(["--dem", "synth:1"])
        .assert()
        .code(1)
        .stderr(contains("synth:1 is a training DEM"));
    calibrate(&["--centre-local"])
        .assert()
        .code(1)
        .stderr(contains("--centre-local is for dense models"));
    calibrate(&[
        "--window-cells",
        "8",
        "--dem",
        "synth:3300",
        "--tile-cells",
        "96",
    ])
    .assert()
    .code(1)
    .stderr(contains("window"));
    assert_eq!(std::fs::read_to_string(&toml_path).unwrap(), text);

    // The localizer applies the bar in model.toml: at 0 m nothing the
    // network says is close enough (the score threshold is 1).
    let g = dir.path().join("g.tif");
    terrain(&g, 96, 4);
    let dem = marsloc_core::io::read_dem(&g, &Default::default())
        .unwrap()
        .raster;
    let local = dir.path().join("local.tif");
    marsloc_core::io::write_raster(
        &marsloc_core::window::window_at_world(&dem, 50.0, 46.0, 32, 32).unwrap(),
        &local,
    )
    .unwrap();
    let at = |bar: &str| {
        let edited = with_value(&text, "max_distance_m", bar);
        std::fs::write(&toml_path, edited).unwrap();
        let mut c = marsloc();
        c.args([
            "localize", "--method", "nn", "--prior", "48,48", "--json", "--global",
        ])
        .arg(&g)
        .arg("--local")
        .arg(&local)
        .arg("--model")
        .arg(&model);
        c
    };
    let v = json_of(&mut at("0.0"));
    assert_eq!(v["accepted"], false, "{v}");
    assert!(
        v["reason"]
            .as_str()
            .is_some_and(|r| r.contains("under the acceptance threshold 1.000")
                && r.contains("m from the local map, farther than the 0.00 m it accepts")),
        "{v}"
    );
    at("-1.0")
        .assert()
        .code(1)
        .stderr(contains("calibration.max_distance_m must be"));
}

/// `text` with the value of `key = ...` replaced by `value`.
fn with_value(text: &str, key: &str, value: &str) -> String {
    text.lines()
        .map(|l| {
            if l.starts_with(&format!("{key} =")) {
                format!("{key} = {value}")
            } else {
                l.to_string()
            }
        })
        .collect::<Vec<_>>()
        .join("\n")
}

#[test]
fn train_writes_a_run_and_predict_uses_its_model() {
    let dir = tempfile::tempdir().unwrap();
    let cfg = tiny_config(dir.path(), 2, 3);
    let run = dir.path().join("run");
    let out = marsloc()
        .args(["train", "--quiet", "--config"])
        .arg(&cfg)
        .arg("--out")
        .arg(&run)
        .output()
        .unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "{stderr}");
    assert!(String::from_utf8_lossy(&out.stdout).contains("trained 2 epochs"));
    let rows = metrics_rows(&run);
    assert_eq!(rows.len(), 2, "{rows:?}");
    for f in [
        "loss.png",
        "scatter.png",
        "plots/scatter_epoch_002.png",
        "train.toml",
        "model/model.safetensors",
        "model/model.toml",
        "best/model.toml",
    ] {
        assert!(run.join(f).is_file(), "missing {f}");
    }
    let toml = std::fs::read_to_string(run.join("model/model.toml")).unwrap();
    assert!(
        toml.contains("format = \"marsloc-model/1\"") && toml.contains("gale_hirise_1m.tif"),
        "{toml}"
    );

    // A second train into the same directory is refused.
    marsloc()
        .args(["train", "--quiet", "--config"])
        .arg(&cfg)
        .arg("--out")
        .arg(&run)
        .assert()
        .failure()
        .stderr(predicates::str::contains("--resume"));

    // predict: a 32 x 32 terrain (the model's size) against itself and another one.
    let a = dir.path().join("a.tif");
    let b = dir.path().join("b.tif");
    for (seed, p) in [(1, &a), (9, &b)] {
        terrain(p, 32, seed);
    }
    let predict = |model: &Path, extra: &[&str]| -> serde_json::Value {
        json_of(
            marsloc()
                .args(["predict", "--json", "--model"])
                .arg(model)
                .arg("--local")
                .arg(&a)
                .arg("--global")
                .arg(&b)
                .args(extra),
        )
    };
    let v = predict(&run.join("model"), &[]);
    let d = v["distance_m"].as_f64().unwrap();
    assert!(d.is_finite() && d >= 0.0, "{v}");
    assert!((0.0..=1.0).contains(&v["score"].as_f64().unwrap()));
    assert_eq!(v["runtime"], "engine");
    // burn's forward pass gives the engine's answer.
    let burn = predict(&run.join("model"), &["--device", "flex"])["distance_m"]
        .as_f64()
        .unwrap();
    assert!(
        (burn - d).abs() <= 1e-4 * d.max(1.0),
        "burn {burn} against engine {d}"
    );

    // rank: the shift-ranking test on the real gale DTM, with its plot;
    // the counts add up and the JSON carries every map's two distances.
    let plot = dir.path().join("rank.png");
    let v = json_of(
        marsloc()
            .args([
                "rank",
                "--json",
                "--count",
                "5",
                "--shift-cells",
                "8",
                "--model",
            ])
            .arg(run.join("model"))
            .arg("--dem")
            .arg(data("gale_hirise_1m.tif"))
            .arg("--plot")
            .arg(&plot),
    );
    let r = &v["ranking"];
    assert_eq!(r["count"], 5);
    assert_eq!(r["aligned_m"].as_array().unwrap().len(), 5);
    let ranked = r["ranked"].as_u64().unwrap();
    assert!(ranked <= 5 && (r["fraction"].as_f64().unwrap() - ranked as f64 / 5.0).abs() < 1e-9);
    assert!(plot.is_file());
    marsloc()
        .args(["rank", "--count", "0", "--model"])
        .arg(run.join("model"))
        .arg("--dem")
        .arg(&a)
        .assert()
        .failure()
        .stderr(predicates::str::contains("--count must be at least 1"));

    // export: int8 weights, a third of the file. (How close its answers are
    // is measured on the shipped model, crates/marsloc-core/tests/weights.rs:
    // this barely trained network is still chaotic enough to amplify the
    // rounding.)
    let q = dir.path().join("int8");
    let v = json_of(
        marsloc()
            .args(["export", "--json", "--weights", "int8", "--model"])
            .arg(run.join("model"))
            .arg("-o")
            .arg(&q),
    );
    let ratio = v["size_mb_in"].as_f64().unwrap() / v["size_mb_out"].as_f64().unwrap();
    assert!(ratio > 2.5, "int8 is only {ratio:.2}x smaller: {v}");
    assert!(v["max_abs_diff_m"].as_f64().unwrap().is_finite(), "{v}");
    let dq = predict(&q, &[])["distance_m"].as_f64().unwrap();
    assert!(
        dq.is_finite() && dq >= 0.0 && dq != d,
        "int8 {dq} against f32 {d}"
    );
    // Exporting onto the input is refused; burn reads f32 only, and says so.
    marsloc()
        .args(["export", "--model"])
        .arg(&q)
        .arg("-o")
        .arg(&q)
        .assert()
        .failure()
        .stderr(predicates::str::contains("must not be the input"));
    marsloc()
        .args(["predict", "--device", "flex", "--model"])
        .arg(&q)
        .arg("--local")
        .arg(&a)
        .arg("--global")
        .arg(&b)
        .assert()
        .failure()
        .stderr(predicates::str::contains("expected F32"));

    // A local map smaller than the model's input is a clear error.
    let small = dir.path().join("small.tif");
    marsloc()
        .args(["sim", "terrain", "--size", "20", "-o"])
        .arg(&small)
        .assert()
        .success();
    marsloc()
        .args(["predict", "--model"])
        .arg(run.join("model"))
        .arg("--local")
        .arg(&small)
        .arg("--global")
        .arg(&b)
        .assert()
        .failure()
        .stderr(predicates::str::contains(
            "small.tif: the map is 20 x 20 cells; the model takes 32 x 32",
        ));
    // So is a larger one (never silently cropped), and one of another cell size.
    let large = dir.path().join("large.tif");
    let fine = dir.path().join("fine.tif");
    for (p, size, res) in [(&large, "40", "1"), (&fine, "32", "0.1")] {
        marsloc()
            .args(["sim", "terrain", "--size", size, "--resolution", res, "-o"])
            .arg(p)
            .assert()
            .success();
    }
    for (local, what) in [
        (
            &large,
            "large.tif: the map is 40 x 40 cells; the model takes 32 x 32",
        ),
        (&fine, "fine.tif: 0.1 m cells, but"),
    ] {
        marsloc()
            .args(["predict", "--model"])
            .arg(run.join("model"))
            .arg("--local")
            .arg(local)
            .arg("--global")
            .arg(&b)
            .assert()
            .code(1)
            .stderr(predicates::str::contains(what));
    }
    // A model with a NaN weight is refused by predict (engine and burn) and export.
    let damaged = dir.path().join("damaged");
    std::fs::create_dir_all(&damaged).unwrap();
    std::fs::copy(run.join("model/model.toml"), damaged.join("model.toml")).unwrap();
    let mut st = std::fs::read(run.join("model/model.safetensors")).unwrap();
    let header = u64::from_le_bytes(st[..8].try_into().unwrap()) as usize;
    st[8 + header..12 + header].copy_from_slice(&f32::NAN.to_le_bytes());
    std::fs::write(damaged.join("model.safetensors"), &st).unwrap();
    for extra in [&[][..], &["--device", "flex"][..]] {
        marsloc()
            .args(["predict", "--model"])
            .arg(&damaged)
            .arg("--local")
            .arg(&a)
            .arg("--global")
            .arg(&b)
            .args(extra)
            .assert()
            .code(1)
            .stderr(predicates::str::contains("non-finite"));
    }
    marsloc()
        .args(["export", "--weights", "f16", "--model"])
        .arg(&damaged)
        .arg("-o")
        .arg(dir.path().join("damaged-f16"))
        .assert()
        .code(1)
        .stderr(predicates::str::contains("non-finite"));
    assert!(!dir.path().join("damaged-f16").exists());

    // train.start = { model = ... } starts a run from the trained model
    // (path relative to the config or absolute); a model of another
    // architecture is refused.
    let text = std::fs::read_to_string(&cfg).unwrap();
    let staged = dir.path().join("staged.toml");
    let init = format!(
        "start = {{ model = \"{}\" }}\n",
        run.join("model").display()
    );
    std::fs::write(
        &staged,
        text.replace("[train]\n", &format!("[train]\n{init}")),
    )
    .unwrap();
    let staged_run = dir.path().join("staged");
    train_ok(&[], &staged, &staged_run, &[]);
    let wider = dir.path().join("wider.toml");
    std::fs::write(
        &wider,
        std::fs::read_to_string(&staged)
            .unwrap()
            .replace("alpha = 0.35", "alpha = 0.5"),
    )
    .unwrap();
    marsloc()
        .args(["train", "--quiet", "--config"])
        .arg(&wider)
        .arg("--out")
        .arg(dir.path().join("wider"))
        .assert()
        .failure()
        .stderr(predicates::str::contains("do not match"));

    // A model whose config disagrees with its weights is refused.
    let bad = dir.path().join("bad");
    std::fs::create_dir(&bad).unwrap();
    std::fs::copy(
        run.join("model/model.safetensors"),
        bad.join("model.safetensors"),
    )
    .unwrap();
    std::fs::write(
        bad.join("model.toml"),
        toml.replace("alpha = 0.35", "alpha = 0.5"),
    )
    .unwrap();
    marsloc()
        .args(["predict", "--model"])
        .arg(&bad)
        .arg("--local")
        .arg(&a)
        .arg("--global")
        .arg(&b)
        .assert()
        .failure()
        .stderr(
            predicates::str::contains("model.safetensors")
                .and(predicates::str::contains("do not match")),
        );
}

use predicates::prelude::PredicateBooleanExt;

fn spawn_train(cfg: &Path, run: &Path) -> std::process::Child {
    Command::new(assert_cmd::cargo::cargo_bin("marsloc"))
        .args(["train", "--quiet", "--config"])
        .arg(cfg)
        .arg("--out")
        .arg(run)
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .unwrap()
}

fn wait_for(what: impl Fn() -> bool, limit: Duration) {
    let t = Instant::now();
    while !what() {
        assert!(t.elapsed() < limit, "timed out");
        std::thread::sleep(Duration::from_millis(20));
    }
}

fn resume(run: &Path) -> std::process::Output {
    marsloc()
        .args(["train", "--quiet", "--resume", "--out"])
        .arg(run)
        .output()
        .unwrap()
}

#[test]
fn a_killed_run_resumes_to_the_weights_of_an_unbroken_one() {
    let dir = tempfile::tempdir().unwrap();
    let cfg = tiny_start_config(dir.path(), 3, 4);
    // The unbroken run, at the default thread count as spawn_train and
    // resume run.
    let whole = dir.path().join("whole");
    train_ok(&[], &cfg, &whole, &[]);
    let run = dir.path().join("run");
    let mut child = spawn_train(&cfg, &run);
    // kill -9 as soon as the first epoch's checkpoint is on disk.
    wait_for(
        || run.join("checkpoint.json").exists(),
        Duration::from_secs(300),
    );
    child.kill().unwrap();
    child.wait().unwrap();
    let before = metrics_rows(&run);
    assert!(!before.is_empty());
    let out = resume(&run);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let after = metrics_rows(&run);
    assert_eq!(after.len(), 3, "{after:?}");
    // The epochs finished before the kill are kept as they were, and the
    // run ends as the unbroken one did, bit for bit.
    assert_eq!(after[..before.len().min(3)], before[..before.len().min(3)]);
    assert_eq!(learned_metrics(&run), learned_metrics(&whole));
    assert!(weights(&run) == weights(&whole), "resumed weights differ");
    // A finished run cannot be resumed again.
    let out = resume(&run);
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("already finished"));
}

/// The tiny run with the shipped model's start (blurred depthwise kernels
/// drawn from the seed, mirrored branches, identity residuals) and dropout,
/// so that every random draw of a run is exercised.
fn tiny_start_config(dir: &Path, epochs: usize, steps: usize) -> std::path::PathBuf {
    let p = tiny_config(dir, epochs, steps);
    let mut text = std::fs::read_to_string(&p).unwrap();
    text = text.replace("[model]\n", "[model]\ndropout = 0.5\n");
    text.push_str(
        "[train.start.fresh]\nidentity_residuals = true\nblur_depthwise = true\nmirror_global = true\n",
    );
    std::fs::write(&p, text).unwrap();
    p
}

/// A run's metrics without its timing columns (pairs_per_s, seconds),
/// which a machine's load changes.
fn learned_metrics(run: &Path) -> Vec<String> {
    let text = std::fs::read_to_string(run.join("metrics.csv")).unwrap();
    let mut lines = text.lines();
    let header: Vec<&str> = lines.next().unwrap().split(',').collect();
    let keep: Vec<usize> = (0..header.len())
        .filter(|&i| !matches!(header[i], "pairs_per_s" | "seconds"))
        .collect();
    lines
        .map(|l| {
            let f: Vec<&str> = l.split(',').collect();
            keep.iter().map(|&i| f[i]).collect::<Vec<_>>().join(",")
        })
        .collect()
}

fn weights(run: &Path) -> Vec<u8> {
    std::fs::read(run.join("model/model.safetensors")).unwrap()
}

/// `marsloc [global] train --quiet --config CFG --out RUN [extra]`, which
/// must succeed.
fn train_ok(global: &[&str], cfg: &Path, run: &Path, extra: &[&str]) {
    marsloc()
        .args(global)
        .args(["train", "--quiet", "--config"])
        .arg(cfg)
        .arg("--out")
        .arg(run)
        .args(extra)
        .assert()
        .success();
}

fn train_at_one_thread(cfg: &Path, run: &Path, extra: &[&str]) {
    train_ok(&["--threads", "1"], cfg, run, extra);
}

#[test]
fn one_config_seed_and_thread_count_give_bit_identical_runs() {
    let dir = tempfile::tempdir().unwrap();
    let cfg = tiny_start_config(dir.path(), 2, 3);
    let (a, b) = (dir.path().join("a"), dir.path().join("b"));
    train_at_one_thread(&cfg, &a, &[]);
    train_at_one_thread(&cfg, &b, &[]);
    assert_eq!(learned_metrics(&a), learned_metrics(&b));
    assert_eq!(learned_metrics(&a).len(), 2);
    assert!(weights(&a) == weights(&b), "the two runs' weights differ");
    // Another seed is another run.
    let c = dir.path().join("c");
    train_at_one_thread(&cfg, &c, &["--seed", "6"]);
    assert!(weights(&a) != weights(&c));
}

#[test]
fn grouped_pairs_train_reproducibly_and_differ_from_independent_ones() {
    let dir = tempfile::tempdir().unwrap();
    let cfg = tiny_start_config(dir.path(), 1, 3);
    let mut text = std::fs::read_to_string(&cfg).unwrap();
    text = text.replace(
        "[train]\n",
        "[train]\ngroup_size = 2\ngroup_radius_m = 5.0\n",
    );
    let grouped = dir.path().join("grouped.toml");
    std::fs::write(&grouped, &text).unwrap();
    let (a, b, c) = (
        dir.path().join("a"),
        dir.path().join("b"),
        dir.path().join("c"),
    );
    train_at_one_thread(&grouped, &a, &[]);
    train_at_one_thread(&grouped, &b, &[]);
    train_at_one_thread(&cfg, &c, &[]);
    assert_eq!(learned_metrics(&a), learned_metrics(&b));
    assert!(
        weights(&a) == weights(&b),
        "two grouped runs' weights differ"
    );
    assert!(weights(&a) != weights(&c), "groups changed nothing");
    let train_toml = std::fs::read_to_string(a.join("train.toml")).unwrap();
    assert!(train_toml.contains("group_size = 2"), "{train_toml}");

    // A group size that does not divide the batch is refused before any work.
    let bad = dir.path().join("bad.toml");
    std::fs::write(&bad, text.replace("group_size = 2", "group_size = 3")).unwrap();
    let run = dir.path().join("never");
    marsloc()
        .args(["train", "--quiet", "--config"])
        .arg(&bad)
        .arg("--out")
        .arg(&run)
        .assert()
        .failure()
        .stderr(predicates::str::contains(
            "train.group_size = 3 must be at least 1 and divide train.batch_size = 4",
        ));
    assert!(!run.exists());
}

#[test]
fn a_finished_run_extends_to_the_run_it_would_have_been() {
    let dir = tempfile::tempdir().unwrap();
    let plain = tiny_start_config(dir.path(), 1, 3);
    // With a warm-up and a cosine decay longer than the first run: the
    // rate of a step depends on its number alone, so the extended run
    // takes the steps the longer one takes.
    let cfg = dir.path().join("scheduled.toml");
    let text = std::fs::read_to_string(&plain).unwrap().replace(
        "[train]\n",
        "[train]\nlr_schedule = { warmup_steps = 2, cosine_epochs = 2, final_rate = 1e-5 }\n",
    );
    std::fs::write(&cfg, text).unwrap();
    let run = dir.path().join("run");
    train_at_one_thread(&cfg, &run, &[]);
    let extend = |epochs: &str| {
        marsloc()
            .args([
                "--threads",
                "1",
                "train",
                "--quiet",
                "--resume",
                "--epochs",
                epochs,
                "--out",
            ])
            .arg(&run)
            .output()
            .unwrap()
    };
    let out = extend("3");
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let whole = dir.path().join("whole");
    train_at_one_thread(&cfg, &whole, &["--epochs", "3"]);
    assert_eq!(learned_metrics(&run).len(), 3);
    assert_eq!(learned_metrics(&run), learned_metrics(&whole));
    assert!(weights(&run) == weights(&whole), "extended weights differ");
    // The schedule is applied: the constant rate trains other weights.
    let constant = dir.path().join("constant");
    train_at_one_thread(&plain, &constant, &["--epochs", "3"]);
    assert!(
        weights(&constant) != weights(&whole),
        "the schedule changed nothing"
    );
    // Not fewer epochs than it has, and no other override.
    let out = extend("2");
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("already has 3 epochs"));
    marsloc()
        .args(["train", "--resume", "--seed", "9", "--out"])
        .arg(&run)
        .assert()
        .failure()
        .stderr(predicates::str::contains("--seed cannot change it"));
}

#[cfg(unix)]
#[test]
fn ctrl_c_checkpoints_mid_epoch_and_resume_finishes() {
    let dir = tempfile::tempdir().unwrap();
    let cfg = tiny_config(dir.path(), 2, 200);
    let run = dir.path().join("run");
    let mut child = spawn_train(&cfg, &run);
    wait_for(|| run.join("train.toml").exists(), Duration::from_secs(60));
    std::thread::sleep(Duration::from_millis(1500));
    let pid = child.id().to_string();
    assert!(
        Command::new("kill")
            .args(["-INT", &pid])
            .status()
            .unwrap()
            .success()
    );
    let status = child.wait().unwrap();
    assert_eq!(status.code(), Some(130));
    let state: serde_json::Value =
        serde_json::from_slice(&std::fs::read(run.join("checkpoint.json")).unwrap()).unwrap();
    assert_eq!(state["epoch"], 0, "{state}");
    let step = state["step"].as_u64().unwrap();
    assert!(step > 0 && step < 200, "{state}");
    let out = resume(&run);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    assert_eq!(metrics_rows(&run).len(), 2);
}

#[test]
fn bad_configs_are_named() {
    let dir = tempfile::tempdir().unwrap();
    let cfg = dir.path().join("bad.toml");
    std::fs::write(&cfg, "[model]\nalpah = 1.0\n").unwrap();
    marsloc()
        .args(["train", "--config"])
        .arg(&cfg)
        .args(["--out"])
        .arg(dir.path().join("r"))
        .assert()
        .failure()
        .stderr(predicates::str::contains("bad.toml").and(predicates::str::contains("alpah")));
    // A typed flag: an unknown loss is a usage error naming the accepted ones.
    marsloc()
        .args(["train", "--loss", "huber", "--output"])
        .arg(dir.path().join("r"))
        .assert()
        .code(2)
        .stderr(predicates::str::contains("`wmse`").and(predicates::str::contains("huber")));
    // An override is checked with the config it lands in, once.
    marsloc()
        .args(["train", "--learning-rate", "0", "--output"])
        .arg(dir.path().join("r"))
        .assert()
        .code(1)
        .stderr(predicates::str::contains(
            "train.learning_rate must be positive",
        ));
    assert!(!dir.path().join("r").exists());
    std::fs::write(&cfg, "[sim]\nmap_length_m = 64.0\n").unwrap();
    marsloc()
        .args(["train", "--config"])
        .arg(&cfg)
        .args(["--out"])
        .arg(dir.path().join("r"))
        .assert()
        .failure()
        .stderr(predicates::str::contains("model.local_cells = 80"));
    // Calibrating on a training DEM is refused before any work.
    std::fs::write(
        &cfg,
        "[train]\ncalibration_fixes = 5\ncalibration_dems = [\"synth:2\"]\n",
    )
    .unwrap();
    marsloc()
        .args(["train", "--config"])
        .arg(&cfg)
        .args(["--out"])
        .arg(dir.path().join("r"))
        .assert()
        .code(1)
        .stderr(predicates::str::contains(
            "train.calibration_dems: synth:2 is a training DEM",
        ));
    assert!(!dir.path().join("r").exists());
    std::fs::write(&cfg, "[data]\ntrain = [\"/nonexistent/dem.tif\"]\n").unwrap();
    marsloc()
        .args(["train", "--config"])
        .arg(&cfg)
        .args(["--out"])
        .arg(dir.path().join("r2"))
        .assert()
        .failure()
        .stderr(predicates::str::contains("/nonexistent/dem.tif"));
    marsloc()
        .args(["train", "--resume", "--out"])
        .arg(dir.path().join("nothing"))
        .assert()
        .failure()
        .stderr(predicates::str::contains("train.toml"));
    // --help lists every option with its default.
    marsloc()
        .args(["train", "--help"])
        .assert()
        .success()
        .stdout(
            predicates::str::contains("input = \"symconv\"")
                .and(predicates::str::contains("loss = \"wmse\"")),
        );
}

#[test]
fn rank_refuses_a_dense_model_by_name() {
    let dense = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../models/dense");
    marsloc()
        .args(["rank", "--model"])
        .arg(&dense)
        .arg("--dem")
        .arg(data("gale_hirise_1m.tif"))
        .assert()
        .failure()
        .stderr(
            predicates::str::contains("a dense model scores whole windows")
                .and(predicates::str::contains("models/dense")),
        );
}
