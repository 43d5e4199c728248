//! `marsloc train`, `marsloc predict` and `marsloc export`: train the
//! Siamese network, ask a trained one for the distance between a local map
//! and a global patch, and re-encode its weights (f16, bf16, int8) for a
//! rover.

use anyhow::{Context, Result, bail};
use clap::Args;
use marsloc_core::Raster;
use marsloc_core::config::Valid;
use marsloc_core::engine::Engine;
use marsloc_core::engine::input::{global_input, local_input};
use marsloc_core::io::{ReadOptions, read_dem, write_atomic};
use marsloc_core::model::weights::read_safetensors;
use marsloc_core::model::weights::{WeightFormat, encode};
use marsloc_core::netconfig::ModelConfig;
use marsloc_core::sim::pairs::{PairGenerator, SimConfig};
use marsloc_core::sim::terrain::{TerrainConfig, synthesize};
use marsloc_nn::dense::{DenseTrainConfig, calibrate, train_dense};
use marsloc_nn::loss::LossKind;
use marsloc_nn::store;
use marsloc_nn::train::{OptimizerKind, TrainConfig, TrainOptions, train};
use std::path::{Path, PathBuf};

/// Every option of a training config with the thesis's default; printed by
/// `marsloc train --help` and `--print-config`, and parsed by a test so it
/// cannot drift from the code.
pub const DEFAULT_CONFIG: &str = include_str!("train_default.toml");

/// Arguments of `marsloc train`.
#[derive(Debug, Args)]
#[command(after_long_help = concat!(
    "A run directory holds train.toml, metrics.csv, loss.png, scatter.png, plots/, best/, \
     checkpoints/ and, at the end, model/ (model.safetensors + model.toml).\n\n\
     Every config option, with the thesis's default:\n\n",
    include_str!("train_default.toml")
))]
pub struct TrainArgs {
    /// Training config (TOML); without it, the thesis's defaults.
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// Run directory (created; `--out` is the old spelling).
    #[arg(
        short,
        long = "output",
        alias = "out",
        value_name = "RUN",
        required_unless_present = "print_config"
    )]
    pub out: Option<PathBuf>,
    /// Continue the run in --output from its last checkpoint (its train.toml is used).
    #[arg(long)]
    pub resume: bool,
    /// Print the default config and exit.
    #[arg(long)]
    pub print_config: bool,
    /// Override seed.
    #[arg(long)]
    pub seed: Option<u64>,
    /// Override model.alpha.
    #[arg(long)]
    pub alpha: Option<f64>,
    /// Override train.epochs. With --resume, train until this many epochs in
    /// all: a finished run is reopened and extended (the thesis network).
    #[arg(long)]
    pub epochs: Option<usize>,
    /// Override train.steps_per_epoch.
    #[arg(long)]
    pub steps_per_epoch: Option<usize>,
    /// Override train.batch_size.
    #[arg(long)]
    pub batch_size: Option<usize>,
    /// Override train.learning_rate.
    #[arg(long)]
    pub learning_rate: Option<f64>,
    /// Override train.optimizer (sgd | adam).
    #[arg(long)]
    pub optimizer: Option<OptimizerKind>,
    /// Override train.loss (mae | mse | wmse | pcl | msle).
    #[arg(long)]
    pub loss: Option<LossKind>,
    /// Override train.device (flex | cuda | wgpu).
    #[arg(long)]
    pub device: Option<String>,
    /// No progress bar (one line per epoch still goes to stderr).
    #[arg(long)]
    pub quiet: bool,
}

/// Applies the overrides both trainers share to a config's fields.
fn override_schedule(
    args: &TrainArgs,
    seed: &mut u64,
    epochs: &mut usize,
    steps_per_epoch: &mut usize,
    batch_size: &mut usize,
    learning_rate: &mut f64,
    device: &mut String,
) {
    *seed = args.seed.unwrap_or(*seed);
    *epochs = args.epochs.unwrap_or(*epochs);
    *steps_per_epoch = args.steps_per_epoch.unwrap_or(*steps_per_epoch);
    *batch_size = args.batch_size.unwrap_or(*batch_size);
    *learning_rate = args.learning_rate.unwrap_or(*learning_rate);
    if let Some(d) = &args.device {
        d.clone_into(device);
    }
}

/// The thesis network's config: the file (or the defaults) with the
/// command line's overrides, checked once.
fn read_config(args: &TrainArgs) -> Result<Valid<TrainConfig>> {
    let mut cfg = match &args.config {
        Some(p) => {
            let text = std::fs::read_to_string(p).with_context(|| format!("{}", p.display()))?;
            TrainConfig::parse(&text, p.parent()).with_context(|| format!("{}", p.display()))?
        }
        None => TrainConfig::default(),
    };
    let t = &mut cfg.train;
    override_schedule(
        args,
        &mut cfg.seed,
        &mut t.epochs,
        &mut t.steps_per_epoch,
        &mut t.batch_size,
        &mut t.learning_rate,
        &mut t.device,
    );
    cfg.model.alpha = args.alpha.unwrap_or(cfg.model.alpha);
    t.optimizer = args.optimizer.unwrap_or(t.optimizer);
    t.loss = args.loss.unwrap_or(t.loss);
    // A field the file set wrongly is named with the file.
    match &args.config {
        Some(p) => Valid::new(cfg).with_context(|| format!("{}", p.display())),
        None => Ok(Valid::new(cfg)?),
    }
}

/// Refuses, with --resume, the overrides a resumed run cannot take: it goes
/// on with its own train.toml, and only the thesis network's epochs may grow.
fn check_resume_flags(args: &TrainArgs, dense: bool) -> Result<()> {
    if !args.resume {
        return Ok(());
    }
    let given: Vec<&str> = [
        ("--config", args.config.is_some()),
        ("--seed", args.seed.is_some()),
        ("--alpha", args.alpha.is_some()),
        ("--steps-per-epoch", args.steps_per_epoch.is_some()),
        ("--batch-size", args.batch_size.is_some()),
        ("--learning-rate", args.learning_rate.is_some()),
        ("--optimizer", args.optimizer.is_some()),
        ("--loss", args.loss.is_some()),
        ("--device", args.device.is_some()),
        ("--epochs", dense && args.epochs.is_some()),
    ]
    .into_iter()
    .filter_map(|(flag, set)| set.then_some(flag))
    .collect();
    if !given.is_empty() {
        bail!(
            "--resume continues with the run's own train.toml, so {} cannot change it{}",
            given.join(", "),
            if dense {
                " (a dense run cannot be extended with more epochs)"
            } else {
                " (only --epochs may, to extend the run)"
            }
        );
    }
    Ok(())
}

/// Training options: the first Ctrl-C stops after the current step with a
/// checkpoint, a second one quits at once ([`super::interrupt`]).
fn train_options(args: &TrainArgs) -> TrainOptions {
    let flag = super::interrupt::flag();
    TrainOptions {
        resume: args.resume,
        extend_to: args.epochs.filter(|_| args.resume),
        quiet: args.quiet,
        interrupt: Some(flag),
        command: std::env::args().collect::<Vec<_>>().join(" "),
    }
}

/// `marsloc train` with a dense config (`kind = "dense"`).
fn run_train_dense(args: &TrainArgs, out: &Path, text: &str) -> Result<()> {
    if args.alpha.is_some() || args.optimizer.is_some() || args.loss.is_some() {
        bail!(
            "--alpha, --optimizer and --loss belong to the thesis network; a dense config sets [dense] and [train] itself"
        );
    }
    let cfg = if args.resume {
        // Ignored: the run's own train.toml is read.
        Valid::new(DenseTrainConfig::default())?
    } else {
        let p = args
            .config
            .as_deref()
            .expect("a dense config comes from --config");
        let mut cfg = DenseTrainConfig::parse(text, p.parent())
            .with_context(|| format!("{}", p.display()))?;
        let t = &mut cfg.train;
        override_schedule(
            args,
            &mut cfg.seed,
            &mut t.epochs,
            &mut t.steps_per_epoch,
            &mut t.batch_size,
            &mut t.learning_rate,
            &mut t.device,
        );
        Valid::new(cfg).with_context(|| format!("{}", p.display()))?
    };
    let opts = train_options(args);
    let outcome = train_dense(&cfg, out, &opts)?;
    if outcome.interrupted {
        eprintln!(
            "stopped after {} finished epochs; continue with: marsloc train --output {} --resume",
            outcome.history.len(),
            out.display()
        );
        std::process::exit(130);
    }
    let last = outcome.history.last();
    println!(
        "trained {} epochs; validation: median error {:.2} cells, {:.1} % within 2 cells; {}; model in {}",
        outcome.history.len(),
        last.map_or(f64::NAN, |m| m.val_median_cells),
        100.0 * last.map_or(f64::NAN, |m| m.val_within_2),
        match outcome.calibration {
            Some(c) => format!(
                "accepts confidence >= {:.3} ({} of {} calibration fixes)",
                c.min_confidence, c.accepted, c.fixes
            ),
            None => "not calibrated".into(),
        },
        outcome
            .model_dir
            .as_deref()
            .unwrap_or(Path::new("?"))
            .display()
    );
    Ok(())
}

/// `marsloc train`.
pub fn run_train(args: TrainArgs) -> Result<()> {
    if args.print_config {
        print!("{DEFAULT_CONFIG}");
        return Ok(());
    }
    let out = args.out.clone().expect("clap requires --output");
    let dense_text = match (&args.config, args.resume) {
        (Some(p), false) => {
            std::fs::read_to_string(p).with_context(|| format!("{}", p.display()))?
        }
        _ => std::fs::read_to_string(out.join("train.toml")).unwrap_or_default(),
    };
    let dense = DenseTrainConfig::is_dense(&dense_text);
    check_resume_flags(&args, dense)?;
    if dense {
        return run_train_dense(&args, &out, &dense_text);
    }
    let cfg = if args.resume {
        // Ignored: the run's own train.toml is read.
        Valid::new(TrainConfig::default())?
    } else {
        read_config(&args)?
    };
    let opts = train_options(&args);
    let outcome = train(&cfg, &out, &opts)?;
    if outcome.interrupted {
        eprintln!(
            "stopped after {} finished epochs; continue with: marsloc train --output {} --resume",
            outcome.history.len(),
            out.display()
        );
        std::process::exit(130);
    }
    let how = if outcome.early_stopped {
        "early stop"
    } else {
        "last epoch"
    };
    println!(
        "trained {} epochs ({how}); best validation loss {:.4} at epoch {}; model in {}",
        outcome.history.len(),
        outcome.best_val,
        outcome.best_epoch,
        outcome
            .model_dir
            .as_deref()
            .unwrap_or(Path::new("?"))
            .display()
    );
    Ok(())
}

/// Arguments of `marsloc calibrate`.
#[derive(Debug, Args)]
pub struct CalibrateArgs {
    /// The model directory (dense or Siamese); its model.toml gets the new
    /// acceptance.
    #[arg(long)]
    pub model: PathBuf,
    /// The model's training config (a run's train.toml): the simulated
    /// sensor and the calibration settings ([train] calibration_*).
    #[arg(long)]
    pub config: PathBuf,
    /// Calibration DEMs, comma-separated: files, synth:SEED, synthvar:SEED,
    /// synthmix:SEED or synthpatch:SEED; never one the model trained on.
    /// Default: the config's train.calibration_dems, else for a dense model
    /// data.validation and for a Siamese one eight synthesized tiles of four
    /// styles (synthvar:3000, 3001, synthmix:3100, 3101, synthpatch:3200,
    /// 3201, synth:3300, 3301).
    #[arg(long, value_delimiter = ',')]
    pub dem: Vec<String>,
    /// Calibration fixes (default: the config's train.calibration_fixes, or
    /// 800 for a Siamese model whose config sets none).
    #[arg(long)]
    pub fixes: Option<usize>,
    /// Side of each synthesized calibration tile, cells (default: the
    /// config's data.synth_cells for a dense model, its
    /// train.calibration_tile_cells, 320, for a Siamese one, whose global
    /// branch embeds every cell of each tile once).
    #[arg(long)]
    pub tile_cells: Option<usize>,
    /// Search window of each fix, orbital cells a side (default: the
    /// config's train.calibration_window_cells; 100, the evaluation's, for
    /// a Siamese config that sets none).
    #[arg(long)]
    pub window_cells: Option<usize>,
    /// Dense models: first make the model score with a zero-mean local
    /// template (its [dense] centre_local = true), then calibrate it so:
    /// the same weights, for a model trained without centring. Its
    /// model.toml records it under [training] as centred_by.
    #[arg(long)]
    pub centre_local: bool,
}

/// `marsloc calibrate`: the model's kind picks the calibration.
pub fn run_calibrate(args: CalibrateArgs) -> Result<()> {
    if args.fixes == Some(0) {
        bail!("--fixes must be at least 1");
    }
    if args.tile_cells.is_some_and(|n| n < 16) {
        bail!("--tile-cells must be at least 16");
    }
    if args.window_cells.is_some_and(|n| n < 3) {
        bail!("--window-cells must be at least 3");
    }
    let text = std::fs::read_to_string(&args.config)
        .with_context(|| format!("{}", args.config.display()))?;
    let kind = marsloc_core::model::model_kind(&args.model)?;
    // The calibration is written into model.toml after minutes of work.
    marsloc_core::io::check_can_replace(&marsloc_core::model::model_files(&args.model).0)?;
    match kind.as_str() {
        marsloc_core::model::DENSE_KIND => calibrate_dense(&args, &text),
        _ => calibrate_siamese(&args, &text),
    }
}

/// `marsloc calibrate` for the thesis's network: the largest predicted
/// distance it accepts ([`marsloc_nn::train::calibrate_model`]).
fn calibrate_siamese(args: &CalibrateArgs, text: &str) -> Result<()> {
    if args.centre_local {
        bail!(
            "--centre-local is for dense models; {} is a Siamese one",
            args.model.display()
        );
    }
    let mut cfg = TrainConfig::parse(text, args.config.parent())
        .with_context(|| format!("{}", args.config.display()))?;
    if let Some(n) = args.tile_cells {
        cfg.train.calibration_tile_cells = n;
    }
    if let Some(n) = args.window_cells {
        cfg.train.calibration_window_cells = n;
    }
    let cfg = Valid::new(cfg).with_context(|| format!("{}", args.config.display()))?;
    if store::read_model_file(&args.model)?.model != cfg.model {
        bail!(
            "{}: the config's [model] is not the model's: calibrate with the config it was trained with",
            args.config.display()
        );
    }
    let names = marsloc_nn::train::calibration_dem_names(if args.dem.is_empty() {
        &cfg.train.calibration_dems
    } else {
        &args.dem
    });
    let fixes = args.fixes.unwrap_or(match cfg.train.calibration_fixes {
        0 => 800,
        n => n,
    });
    let cal = marsloc_nn::train::calibrate_model(&args.model, &cfg, &names, fixes, false)?;
    let (toml_path, _) = marsloc_core::model::model_files(&args.model);
    println!(
        "{}: accepts {} ({} of {} fixes on {}, none more than {} m off)",
        toml_path.display(),
        cal.rule(),
        cal.accepted,
        cal.fixes,
        cal.dems.join(", "),
        cal.wrong_m
    );
    Ok(())
}

/// `marsloc calibrate` for a dense model: its confidence threshold
/// ([`calibrate`]).
fn calibrate_dense(args: &CalibrateArgs, text: &str) -> Result<()> {
    let mut cfg = DenseTrainConfig::parse(text, args.config.parent())
        .with_context(|| format!("{}", args.config.display()))?;
    if let Some(n) = args.fixes {
        cfg.train.calibration_fixes = n;
    }
    if let Some(n) = args.tile_cells {
        cfg.data.synth_cells = n;
    }
    if let Some(n) = args.window_cells {
        cfg.train.calibration_window_cells = n;
    }
    let cfg = Valid::new(cfg).with_context(|| format!("{}", args.config.display()))?;
    let mut names = args.dem.clone();
    if names.is_empty() {
        names = cfg.train.calibration_dems.clone();
    }
    if names.is_empty() {
        names.push(cfg.data.validation.clone());
    }
    let mut model = marsloc_core::engine::dense::DenseModel::load(&args.model)?;
    let centring = args.centre_local && !model.file.dense.centre_local;
    if centring {
        model.file.dense.centre_local = true;
        model.file.training.insert(
            "centred_by".into(),
            "marsloc calibrate --centre-local".into(),
        );
    }
    let dems = marsloc_nn::train::load_calibration_dems(&names, &cfg.data)?;
    let cal = calibrate(&model, &dems, &cfg, false)?;
    let dem_name = names.join(", ");
    let mut file = model.file.clone();
    file.calibration = Some(cal);
    let (toml_path, _) = marsloc_core::model::model_files(&args.model);
    write_atomic(&toml_path, toml::to_string_pretty(&file)?.as_bytes())?;
    println!(
        "{}: {}accepts confidence >= {:.3} ({} of {} fixes on {dem_name})",
        toml_path.display(),
        if centring {
            "centres its template and "
        } else {
            ""
        },
        cal.min_confidence,
        cal.accepted,
        cal.fixes
    );
    Ok(())
}

/// Arguments of `marsloc predict`.
#[derive(Debug, Args)]
pub struct PredictArgs {
    /// Model directory (model.toml + model.safetensors).
    #[arg(long)]
    pub model: PathBuf,
    /// The rover's local map (any DEM format; NaN or no-data where unseen).
    #[arg(long)]
    pub local: PathBuf,
    /// The orbital patch to compare it with.
    #[arg(long)]
    pub global: PathBuf,
    /// Print JSON instead of a sentence.
    #[arg(long)]
    pub json: bool,
    /// Run burn's forward pass on this device (flex = CPU, cuda, wgpu)
    /// instead of the onboard engine; f32 weights only.
    #[arg(long)]
    pub device: Option<String>,
}

/// A `cells` x `cells` map prepared as the network's local or global input
/// ([`marsloc_core::engine::input`]), as in training. A map of another size
/// is refused, not cropped: the caller decides what the network sees.
fn prepare(raster: &Raster, path: &Path, cells: usize, global: bool) -> Result<Vec<f32>> {
    let (w, h) = (raster.width(), raster.height());
    if w != cells || h != cells {
        bail!(
            "{}: the map is {w} x {h} cells; the model takes {cells} x {cells}",
            path.display()
        );
    }
    let prepared = if global {
        global_input(raster)
    } else {
        local_input(raster)
    };
    prepared.with_context(|| format!("{}", path.display()))
}

/// `marsloc predict`.
pub fn run_predict(args: PredictArgs) -> Result<()> {
    let dir = store::model_dir(&args.model);
    let file = store::read_model_file(&dir)?;
    let m: &ModelConfig = &file.model;
    let read = |p: &Path| -> Result<Raster> {
        Ok(read_dem(p, &ReadOptions::default())
            .with_context(|| format!("{}", p.display()))?
            .raster)
    };
    let (local_map, global_map) = (read(&args.local)?, read(&args.global)?);
    let (lr, gr) = (local_map.resolution_m(), global_map.resolution_m());
    if let Some(r) = file.resolution {
        // A model trained on two cell sizes takes each map at its own.
        for (have, want, path) in [(lr, r.local_m, &args.local), (gr, r.global_m, &args.global)] {
            if (have - want).abs() > 1e-3 * want {
                bail!(
                    "{}: {have} m cells, but the model was trained on {want} m cells for it \
                     (resample it with marsloc dem convert --resolution {want})",
                    path.display()
                );
            }
        }
    } else if (lr - gr).abs() > 1e-3 * gr {
        bail!(
            "{}: {lr} m cells, but {} has {gr} m cells; the network compares maps of one cell size \
             (resample one with marsloc dem convert --resolution)",
            args.local.display(),
            args.global.display()
        );
    }
    let local = prepare(&local_map, &args.local, m.local_cells, false)?;
    let global = prepare(&global_map, &args.global, m.global_cells, true)?;
    let (d, runtime) = match &args.device {
        None => (
            Engine::load(&dir)?.predict(&local, &global)?,
            "engine".to_string(),
        ),
        Some(name) => (
            burn_predict(&dir, name, m, local, global)?,
            format!("burn-{name}"),
        ),
    };
    let score = marsloc_core::matching::net::distance_score(f64::from(d), file.scale_m);
    if args.json {
        println!(
            "{}",
            serde_json::json!({
                "distance_m": d,
                "score": score,
                "model": dir,
                "local": args.local,
                "global": args.global,
                "runtime": runtime,
            })
        );
    } else {
        println!("predicted distance {d:.2} m (score {score:.3})");
    }
    Ok(())
}

/// Arguments of `marsloc rank`.
#[derive(Debug, Args)]
#[command(
    after_long_help = "Simulates COUNT local maps on the DEM (the default rover: noise, \
    warp, occlusion) at the DEM's own cell size, and asks the network for the distance of each to \
    its aligned orbital patch and to one shifted SHIFT cells in a random direction. A network \
    that can localize predicts the shifted patch farther nearly always; one at chance, half the \
    time. Map i is the same for every model (seeded by --seed), so two models are compared on the \
    same maps. A model trained at another cell size takes the DEM's cells as its own."
)]
pub struct RankArgs {
    /// Model directory of a Siamese (thesis) network.
    #[arg(long)]
    pub model: PathBuf,
    /// The DEM to draw the local maps and patches from.
    #[arg(long)]
    pub dem: PathBuf,
    /// How far the farther patch is shifted, in the DEM's cells.
    #[arg(long, default_value_t = 30.0)]
    pub shift_cells: f64,
    /// Local maps to test.
    #[arg(long, default_value_t = 200)]
    pub count: usize,
    /// Seed of the simulated maps.
    #[arg(long, default_value_t = 7)]
    pub seed: u64,
    /// Also write every map's two predicted distances as a scatter plot (PNG).
    #[arg(long)]
    pub plot: Option<PathBuf>,
    /// Print JSON (with every map's two distances) instead of sentences.
    #[arg(long)]
    pub json: bool,
}

/// `marsloc rank`.
pub fn run_rank(args: RankArgs) -> Result<()> {
    use marsloc_core::model::{DENSE_KIND, model_kind};
    use marsloc_core::sim::ranking::shift_ranking;
    if args.count == 0 {
        bail!("--count must be at least 1");
    }
    if !(args.shift_cells.is_finite() && args.shift_cells > 0.0) {
        bail!(
            "--shift-cells {}: must be a positive number of cells",
            args.shift_cells
        );
    }
    if let Some(p) = &args.plot {
        marsloc_core::io::check_output(p, &[&args.dem, &args.model])?;
    }
    let dir = store::model_dir(&args.model);
    if model_kind(&dir)? == DENSE_KIND {
        bail!(
            "{}: a dense model scores whole windows, not distances; rank takes a Siamese model \
             (test a dense model with marsloc evaluate --methods dense)",
            args.model.display()
        );
    }
    let mut engine = Engine::load(&dir)?;
    let dem = super::methods::read(&args.dem)?;
    let bar = super::embed::progress_bar("ranking");
    bar.set_length(args.count as u64);
    let r = shift_ranking(
        &mut engine,
        &dem,
        args.seed,
        args.count,
        args.shift_cells,
        |done| bar.set_position(done as u64),
    )
    .with_context(|| format!("{}", args.dem.display()))?;
    bar.finish_and_clear();
    if let Some(p) = &args.plot {
        use marsloc_core::plot::{ChartStyle, Series, save, scatter};
        let points = r
            .aligned_m
            .iter()
            .zip(&r.shifted_m)
            .map(|(&a, &s)| (f64::from(a), f64::from(s)))
            .collect();
        let style = ChartStyle::new(
            format!(
                "{}: {:.0} % of {} maps rank the {:.0} m shift farther",
                args.dem
                    .file_name()
                    .map_or_else(String::new, |n| n.to_string_lossy().into_owned()),
                100.0 * r.fraction,
                r.count,
                r.shift_m
            ),
            "predicted distance to the aligned patch (m)",
            "predicted distance to the shifted patch (m)",
        );
        let series = Series {
            name: "one local map (above the diagonal: ranked right)".into(),
            points,
        };
        save(&scatter(&style, &[series], true)?, p)?;
    }
    if args.json {
        println!(
            "{}",
            serde_json::json!({
                "model": dir,
                "dem": args.dem,
                "seed": args.seed,
                "resolution_m": dem.resolution_m(),
                "ranking": r,
            })
        );
    } else {
        println!(
            "{} of {} maps ({:.1} %) put the patch shifted {} cells ({:.1} m) farther than the aligned one",
            r.ranked,
            r.count,
            100.0 * r.fraction,
            r.shift_cells,
            r.shift_m
        );
        println!(
            "median predicted distance: {:.2} m aligned, {:.2} m shifted",
            r.median_aligned_m, r.median_shifted_m
        );
        if let Some(p) = &args.plot {
            println!("scatter plot: {}", p.display());
        }
    }
    Ok(())
}

/// One prediction on burn's forward pass (the training implementation), for
/// users who want it on a GPU or to cross-check the engine.
fn burn_predict(
    dir: &Path,
    device: &str,
    m: &ModelConfig,
    local: Vec<f32>,
    global: Vec<f32>,
) -> Result<f32> {
    use burn::tensor::{Tensor, TensorData};
    let device = marsloc_nn::device::select(device)?;
    let (net, _) = store::load(dir, &device)?;
    let l = Tensor::<4>::from_data(
        TensorData::new(local, [1, 1, m.local_cells, m.local_cells]),
        &device,
    );
    let g = Tensor::<4>::from_data(
        TensorData::new(global, [1, 1, m.global_cells, m.global_cells]),
        &device,
    );
    Ok(net
        .forward(l, g)
        .into_data()
        .try_to_vec::<f32>()
        .map_err(|e| anyhow::anyhow!("{e:?}"))?[0])
}

/// Arguments of `marsloc export`.
#[derive(Debug, Args)]
#[command(
    after_long_help = "The copy holds the same model.toml and the weights re-encoded. \
    int8 stores every convolution and dense weight as I8 with one f32 scale per output channel \
    in a tensor named NAME.qscale (value = code * scale); batch-norm statistics and biases stay \
    f32. localize, evaluate, embed and predict read every format; training and \
    `predict --device` need f32. The command checks the copy: predictions of both on \
    synthesized terrain pairs, and the largest difference."
)]
pub struct ExportArgs {
    /// Model directory to read (model.toml + model.safetensors).
    #[arg(long)]
    pub model: PathBuf,
    /// Weight format of the copy: f32, f16, bf16 or int8.
    #[arg(long, default_value = "int8")]
    pub weights: WeightFormat,
    /// Output model directory (created; must not be the input; `--out` is
    /// the old spelling).
    #[arg(short, long = "output", alias = "out")]
    pub out: PathBuf,
    /// Synthesized pairs to compare the two models on.
    #[arg(long, default_value_t = 64)]
    pub check_pairs: usize,
    /// Print JSON instead of a sentence.
    #[arg(long)]
    pub json: bool,
}

/// `marsloc export`.
pub fn run_export(args: ExportArgs) -> Result<()> {
    let src = store::model_dir(&args.model);
    let src_weights = src.join(marsloc_core::model::WEIGHTS_FILE);
    let toml_path = src.join("model.toml");
    let mut original = Engine::load(&src)?;
    let toml_text =
        std::fs::read_to_string(&toml_path).with_context(|| format!("{}", toml_path.display()))?;
    let tensors = read_safetensors(&src_weights)?;
    let bytes = encode(&tensors, args.weights)
        .map_err(|e| anyhow::anyhow!("{}: {e}", src_weights.display()))?;
    if std::fs::canonicalize(&args.out).ok() == std::fs::canonicalize(&src).ok() {
        bail!(
            "{}: the output must not be the input model",
            args.out.display()
        );
    }
    std::fs::create_dir_all(&args.out)
        .with_context(|| format!("cannot create {}", args.out.display()))?;
    // The weights first: a model.toml without its weights is never left.
    write_atomic(args.out.join(marsloc_core::model::WEIGHTS_FILE), &bytes)?;
    write_atomic(args.out.join("model.toml"), toml_text.as_bytes())?;
    let mut copy = Engine::load(&args.out)?;

    // The check: both models on the same synthesized pairs.
    let cfg = original.config().clone();
    let terrain = synthesize(&TerrainConfig {
        width: 512,
        height: 512,
        seed: 1,
        ..TerrainConfig::default()
    })?;
    let sim = SimConfig {
        map_length_m: cfg.local_cells as f64,
        global_map_length_m: Some(cfg.global_cells as f64),
        ..SimConfig::default()
    };
    let pairs = PairGenerator::new(&terrain, sim)?.batch(7, 0, args.check_pairs)?;
    let mut diffs = Vec::with_capacity(pairs.len());
    for p in &pairs {
        let a = original.predict(&p.local, &p.global)?;
        let b = copy.predict(&p.local, &p.global)?;
        diffs.push(((a - b).abs() as f64, a.abs() as f64));
    }
    let max_diff = diffs.iter().map(|d| d.0).fold(0.0, f64::max);
    // Relative to the mean predicted distance: near-zero predictions would
    // make a per-pair ratio meaningless.
    let mean = diffs.iter().map(|d| d.1).sum::<f64>() / diffs.len().max(1) as f64;
    let max_rel = max_diff / mean.max(1e-9);
    let (from_mb, to_mb) = (
        std::fs::metadata(&src_weights)
            .map(|m| m.len())
            .unwrap_or(0) as f64
            / 1e6,
        bytes.len() as f64 / 1e6,
    );
    if args.json {
        println!(
            "{}",
            serde_json::json!({
                "model": src,
                "out": args.out,
                "weights": args.weights.to_string(),
                "arithmetic": copy.arithmetic().name(),
                "size_mb_in": from_mb,
                "size_mb_out": to_mb,
                "check_pairs": pairs.len(),
                "max_abs_diff_m": max_diff,
                "max_diff_over_mean": max_rel,
            })
        );
    } else {
        println!(
            "{} -> {} ({}, run in {} arithmetic): {from_mb:.2} MB -> {to_mb:.2} MB; on {} \
             synthesized pairs the predicted distances differ by at most {max_diff:.3} m ({:.2} % \
             of their mean)",
            src.display(),
            args.out.display(),
            args.weights,
            copy.arithmetic().name(),
            pairs.len(),
            100.0 * max_rel
        );
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_documented_defaults_are_the_code_defaults() {
        let parsed = TrainConfig::from_toml(DEFAULT_CONFIG, None).unwrap();
        assert_eq!(parsed.into_inner(), TrainConfig::default());
    }
}
