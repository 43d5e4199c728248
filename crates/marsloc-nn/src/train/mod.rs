//! Training (thesis sections 3.3 and 4.1): pairs made on the fly from one or
//! more training DEMs, validation on a different DEM, early stopping, a
//! checkpoint every epoch, resume after an interrupt, metrics and plots.
//!
//! A run directory holds:
//!
//! - `train.toml`: the resolved config (what `--resume` continues);
//! - `metrics.csv`: one row per finished epoch;
//! - `loss.png` (thesis figure 4.2b) and `scatter.png` (figure 4.2a, the
//!   latest epoch; every epoch's is kept in `plots/`);
//! - `checkpoint.json` and `checkpoints/`: the latest consistent state
//!   (weights and optimizer state in burnpack, which keeps parameter
//!   identities so Adam's moments survive a resume);
//! - `best/` and, at the end, `model/`: model directories (see [`crate::store`]).
//!
//! Design decisions:
//! - Data is deterministic: batch `b` of a run is pairs `b * batch_size ..`
//!   of the seed (with `train.group_size` k > 1, groups `b * batch_size / k
//!   ..`), so a resumed run sees exactly the batches it would have seen. The backend's random numbers (dropout masks) are reseeded at
//!   every step from the seed and the step's number, so one config, seed
//!   and thread count give the same metrics and weights, bit for bit,
//!   whether or not the run was killed and resumed or extended with more
//!   epochs (`TrainOptions::extend_to`).
//! - A checkpoint is a new directory, and `checkpoint.json` (written last,
//!   atomically) points at it, so a `kill -9` at any moment leaves the
//!   previous checkpoint intact. Ctrl-C stops after the current step and
//!   checkpoints mid-epoch, so nothing is lost; `kill -9` loses at most the
//!   epoch in progress, which a resume redoes on the same data.
//! - A non-finite loss or weight stops training with an error naming the
//!   epoch and step; the last good checkpoint is not overwritten.

mod checkpoint;
mod config;
mod report;
mod schedule;
mod start;

pub(crate) use checkpoint::{CheckpointState, load_checkpoint_state, save_checkpoint_state};
pub(crate) use config::make_optimizer_of;
pub(crate) use config::resolve_path;
pub use config::{DataConfig, OptimizerKind, TrainConfig, TrainSettings, load_dem};
pub(crate) use report::epoch_bar;
pub use report::{EpochMetrics, correlation};
pub use schedule::LrSchedule;
pub use start::{
    Shaping, Start, blur_depthwise, load_backbone, mirror_global, zero_residual_gammas,
};

use crate::error::{Error, Result};
use crate::siamese::SiameseNet;
use crate::store;
use burn::module::Module;
use burn::optim::GradientsParams;
use burn::store::ModuleSnapshot;
use burn::tensor::{Device, Tensor, TensorData};
use config::make_optimizer;
use marsloc_core::config::Valid;
use marsloc_core::io::write_atomic;
use marsloc_core::model::{MODEL_FORMAT, ModelFile, Provenance, WEIGHTS_FILE};
use marsloc_core::netconfig::ModelConfig;
use marsloc_core::sim::pairs::{Pair, PairGenerator, PairMix, PairSource, group_distances};
use marsloc_core::sim::stream::PairStream;
use report::{write_loss_plot, write_metrics, write_scatter};
use serde::{Deserialize, Serialize};
use std::io::IsTerminal;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Instant;

/// What `checkpoint.json` holds: everything but the tensors.
#[derive(Debug, Clone, Serialize, Deserialize)]
struct TrainerState {
    /// Epochs finished.
    epoch: usize,
    /// Steps finished in the epoch in progress (nonzero only after Ctrl-C).
    step: usize,
    /// Sum of the training loss over those steps.
    loss_sum: f64,
    /// (predicted, true) distance of every training pair of those steps.
    #[serde(default)]
    train_pred: Vec<(f32, f32)>,
    /// Elapsed training seconds of the epoch in progress.
    epoch_seconds: f64,
    /// Best validation loss so far.
    best_val: f64,
    /// Epoch of the best validation loss.
    best_epoch: usize,
    /// Epochs since the best.
    wait: usize,
    /// The checkpoint directory, relative to the run.
    dir: String,
    /// Finished epochs.
    history: Vec<EpochMetrics>,
    /// True when training ended (early stop or last epoch).
    finished: bool,
}

impl CheckpointState for TrainerState {
    fn dir_mut(&mut self) -> &mut String {
        &mut self.dir
    }
    fn name(&self) -> String {
        format!("epoch-{:04}-step-{:05}", self.epoch, self.step)
    }
}

/// Options of one training call.
#[derive(Debug, Clone, Default)]
pub struct TrainOptions {
    /// Continue the run in the output directory.
    pub resume: bool,
    /// With `resume`: train until this many epochs in all, also when the run
    /// had finished (it is reopened; patience counts afresh).
    pub extend_to: Option<usize>,
    /// No progress bar.
    pub quiet: bool,
    /// Set to stop after the current step with a checkpoint (Ctrl-C).
    pub interrupt: Option<Arc<AtomicBool>>,
    /// The command line, kept in `model.toml`.
    pub command: String,
}

/// How a training call ended.
#[derive(Debug, Clone)]
pub struct TrainOutcome {
    /// Every finished epoch.
    pub history: Vec<EpochMetrics>,
    /// Epoch of the best validation loss.
    pub best_epoch: usize,
    /// The best validation loss.
    pub best_val: f64,
    /// The final model directory (absent when interrupted).
    pub model_dir: Option<PathBuf>,
    /// True when stopped by an interrupt (resume to continue).
    pub interrupted: bool,
    /// True when early stopping ended the run.
    pub early_stopped: bool,
}

/// Stacks pairs into `[b, 1, n, n]` local and global tensors and true distances.
pub fn batch_tensors(
    pairs: &[Pair],
    model: &ModelConfig,
    device: &Device,
) -> (Tensor<4>, Tensor<4>, Tensor<1>) {
    let b = pairs.len();
    let (l, g) = (model.local_cells, model.global_cells);
    let local: Vec<f32> = pairs.iter().flat_map(|p| p.local.iter().copied()).collect();
    let global: Vec<f32> = pairs
        .iter()
        .flat_map(|p| p.global.iter().copied())
        .collect();
    let truth: Vec<f32> = pairs.iter().map(|p| p.distance_m as f32).collect();
    (
        Tensor::from_data(TensorData::new(local, [b, 1, l, l]), device),
        Tensor::from_data(TensorData::new(global, [b, 1, g, g]), device),
        Tensor::from_data(TensorData::new(truth, [b]), device),
    )
}

/// Predicted distances of pairs, in batches, on a plain (inference) device.
pub fn predict_pairs(
    net: &SiameseNet,
    pairs: &[Pair],
    model: &ModelConfig,
    batch: usize,
    device: &Device,
) -> Result<Vec<f32>> {
    let mut out = Vec::with_capacity(pairs.len());
    for chunk in pairs.chunks(batch.max(1)) {
        let (l, g, _) = batch_tensors(chunk, model, device);
        let p = net
            .forward(l, g)
            .into_data()
            .try_to_vec::<f32>()
            .map_err(|e| Error::Training(format!("cannot read the predictions: {e:?}")))?;
        out.extend(p);
    }
    Ok(out)
}

fn all_finite(net: &SiameseNet) -> bool {
    net.collect(None, None, false).into_iter().all(|t| {
        t.to_bytes()
            .map(|b| {
                b.chunks_exact(4)
                    .all(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]).is_finite())
            })
            .unwrap_or(false)
    })
}

/// The calibration DEMs by name: `names`, or the default tiles
/// ([`marsloc_core::calibration::DEFAULT_NET_CALIBRATION_DEMS`]) when empty.
pub fn calibration_dem_names(names: &[String]) -> Vec<String> {
    if names.is_empty() {
        marsloc_core::calibration::DEFAULT_NET_CALIBRATION_DEMS
            .iter()
            .map(|s| s.to_string())
            .collect()
    } else {
        names.to_vec()
    }
}

/// The calibration DEMs `names`, read or synthesized as `data` says
/// ([`load_dem`]); a DEM of `data.train` is refused, as a model is
/// calibrated on terrain it never saw. Shared by both kinds of model.
pub fn load_calibration_dems(
    names: &[String],
    data: &DataConfig,
) -> Result<Vec<(String, marsloc_core::Raster)>> {
    if let Some(n) = names.iter().find(|n| data.train.contains(n)) {
        return Err(Error::Config(format!(
            "{n} is a training DEM of this model; calibrate on terrain it never saw"
        )));
    }
    names
        .iter()
        .map(|n| {
            load_dem(n, data)
                .map(|d| (n.clone(), d))
                .map_err(|e| Error::Config(format!("calibration DEM {n}: {e}")))
        })
        .collect()
}

/// Calibrates the Siamese model in `model_dir` (trained with `cfg`) on the
/// DEMs `names` (synthesized ones at `train.calibration_tile_cells`; never
/// a training DEM) with `fixes` simulated fixes, and writes the chosen bar
/// into its `model.toml` ([`marsloc_core::calibration::calibrate_net`]).
pub fn calibrate_model(
    model_dir: &Path,
    cfg: &TrainConfig,
    names: &[String],
    fixes: usize,
    quiet: bool,
) -> Result<marsloc_core::model::NetCalibration> {
    use marsloc_core::calibration::{NetCalibrationPlan, calibrate_net};
    use marsloc_core::engine::Engine;
    let t = &cfg.train;
    let data = DataConfig {
        synth_cells: t.calibration_tile_cells,
        ..cfg.data.clone()
    };
    let dems = load_calibration_dems(names, &data)?;
    let mut file = store::read_model_file(model_dir)?;
    let plan =
        NetCalibrationPlan::for_sensor(&cfg.sim, fixes, t.calibration_window_cells, cfg.seed);
    let bar = |what: &str| {
        let b = if quiet {
            indicatif::ProgressBar::hidden()
        } else {
            indicatif::ProgressBar::new(1)
        };
        b.set_style(
            indicatif::ProgressStyle::with_template(&format!(
                "{what} [{{bar:30}}] {{pos}}/{{len}} {{elapsed}} ETA {{eta}}"
            ))
            .expect("valid template")
            .progress_chars("=> "),
        );
        b
    };
    let (embedding, fixing) = (bar("embedding"), bar("calibrating"));
    fixing.set_length(fixes as u64);
    let cal = calibrate_net(
        Engine::load(model_dir)?,
        &dems,
        &plan,
        |what, done, total| {
            let b = if what.is_empty() { &fixing } else { &embedding };
            b.set_length(total as u64);
            b.set_position(done as u64);
        },
    )?;
    embedding.finish_and_clear();
    fixing.finish_and_clear();
    file.calibration = Some(cal.clone());
    let (toml_path, _) = marsloc_core::model::model_files(model_dir);
    let text = toml::to_string_pretty(&file).map_err(|e| Error::Config(e.to_string()))?;
    write_atomic(&toml_path, text.as_bytes())?;
    Ok(cal)
}

/// The `model.toml` of weights from after `epochs` finished epochs, with
/// validation loss `val`.
fn model_file(cfg: &TrainConfig, epochs: usize, opts: &TrainOptions, val: f64) -> ModelFile {
    ModelFile {
        format: MODEL_FORMAT.into(),
        model: cfg.model.clone(),
        scale_m: cfg.sim.shift_std_m,
        resolution: Some(marsloc_core::model::TrainedResolution {
            local_m: cfg.sim.local_size().resolution_m,
            global_m: cfg.sim.global_size().resolution_m,
        }),
        training: Provenance {
            train_dems: cfg.data.train.clone(),
            validation_dem: cfg.data.validation.clone(),
            epochs,
            pairs_seen: (epochs * cfg.train.steps_per_epoch * cfg.train.batch_size) as u64,
            validation_loss: val,
            loss: format!("{:?}", cfg.train.loss).to_lowercase(),
            command: opts.command.clone(),
            start: cfg.train.start.describe(),
        },
        calibration: None,
    }
}

/// The config a run goes on with, shared by both trainers: on resume the
/// run's own `train.toml` (read by `parse`; a directory with no run is
/// refused), otherwise `config`, refusing a directory that already holds a
/// run. Nothing is created either way.
pub(crate) fn run_config<T: Clone>(
    config: &Valid<T>,
    out: &Path,
    resume: bool,
    parse: impl Fn(&str) -> Result<Valid<T>>,
) -> Result<Valid<T>> {
    let cfg_path = out.join("train.toml");
    if resume {
        if !(cfg_path.is_file() && out.join("checkpoint.json").is_file()) {
            return Err(Error::Training(format!(
                "{}: no run to resume here (no train.toml and checkpoint.json); start one without --resume",
                out.display()
            )));
        }
        let text = std::fs::read_to_string(&cfg_path).map_err(|e| Error::io(&cfg_path, e))?;
        return parse(&text).map_err(|e| Error::model(&cfg_path, e.to_string()));
    }
    if out.join("checkpoint.json").exists() {
        return Err(Error::Training(format!(
            "{} already holds a run; pass --resume to continue it or choose another --out",
            out.display()
        )));
    }
    Ok(config.clone())
}

/// The backend seed of global step `step`: a mix of the run's seed and the
/// step's number (SplitMix64's finaliser), so that every step's dropout
/// masks are fixed whatever came before in this process.
fn step_seed(seed: u64, step: usize) -> u64 {
    let mut z = seed
        ^ (step as u64)
            .wrapping_add(1)
            .wrapping_mul(0x9e37_79b9_7f4a_7c15);
    z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
    z ^ (z >> 31)
}

/// Trains a network as `config` says into the run directory `out`.
///
/// With `opts.resume`, the config is read from `out/train.toml` and the run
/// continues from `out/checkpoint.json`; `config` is then ignored.
pub fn train(config: &Valid<TrainConfig>, out: &Path, opts: &TrainOptions) -> Result<TrainOutcome> {
    // Everything is read and checked (config, device, DEMs, the start)
    // before the run directory is created, so a failure leaves nothing.
    let cfg_path = out.join("train.toml");
    let mut cfg = run_config(config, out, opts.resume, |text| {
        TrainConfig::from_toml(text, None)
    })?;
    if let (true, Some(epochs)) = (opts.resume, opts.extend_to) {
        // Checked against the epochs done once the checkpoint is read.
        let mut extended = cfg.into_inner();
        extended.train.epochs = epochs;
        cfg = Valid::new(extended)?;
    }
    let t = &cfg.train;
    let device = crate::device::select(&t.device)?;
    let ad = device.clone().autodiff();
    ad.seed(cfg.seed);

    // Data: a mix of the training DEMs, and a fixed validation set.
    let mut generators = Vec::new();
    for name in &cfg.data.train {
        let dem = load_dem(name, &cfg.data)?;
        generators.push(
            PairGenerator::new(&dem, cfg.sim.clone())
                .map_err(|e| Error::Config(format!("{name}: {e}")))?,
        );
    }
    let source: Arc<dyn PairSource> = Arc::new(PairMix::new(generators)?);
    let val_dem = load_dem(&cfg.data.validation, &cfg.data)?;
    let val_gen = PairGenerator::new(&val_dem, cfg.sim.clone())
        .map_err(|e| Error::Config(format!("{}: {e}", cfg.data.validation)))?;
    let val_pairs = val_gen.batch(cfg.seed ^ 0x7661_6c69_6461_7465, 0, t.validation_pairs)?;
    let val_truth: Vec<f32> = val_pairs.iter().map(|p| p.distance_m as f32).collect();

    let mut net = SiameseNet::new(&cfg.model, &ad);
    if opts.resume {
        // The checkpoint brings the weights.
    } else {
        t.start.apply(&mut net, &cfg.model, cfg.seed)?;
        std::fs::create_dir_all(out).map_err(|e| Error::io(out, e))?;
        let text = toml::to_string_pretty(&cfg).map_err(|e| Error::Config(e.to_string()))?;
        write_atomic(&cfg_path, text.as_bytes())?;
    }
    let mut optim = make_optimizer(t);
    let mut state = TrainerState {
        epoch: 0,
        step: 0,
        loss_sum: 0.0,
        train_pred: Vec::new(),
        epoch_seconds: 0.0,
        best_val: f64::MAX, // JSON has no infinity
        best_epoch: 0,
        wait: 0,
        dir: String::new(),
        history: Vec::new(),
        finished: false,
    };
    if opts.resume {
        (state, optim) = load_checkpoint_state(out, &mut net, optim)?;
        if let Some(epochs) = opts.extend_to {
            if epochs <= state.history.len() {
                return Err(Error::Config(format!(
                    "--epochs {epochs}: the run in {} already has {} epochs; ask for more to extend it",
                    out.display(),
                    state.history.len()
                )));
            }
            let text = toml::to_string_pretty(&cfg).map_err(|e| Error::Config(e.to_string()))?;
            write_atomic(&cfg_path, text.as_bytes())?;
            state.finished = false;
            state.wait = 0;
        }
        if state.finished {
            return Err(Error::Training(format!(
                "the run in {} has already finished ({} epochs); its model is in {}",
                out.display(),
                state.history.len(),
                out.join("model").display()
            )));
        }
    }
    let loss_fn = cfg.loss();
    let loss_name = format!("{:?}", t.loss).to_lowercase();
    let first_batch = (state.epoch * t.steps_per_epoch + state.step) as u64;
    let grouping = cfg.grouping();
    let mut stream = PairStream::grouped(
        source,
        cfg.seed,
        t.batch_size,
        grouping,
        first_batch,
        t.prefetch,
    )?;

    let bar = epoch_bar(t.steps_per_epoch, opts.quiet);
    let log_lines = !std::io::stderr().is_terminal() && !opts.quiet;
    let interrupted = || {
        opts.interrupt
            .as_ref()
            .is_some_and(|f| f.load(Ordering::SeqCst))
    };
    let mut early_stopped = false;

    while state.epoch < t.epochs {
        let epoch = state.epoch + 1;
        bar.set_prefix(format!("epoch {epoch}/{}", t.epochs));
        bar.set_position(state.step as u64);
        let started = Instant::now();
        let prior_seconds = state.epoch_seconds;
        let steps_before = state.step;
        while state.step < t.steps_per_epoch {
            if interrupted() {
                state.epoch_seconds = prior_seconds + started.elapsed().as_secs_f64();
                save_checkpoint_state(out, &net, &optim, &mut state)?;
                bar.abandon_with_message("interrupted; checkpoint saved");
                return Ok(TrainOutcome {
                    history: state.history.clone(),
                    best_epoch: state.best_epoch,
                    best_val: state.best_val,
                    model_dir: None,
                    interrupted: true,
                    early_stopped: false,
                });
            }
            let pairs = stream.next_batch()?;
            ad.seed(step_seed(
                cfg.seed,
                state.epoch * t.steps_per_epoch + state.step,
            ));
            let (l, g, truth) = batch_tensors(&pairs, &cfg.model, &ad);
            let (pred, truth) = match grouping {
                None => (net.forward(l, g), truth),
                Some(gr) => {
                    let d = group_distances(&pairs, gr.size);
                    let n = d.len();
                    let pred = net.compare_groups(net.embed_local(l), net.embed_global(g), gr.size);
                    (pred, Tensor::from_data(TensorData::new(d, [n]), &ad))
                }
            };
            if let Ok(values) = pred.clone().into_data().try_to_vec::<f32>() {
                // The pairs' own distances (a group's diagonal), comparable
                // with validation.
                let k = grouping.map_or(1, |g| g.size);
                state
                    .train_pred
                    .extend(pairs.iter().enumerate().map(|(i, p)| {
                        (
                            values[(i / k) * k * k + (i % k) * (k + 1)],
                            p.distance_m as f32,
                        )
                    }));
            }
            let loss = loss_fn.forward(pred, truth);
            let value = loss
                .clone()
                .into_data()
                .try_to_vec::<f32>()
                .map(|v| v[0] as f64)
                .unwrap_or(f64::NAN);
            if !value.is_finite() {
                bar.abandon();
                return Err(Error::Training(format!(
                    "the loss became {value} at epoch {epoch}, step {}; the last good checkpoint is kept \
                     in {} (lower train.learning_rate, then --resume)",
                    state.step + 1,
                    if state.dir.is_empty() {
                        "nowhere yet".to_string()
                    } else {
                        out.join(&state.dir).display().to_string()
                    }
                )));
            }
            let grads = GradientsParams::from_grads(loss.backward(), &net);
            let lr = t.lr_schedule.rate(
                t.learning_rate,
                state.epoch * t.steps_per_epoch + state.step,
                t.steps_per_epoch,
            );
            net = optim.step(lr, net, grads);
            state.step += 1;
            state.loss_sum += value;
            let secs = started.elapsed().as_secs_f64();
            let rate = ((state.step - steps_before) * t.batch_size) as f64 / secs.max(1e-9);
            bar.set_position(state.step as u64);
            bar.set_message(format!(
                "loss {:.4} {rate:.0} pairs/s",
                state.loss_sum / state.step as f64
            ));
        }
        let seconds = prior_seconds + started.elapsed().as_secs_f64();
        let train_loss = state.loss_sum / t.steps_per_epoch as f64;

        // Validation in inference mode (running batch-norm statistics, no dropout).
        let plain = net.valid();
        let pred = predict_pairs(&plain, &val_pairs, &cfg.model, t.batch_size, &device)?;
        let val_loss = loss_fn.value(&pred, &val_truth);
        if !val_loss.is_finite() || !all_finite(&net) {
            bar.abandon();
            return Err(Error::Training(format!(
                "the weights became non-finite in epoch {epoch}; the last good checkpoint is kept in {}",
                if state.dir.is_empty() {
                    "nowhere yet".to_string()
                } else {
                    out.join(&state.dir).display().to_string()
                }
            )));
        }
        let val_mae_m = pred
            .iter()
            .zip(&val_truth)
            .map(|(p, t)| (p - t).abs() as f64)
            .sum::<f64>()
            / pred.len() as f64;
        let val_corr = correlation(&pred, &val_truth);
        let (tp, tt): (Vec<f32>, Vec<f32>) = state.train_pred.drain(..).unzip();
        let train_corr = correlation(&tp, &tt);
        let m = EpochMetrics {
            epoch,
            train_loss,
            val_loss,
            val_mae_m,
            val_corr,
            pairs_per_s: ((t.steps_per_epoch - steps_before) * t.batch_size) as f64
                / started.elapsed().as_secs_f64().max(1e-9),
            seconds,
            train_corr,
        };
        let line = format!(
            "epoch {epoch}: train {loss_name} {train_loss:.4} (r {train_corr:.3}), validation {val_loss:.4}, MAE {val_mae_m:.2} m, r {val_corr:.3}, {:.0} pairs/s{}",
            m.pairs_per_s,
            t.lr_schedule
                .log_suffix(t.learning_rate, epoch, t.steps_per_epoch)
        );
        if log_lines {
            eprintln!("{line}");
        } else {
            bar.println(line);
        }
        state.history.push(m);
        state.epoch = epoch;
        state.step = 0;
        state.loss_sum = 0.0;
        state.epoch_seconds = 0.0;
        if val_loss < state.best_val - t.min_delta {
            state.best_val = val_loss;
            state.best_epoch = epoch;
            state.wait = 0;
            store::save(
                &out.join("best"),
                &plain,
                &model_file(&cfg, state.history.len(), opts, val_loss),
            )?;
        } else {
            state.wait += 1;
        }
        write_metrics(out, &state.history)?;
        write_loss_plot(out, &state.history, &loss_name)?;
        write_scatter(out, epoch, &val_truth, &pred, val_corr)?;
        if t.patience > 0 && state.wait >= t.patience {
            early_stopped = true;
            state.finished = true;
        }
        if state.epoch >= t.epochs {
            state.finished = true;
        }
        save_checkpoint_state(out, &net, &optim, &mut state)?;
        if early_stopped {
            break;
        }
    }
    bar.finish_and_clear();

    // The final model: the best epoch's weights, or the last ones, each
    // recorded as from the epoch it is.
    let model_dir = out.join("model");
    if t.restore_best && out.join("best").join(WEIGHTS_FILE).exists() {
        let (best, _) = store::load(&out.join("best"), &device)?;
        store::save(
            &model_dir,
            &best,
            &model_file(&cfg, state.best_epoch, opts, state.best_val),
        )?;
    } else {
        let last = state.history.last().map(|m| m.val_loss).unwrap_or(f64::NAN);
        store::save(
            &model_dir,
            &net.valid(),
            &model_file(&cfg, state.history.len(), opts, last),
        )?;
    }
    if t.calibration_fixes > 0 {
        let names = calibration_dem_names(&t.calibration_dems);
        let cal = calibrate_model(&model_dir, &cfg, &names, t.calibration_fixes, opts.quiet)?;
        if !opts.quiet {
            println!(
                "calibrated: accepts {} ({} of {} calibration fixes)",
                cal.rule(),
                cal.accepted,
                cal.fixes
            );
        }
    }
    Ok(TrainOutcome {
        history: state.history.clone(),
        best_epoch: state.best_epoch,
        best_val: state.best_val,
        model_dir: Some(model_dir),
        interrupted: false,
        early_stopped,
    })
}
