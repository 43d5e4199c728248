//! The dense matcher end to end on a tiny configuration: training on
//! synthesized terrain, the run directory, calibration, and the onboard
//! engine's descriptors against burn's forward pass.

use burn::tensor::{Device, Tensor, TensorData};
use marsloc_core::config::Valid;
use marsloc_core::engine::dense::{DenseConfig, DenseModel, INPUT_CHANNELS, dense_input};
use marsloc_core::sim::terrain::{TerrainConfig, synthesize};
use marsloc_nn::dense::{DenseTrainConfig, load_net, train_dense};
use marsloc_nn::train::{Start, TrainOptions};

fn tiny() -> Valid<DenseTrainConfig> {
    let cfg: DenseTrainConfig = toml::from_str(
        r#"
        kind = "dense"
        seed = 5
        [dense]
        channels = [6, 6]
        descriptor = 4
        [sim]
        map_length_m = 20.0
        [train]
        batch_size = 3
        epochs = 2
        steps_per_epoch = 2
        validation_pairs = 4
        radius_cells = 5
        calibration_fixes = 4
        calibration_local_cells = 20
        calibration_window_cells = 24
        noise_levels_m = [0.1, 0.5]
        [data]
        train = ["synthvar:1", "synthvar:2"]
        validation = "synthvar:3"
        synth_cells = 160
        "#,
    )
    .unwrap();
    Valid::new(cfg).unwrap()
}

#[test]
fn a_tiny_dense_run_trains_calibrates_and_runs_onboard() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("run");
    let opts = TrainOptions {
        quiet: true,
        ..TrainOptions::default()
    };
    let outcome = train_dense(&tiny(), &out, &opts).unwrap();
    assert_eq!(outcome.history.len(), 2);
    assert!(
        outcome
            .history
            .iter()
            .all(|m| m.train_loss.is_finite() && m.val_loss.is_finite())
    );
    let cal = outcome.calibration.unwrap();
    assert_eq!(cal.fixes, 4);
    assert!((0.25..=0.99).contains(&cal.min_confidence));
    for f in [
        "train.toml",
        "metrics.csv",
        "loss.png",
        "error.png",
        "checkpoint.json",
        "model/model.toml",
        "model/model.safetensors",
    ] {
        assert!(out.join(f).exists(), "{f}");
    }
    assert_eq!(
        std::fs::read_to_string(out.join("metrics.csv"))
            .unwrap()
            .lines()
            .count(),
        3
    );
    // A finished run is not trained again.
    let resume = TrainOptions {
        resume: true,
        quiet: true,
        ..TrainOptions::default()
    };
    let again = train_dense(&tiny(), &out, &resume);
    assert!(again.unwrap_err().to_string().contains("already finished"));
    // A run that stopped after its last epoch but before writing its model
    // (a calibration that failed) resumes at that step, training no more.
    std::fs::remove_dir_all(out.join("model")).unwrap();
    let resumed = train_dense(&tiny(), &out, &resume).unwrap();
    assert_eq!(resumed.history.len(), 2);
    assert_eq!(resumed.calibration, Some(cal));
    assert!(out.join("model/model.toml").exists());

    // A run can start from the finished model: with a learning rate too
    // small to move the weights, its first validation is the model's own.
    let model_dir = out.join("model").to_string_lossy().into_owned();
    let staged = |channels: Vec<usize>| {
        let mut cfg = (*tiny()).clone();
        cfg.train.start = Start::Model(model_dir.clone());
        cfg.train.learning_rate = 1e-12;
        cfg.train.epochs = 1;
        cfg.train.calibration_fixes = 0;
        cfg.dense.channels = channels;
        Valid::new(cfg).unwrap()
    };
    let stage = train_dense(&staged(vec![6, 6]), &dir.path().join("stage2"), &opts).unwrap();
    // The model holds the best epoch's weights.
    let best = outcome
        .history
        .iter()
        .map(|m| m.val_loss)
        .fold(f64::INFINITY, f64::min);
    assert!(
        (stage.history[0].val_loss - best).abs() < 1e-4,
        "started at {} but the model's validation loss is {best}",
        stage.history[0].val_loss
    );
    let written = DenseModel::load(&dir.path().join("stage2/model")).unwrap();
    assert_eq!(
        written.file.training["start"].as_str(),
        Some(format!("model:{model_dir}").as_str())
    );
    // A model of another architecture is refused before the run exists.
    let other = dir.path().join("other");
    let err = train_dense(&staged(vec![8, 6]), &other, &opts).unwrap_err();
    assert!(err.to_string().contains("train.start"), "{err}");
    assert!(!other.exists());
    // Centring the template changes no weight: a run may start centring a
    // model trained without it; its scores, so its loss, differ, and its
    // model says it centres.
    let mut centre = (*staged(vec![6, 6])).clone();
    centre.dense.centre_local = true;
    let centred_dir = dir.path().join("centred");
    let centred = train_dense(&Valid::new(centre).unwrap(), &centred_dir, &opts).unwrap();
    assert!((centred.history[0].val_loss - stage.history[0].val_loss).abs() > 1e-6);
    let file = DenseModel::load(&centred_dir.join("model")).unwrap().file;
    assert!(file.dense.centre_local);
    // The thesis network's start options are refused for a dense run.
    let mut cfg = (*tiny()).clone();
    cfg.train.start = Start::Backbone(model_dir.clone());
    let err = Valid::new(cfg).unwrap_err();
    assert!(err.to_string().contains("train.start"), "{err}");

    // The onboard engine gives burn's descriptors.
    let model = DenseModel::load(&out.join("model")).unwrap();
    assert_eq!(model.file.calibration, Some(cal));
    let device = Device::flex();
    let (net, _) = load_net(&out.join("model"), &device).unwrap();
    let dem = synthesize(&TerrainConfig {
        width: 40,
        height: 30,
        seed: 9,
        ..TerrainConfig::default()
    })
    .unwrap();
    let (w, h) = (dem.width(), dem.height());
    let mut data = dem.data().to_vec();
    data[5 * w + 7] = f32::NAN;
    let input = dense_input(&data, w, h, 1.0, model.file.dense.slope_scale);
    for (side, ours) in [("local", model.local()), ("global", model.global())] {
        let branch = if side == "local" {
            &net.local
        } else {
            net.global_branch()
        };
        let x = Tensor::from_data(
            TensorData::new(input.clone(), [1, INPUT_CHANNELS, h, w]),
            &device,
        );
        let theirs = branch.forward(x).into_data().try_to_vec::<f32>().unwrap();
        let mine = ours.descriptors(&input, w, h);
        assert_eq!(theirs.len(), mine.len());
        let worst = theirs
            .iter()
            .zip(&mine)
            .map(|(a, b)| (a - b).abs())
            .fold(0.0f32, f32::max);
        assert!(worst < 1e-4, "{side}: {worst}");
        assert!(
            mine.iter().any(|v| v.abs() > 0.1),
            "descriptors are not all zero"
        );
    }
}

#[test]
fn a_dense_run_on_finer_local_maps_trains_and_records_both_resolutions() {
    // Rover maps at 0.5 m against 1 m orbital patches (the thesis's future
    // work): the local map is resampled to the descriptor grid.
    let text = toml::to_string(&*tiny()).unwrap();
    let mut cfg: DenseTrainConfig = toml::from_str(&text).unwrap();
    cfg.sim.resolution_m = 0.5;
    cfg.sim.global_resolution_m = Some(1.0);
    cfg.train.epochs = 1;
    assert_eq!(cfg.local_cells(), 20);
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("run");
    let opts = TrainOptions {
        quiet: true,
        ..TrainOptions::default()
    };
    let outcome = train_dense(&Valid::new(cfg.clone()).unwrap(), &out, &opts).unwrap();
    assert!(outcome.history[0].val_loss.is_finite());
    let model = DenseModel::load(&out.join("model")).unwrap();
    assert_eq!(model.file.resolution_m, 1.0);
    assert_eq!(
        model.file.training["local_resolution_m"].as_float(),
        Some(0.5)
    );
    // A length that is not whole orbital cells is refused by name.
    cfg.sim.map_length_m = 20.5;
    let err = Valid::new(cfg).unwrap_err().to_string();
    assert!(err.contains("sim.map_length_m"), "{err}");
}

#[test]
fn a_dense_run_cycling_window_radii_trains_and_differs_from_one_radius() {
    // Narrow and wide windows in turn: each batch's window follows its
    // step's radius, validation keeps `radius_cells`.
    let text = toml::to_string(&*tiny()).unwrap();
    let mut cfg: DenseTrainConfig = toml::from_str(&text).unwrap();
    cfg.train.epochs = 1;
    cfg.train.calibration_fixes = 0;
    let opts = TrainOptions {
        quiet: true,
        ..TrainOptions::default()
    };
    let dir = tempfile::tempdir().unwrap();
    let plain = train_dense(
        &Valid::new(cfg.clone()).unwrap(),
        &dir.path().join("a"),
        &opts,
    )
    .unwrap();
    cfg.train.radius_cycle_cells = vec![3, 8];
    assert_eq!(cfg.window_cells(8), cfg.window_cells(3) + 10);
    let cycled = train_dense(
        &Valid::new(cfg.clone()).unwrap(),
        &dir.path().join("b"),
        &opts,
    )
    .unwrap();
    let (a, b) = (&plain.history[0], &cycled.history[0]);
    assert!(b.train_loss.is_finite() && b.val_loss.is_finite());
    assert_ne!(a.train_loss, b.train_loss, "the cycle changed no batch");
    // A radius outside 1..64 is refused by name.
    cfg.train.radius_cycle_cells = vec![16, 0];
    let err = Valid::new(cfg).unwrap_err().to_string();
    assert!(err.contains("train.radius_cycle_cells"), "{err}");
}

#[test]
fn the_shipped_dense_configs_parse_and_each_stage_starts_from_the_one_before() {
    let root = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../..");
    let read = |config: &str| {
        let path = root.join(config);
        let text = std::fs::read_to_string(&path).unwrap();
        DenseTrainConfig::from_toml(&text, path.parent())
            .unwrap_or_else(|e| panic!("{config}: {e}"))
    };
    // (config, the model directory its run started from); stage 1 starts
    // from scratch.
    let stages = [
        ("models/dense_stage2.toml", "models/dense_stage1"),
        (
            "experiments/dense_stage3/dense_stage3.toml",
            "models/dense_stage2",
        ),
        ("models/dense_stage4.toml", "experiments/dense_stage3/model"),
        ("models/dense_stage5.toml", "models/dense_stage4"),
        ("models/dense_stage6.toml", "models/dense_stage5"),
        // Stage 7 anneals the one-hour replay of stages 1-6.
        ("models/dense.toml", "experiments/dense_replay/model"),
        (
            "experiments/dense_lean/dense_lean.toml",
            "models/dense_stage4",
        ),
        (
            "experiments/dense_sharp_only/dense_sharp_only.toml",
            "models/dense_stage4",
        ),
        (
            "experiments/dense_centred/dense_centred.toml",
            "models/dense_stage5",
        ),
        (
            "experiments/dense_stage6_lean/dense_stage6_lean.toml",
            "models/dense_stage6",
        ),
    ];
    let stage1 = read("models/dense_stage1.toml");
    for (config, before) in stages {
        let cfg = read(config);
        // The same branches; a later stage may centre its template.
        let branches = DenseConfig {
            centre_local: false,
            ..cfg.dense.clone()
        };
        assert_eq!(branches, stage1.dense, "{config}");
        assert_eq!(cfg.radius_cycle(), vec![16, 40], "{config}");
        let Start::Model(dir) = &cfg.train.start else {
            panic!("{config} starts from a model");
        };
        let start = DenseModel::load(std::path::Path::new(dir)).unwrap();
        let want = DenseModel::load(&root.join(before)).unwrap();
        assert_eq!(start.fingerprint(), want.fingerprint(), "{config}");
    }
    // The shipped model centres its template, as its config says.
    let shipped = DenseModel::load(&root.join("models/dense")).unwrap();
    assert!(shipped.file.dense.centre_local);
    assert_eq!(shipped.file.dense, read("models/dense.toml").dense);
}
