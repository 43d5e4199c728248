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
//!   of the seed, so a resumed run sees exactly the batches it would have
//!   seen. Only dropout masks differ after a resume.
//! - A checkpoint is a new directory, and `checkpoint.json` (written last,
//!   atomically) points at it, so a `kill -9` at any moment leaves the
//!   previous checkpoint intact. Ctrl-C stops after the current step and
//!   checkpoints mid-epoch, so nothing is lost; `kill -9` loses at most the
//!   epoch in progress, which a resume redoes on the same data.
//! - A non-finite loss or weight stops training with an error naming the
//!   epoch and step; the last good checkpoint is not overwritten.

use crate::error::{Error, Result};
use crate::loss::{Loss, LossKind};
use crate::siamese::SiameseNet;
use crate::store;
use burn::module::Module;
use burn::optim::momentum::MomentumConfig;
use burn::optim::{AdamConfig, GradientsParams, ModuleOptimizer, SgdConfig};
use burn::store::{BurnpackStore, ModuleSnapshot, SafetensorsStore};
use burn::tensor::{Device, Tensor, TensorData};
use indicatif::{ProgressBar, ProgressDrawTarget, ProgressStyle};
use marsloc_core::Raster;
use marsloc_core::io::{ReadOptions, read_dem, write_atomic};
use marsloc_core::model::{MODEL_FORMAT, ModelFile, Provenance, WEIGHTS_FILE};
use marsloc_core::netconfig::ModelConfig;
use marsloc_core::plot::{self, ChartStyle, Series};
use marsloc_core::sim::pairs::{Pair, PairGenerator, PairMix, PairSource, SimConfig};
use marsloc_core::sim::stream::PairStream;
use marsloc_core::sim::terrain::{TerrainConfig, synthesize};
use serde::{Deserialize, Serialize};
use std::io::IsTerminal;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Instant;

/// The optimizer.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum OptimizerKind {
    /// Stochastic gradient descent, with optional momentum (Keras's form).
    Sgd,
    /// Adam (Keras's epsilon, 1e-7).
    Adam,
}

/// The `[train]` table: optimisation, schedule and stopping.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct TrainSettings {
    /// `sgd` or `adam` (thesis: SGD, section 4.2.1).
    pub optimizer: OptimizerKind,
    /// Learning rate (thesis: "low"; no value given).
    pub learning_rate: f64,
    /// SGD momentum, 0 for none.
    pub momentum: f64,
    /// Pairs per step.
    pub batch_size: usize,
    /// Most epochs to train.
    pub epochs: usize,
    /// Steps per epoch.
    pub steps_per_epoch: usize,
    /// Validation pairs, made once from the validation DEM.
    pub validation_pairs: usize,
    /// Loss: `mae`, `mse`, `wmse`, `pcl`, `msle` (thesis: `wmse`).
    pub loss: LossKind,
    /// WMSE scale, metres (thesis: the shift std; default: `sim.shift_std_m`).
    pub loss_scale_m: Option<f64>,
    /// PCL margin, metres.
    pub pcl_margin_m: f64,
    /// Epochs without improvement before stopping; 0 disables early stopping.
    pub patience: usize,
    /// Smallest validation-loss decrease that counts as improvement.
    pub min_delta: f64,
    /// End with the weights of the best validation epoch.
    pub restore_best: bool,
    /// `flex` (CPU), `cuda` or `wgpu`.
    pub device: String,
    /// Batches made ahead of the trainer.
    pub prefetch: usize,
    /// Start the global branch as a copy of the local one (separate
    /// weights that then train apart); see [`mirror_global`].
    pub mirror_init: bool,
    /// Start every residual block as the identity; see
    /// [`zero_residual_gammas`].
    pub zero_residual: bool,
    /// Start from every tensor of a trained marsloc model (its directory or
    /// its `model.safetensors`) instead of a fresh initialisation: to
    /// fine-tune a model on new terrain, or to train in stages (a
    /// curriculum). The architecture must match `[model]`; `model.weights`,
    /// `mirror_init`, `zero_residual` and `blur_init` are then ignored.
    /// Empty: none.
    pub init: String,
    /// Start every depthwise 3 x 3 kernel as a binomial blur plus a little
    /// noise; see [`blur_depthwise`].
    pub blur_init: bool,
}

impl Default for TrainSettings {
    fn default() -> Self {
        Self {
            optimizer: OptimizerKind::Sgd,
            learning_rate: 1e-3,
            momentum: 0.0,
            batch_size: 32,
            epochs: 100,
            steps_per_epoch: 100,
            validation_pairs: 320,
            loss: LossKind::Wmse,
            loss_scale_m: None,
            pcl_margin_m: 5.0,
            patience: 10,
            min_delta: 0.0,
            restore_best: true,
            device: "flex".into(),
            prefetch: 4,
            mirror_init: false,
            zero_residual: false,
            init: String::new(),
            blur_init: false,
        }
    }
}

/// The `[data]` table: where pairs come from.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct DataConfig {
    /// Training DEMs: file paths, or `synth:SEED` for synthesized Mars-like terrain.
    pub train: Vec<String>,
    /// The validation DEM (thesis: a different DTM than training).
    pub validation: String,
    /// Side of synthesized training terrain, cells.
    pub synth_cells: usize,
    /// Cell size of synthesized training terrain, metres.
    pub synth_resolution_m: f64,
}

impl Default for DataConfig {
    fn default() -> Self {
        Self {
            train: vec!["synth:1".into(), "synth:2".into()],
            validation: "synth:1000".into(),
            synth_cells: 1024,
            synth_resolution_m: 1.0,
        }
    }
}

/// A whole training config: the TOML of `marsloc train --config`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct TrainConfig {
    /// Seed of weights and data.
    pub seed: u64,
    /// The network.
    pub model: ModelConfig,
    /// How pairs are made.
    pub sim: SimConfig,
    /// Optimisation and stopping.
    pub train: TrainSettings,
    /// Training and validation DEMs.
    pub data: DataConfig,
}

impl Default for TrainConfig {
    fn default() -> Self {
        Self {
            seed: 1,
            model: ModelConfig::default(),
            sim: SimConfig::default(),
            train: TrainSettings::default(),
            data: DataConfig::default(),
        }
    }
}

impl TrainConfig {
    /// Parses and validates a training TOML; relative DEM and `train.init`
    /// paths are taken relative to `base` (the config file's directory).
    pub fn from_toml(text: &str, base: Option<&Path>) -> Result<Self> {
        let mut cfg: TrainConfig =
            toml::from_str(text).map_err(|e| Error::Config(e.message().to_string()))?;
        if let Some(base) = base {
            let fix = |p: &mut String| {
                if !p.starts_with("synth:") && Path::new(p.as_str()).is_relative() {
                    *p = base.join(&*p).to_string_lossy().into_owned();
                }
            };
            cfg.data.train.iter_mut().for_each(fix);
            fix(&mut cfg.data.validation);
            if !cfg.train.init.is_empty() {
                fix(&mut cfg.train.init);
            }
        }
        cfg.validate()?;
        Ok(cfg)
    }

    /// Checks every field against the others.
    pub fn validate(&self) -> Result<()> {
        let bad = |m: &str| Err(Error::Config(m.to_string()));
        self.model.validate()?;
        self.sim.validate()?;
        let (l, g) = (self.sim.local_size(), self.sim.global_size());
        if l.cells != self.model.local_cells || g.cells != self.model.global_cells {
            return Err(Error::Config(format!(
                "the sim makes {} x {} local and {} x {} global patches but model.local_cells = {} \
                 and model.global_cells = {}",
                l.cells, l.cells, g.cells, g.cells, self.model.local_cells, self.model.global_cells
            )));
        }
        let t = &self.train;
        if t.batch_size == 0 || t.epochs == 0 || t.steps_per_epoch == 0 {
            return bad("train.batch_size, epochs and steps_per_epoch must be at least 1");
        }
        if t.validation_pairs == 0 {
            return bad("train.validation_pairs must be at least 1");
        }
        if !(t.learning_rate > 0.0 && t.learning_rate.is_finite()) {
            return bad("train.learning_rate must be positive");
        }
        if !(0.0..1.0).contains(&t.momentum) {
            return bad("train.momentum must be in [0, 1)");
        }
        if self.data.train.is_empty() {
            return bad("data.train must name at least one DEM");
        }
        if self.data.train.contains(&self.data.validation) {
            return bad("data.validation must not be one of the training DEMs");
        }
        if self.data.synth_cells < 2 * l.cells.max(g.cells) {
            return bad("data.synth_cells must be at least twice the patch size");
        }
        Ok(())
    }

    /// The loss with its constants.
    pub fn loss(&self) -> Loss {
        Loss::new(
            self.train.loss,
            self.train.loss_scale_m.unwrap_or(self.sim.shift_std_m),
            self.train.pcl_margin_m,
        )
    }
}

/// Reads a DEM by name: a file, `synth:SEED` (the default Mars-like style)
/// or `synthvar:SEED` (a style drawn from the seed,
/// [`TerrainConfig::varied`]) synthesized at the configured size.
pub fn load_dem(name: &str, data: &DataConfig) -> Result<Raster> {
    if let Some(seed) = name.strip_prefix("synthvar:") {
        let seed: u64 = seed
            .parse()
            .map_err(|_| Error::Config(format!("\"{name}\": synthvar: needs an integer seed")))?;
        return Ok(synthesize(&TerrainConfig::varied(
            data.synth_cells,
            data.synth_cells,
            data.synth_resolution_m,
            seed,
        ))?);
    }
    if let Some(seed) = name.strip_prefix("synth:") {
        let seed: u64 = seed
            .parse()
            .map_err(|_| Error::Config(format!("\"{name}\": synth: needs an integer seed")))?;
        return Ok(synthesize(&TerrainConfig {
            width: data.synth_cells,
            height: data.synth_cells,
            resolution_m: data.synth_resolution_m,
            seed,
            ..TerrainConfig::default()
        })?);
    }
    Ok(read_dem(Path::new(name), &ReadOptions::default())?.raster)
}

/// One finished epoch.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EpochMetrics {
    /// 1-based epoch.
    pub epoch: usize,
    /// Mean training loss over the epoch's steps.
    pub train_loss: f64,
    /// Validation loss.
    pub val_loss: f64,
    /// Validation mean absolute error, metres.
    pub val_mae_m: f64,
    /// Pearson correlation of predicted and true validation distances (NaN
    /// when the predictions are constant).
    #[serde(deserialize_with = "nan_if_null")]
    pub val_corr: f64,
    /// Training throughput, pairs per second (data waits included).
    pub pairs_per_s: f64,
    /// Wall time of the epoch, seconds.
    pub seconds: f64,
    /// Pearson correlation of the training-mode predictions and the true
    /// distances over the epoch's batches: whether the network learns at
    /// all, apart from how well it carries over to the validation DEM.
    #[serde(default, deserialize_with = "nan_if_null")]
    pub train_corr: f64,
}

/// JSON has no NaN: serde_json writes it as `null`, which reads back as NaN.
fn nan_if_null<'de, D: serde::Deserializer<'de>>(d: D) -> std::result::Result<f64, D::Error> {
    Ok(Option::<f64>::deserialize(d)?.unwrap_or(f64::NAN))
}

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

/// Options of one training call.
#[derive(Debug, Clone, Default)]
pub struct TrainOptions {
    /// Continue the run in the output directory.
    pub resume: bool,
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

fn make_optimizer(t: &TrainSettings) -> ModuleOptimizer {
    make_optimizer_of(t.optimizer, t.momentum)
}

/// An optimizer of `kind` (Adam with Keras's epsilon, or SGD with
/// `momentum`, 0 for none).
pub(crate) fn make_optimizer_of(kind: OptimizerKind, momentum: f64) -> ModuleOptimizer {
    match kind {
        OptimizerKind::Adam => AdamConfig::new().with_epsilon(1e-7).init(),
        OptimizerKind::Sgd => {
            let momentum = (momentum > 0.0).then(|| {
                MomentumConfig::new()
                    .with_momentum(momentum)
                    .with_dampening(0.0)
            });
            SgdConfig::new().with_momentum(momentum).init()
        }
    }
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

/// Pearson correlation of two equally long series.
pub fn correlation(a: &[f32], b: &[f32]) -> f64 {
    let n = a.len().min(b.len()) as f64;
    if n < 2.0 {
        return f64::NAN;
    }
    let ma = a.iter().map(|&v| v as f64).sum::<f64>() / n;
    let mb = b.iter().map(|&v| v as f64).sum::<f64>() / n;
    let (mut sab, mut saa, mut sbb) = (0.0, 0.0, 0.0);
    for (&x, &y) in a.iter().zip(b) {
        let (dx, dy) = (x as f64 - ma, y as f64 - mb);
        sab += dx * dy;
        saa += dx * dx;
        sbb += dy * dy;
    }
    sab / (saa * sbb).sqrt()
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

fn write_metrics(out: &Path, history: &[EpochMetrics]) -> Result<()> {
    let mut s = String::from(
        "epoch,train_loss,val_loss,val_mae_m,val_corr,pairs_per_s,seconds,train_corr\n",
    );
    for m in history {
        s += &format!(
            "{},{:.6},{:.6},{:.4},{:.4},{:.1},{:.1},{:.4}\n",
            m.epoch,
            m.train_loss,
            m.val_loss,
            m.val_mae_m,
            m.val_corr,
            m.pairs_per_s,
            m.seconds,
            m.train_corr
        );
    }
    Ok(write_atomic(out.join("metrics.csv"), s.as_bytes())?)
}

fn write_loss_plot(out: &Path, history: &[EpochMetrics], loss_name: &str) -> Result<()> {
    let series = vec![
        Series {
            name: "training".into(),
            points: history
                .iter()
                .map(|m| (m.epoch as f64, m.train_loss))
                .collect(),
        },
        Series {
            name: "validation".into(),
            points: history
                .iter()
                .map(|m| (m.epoch as f64, m.val_loss))
                .collect(),
        },
    ];
    let style = ChartStyle::new(
        format!("{loss_name} loss"),
        "epoch",
        loss_name.to_uppercase(),
    );
    Ok(plot::save(
        &plot::lines(&style, &series)?,
        out.join("loss.png"),
    )?)
}

fn write_scatter(out: &Path, epoch: usize, truth: &[f32], pred: &[f32], corr: f64) -> Result<()> {
    let s = Series {
        name: "validation pairs".into(),
        points: truth
            .iter()
            .zip(pred)
            .map(|(&t, &p)| (t as f64, p as f64))
            .collect(),
    };
    let style = ChartStyle::new(
        format!("validation, epoch {epoch} (r = {corr:.3})"),
        "true distance (m)",
        "predicted distance (m)",
    );
    let img = plot::scatter(&style, &[s], true)?;
    std::fs::create_dir_all(out.join("plots")).map_err(|e| Error::io(out.join("plots"), e))?;
    plot::save(
        &img,
        out.join("plots")
            .join(format!("scatter_epoch_{epoch:03}.png")),
    )?;
    Ok(plot::save(&img, out.join("scatter.png"))?)
}

/// A trainer's `checkpoint.json` contents: serialisable, with the
/// checkpoint directory it points at.
pub(crate) trait CheckpointState: Serialize + for<'de> Deserialize<'de> {
    /// The checkpoint directory, relative to the run.
    fn dir_mut(&mut self) -> &mut String;
    /// The name of the checkpoint to write now.
    fn name(&self) -> String;
}

impl CheckpointState for TrainerState {
    fn dir_mut(&mut self) -> &mut String {
        &mut self.dir
    }
    fn name(&self) -> String {
        format!("epoch-{:04}-step-{:05}", self.epoch, self.step)
    }
}

fn save_checkpoint(
    out: &Path,
    net: &SiameseNet,
    optim: &ModuleOptimizer,
    state: &mut TrainerState,
) -> Result<()> {
    save_checkpoint_state(out, net, optim, state)
}

/// Writes the weights and optimizer state into a new checkpoint directory,
/// then `checkpoint.json` (atomically) pointing at it, then removes the
/// previous checkpoint: a kill at any moment leaves one whole checkpoint.
pub(crate) fn save_checkpoint_state<M: ModuleSnapshot, S: CheckpointState>(
    out: &Path,
    net: &M,
    optim: &ModuleOptimizer,
    state: &mut S,
) -> Result<()> {
    let name = state.name();
    let dir = out.join("checkpoints").join(&name);
    if dir.exists() {
        std::fs::remove_dir_all(&dir).map_err(|e| Error::io(&dir, e))?;
    }
    std::fs::create_dir_all(&dir).map_err(|e| Error::io(&dir, e))?;
    let mut store = BurnpackStore::from_file(dir.join("model.bpk")).overwrite(true);
    net.save_into(&mut store).map_err(|e| {
        Error::Training(format!(
            "cannot write the checkpoint in {}: {e}",
            dir.display()
        ))
    })?;
    optim.save(dir.join("optim.bpk")).map_err(|e| {
        Error::Training(format!(
            "cannot write the optimizer state in {}: {e}",
            dir.display()
        ))
    })?;
    let previous = std::mem::replace(state.dir_mut(), format!("checkpoints/{name}"));
    let json = serde_json::to_vec_pretty(state).expect("trainer state serialises");
    write_atomic(out.join("checkpoint.json"), &json)?;
    if !previous.is_empty() && previous != *state.dir_mut() {
        let _ = std::fs::remove_dir_all(out.join(previous));
    }
    Ok(())
}

fn load_checkpoint(
    out: &Path,
    net: &mut SiameseNet,
    optim: ModuleOptimizer,
) -> Result<(TrainerState, ModuleOptimizer)> {
    load_checkpoint_state(out, net, optim)
}

/// Reads `checkpoint.json` and loads the weights and optimizer state it
/// points at.
pub(crate) fn load_checkpoint_state<M: ModuleSnapshot, S: CheckpointState>(
    out: &Path,
    net: &mut M,
    optim: ModuleOptimizer,
) -> Result<(S, ModuleOptimizer)> {
    let path = out.join("checkpoint.json");
    let text = std::fs::read(&path).map_err(|e| Error::io(&path, e))?;
    let mut state: S = serde_json::from_slice(&text)
        .map_err(|e| Error::model(&path, format!("not a marsloc checkpoint: {e}")))?;
    let dir = out.join(state.dir_mut().as_str());
    let mut store = BurnpackStore::from_file(dir.join("model.bpk"));
    net.load_from(&mut store).map_err(|e| {
        Error::model(
            dir.join("model.bpk"),
            format!("cannot load the checkpoint: {e}"),
        )
    })?;
    let optim = optim.load(dir.join("optim.bpk")).map_err(|e| {
        Error::model(
            dir.join("optim.bpk"),
            format!("cannot load the optimizer state: {e}"),
        )
    })?;
    Ok((state, optim))
}

fn model_file(cfg: &TrainConfig, state: &TrainerState, opts: &TrainOptions, val: f64) -> ModelFile {
    ModelFile {
        format: MODEL_FORMAT.into(),
        model: cfg.model.clone(),
        scale_m: cfg.sim.shift_std_m,
        training: Provenance {
            train_dems: cfg.data.train.clone(),
            validation_dem: cfg.data.validation.clone(),
            epochs: state.history.len(),
            pairs_seen: (state.epoch * cfg.train.steps_per_epoch * cfg.train.batch_size) as u64,
            validation_loss: val,
            loss: format!("{:?}", cfg.train.loss).to_lowercase(),
            command: opts.command.clone(),
        },
    }
}

/// The progress bar of one epoch of `steps` steps (hidden when `quiet`).
pub(crate) fn epoch_bar(steps: usize, quiet: bool) -> ProgressBar {
    if quiet {
        return ProgressBar::hidden();
    }
    let b = ProgressBar::with_draw_target(Some(steps as u64), ProgressDrawTarget::stderr());
    b.set_style(
        ProgressStyle::with_template("{prefix} [{bar:30}] {pos}/{len} {msg} ETA {eta}")
            .expect("valid template")
            .progress_chars("=> "),
    );
    b
}

/// Trains a network as `config` says into the run directory `out`.
///
/// With `opts.resume`, the config is read from `out/train.toml` and the run
/// continues from `out/checkpoint.json`; `config` is then ignored.
pub fn train(config: &TrainConfig, out: &Path, opts: &TrainOptions) -> Result<TrainOutcome> {
    std::fs::create_dir_all(out).map_err(|e| Error::io(out, e))?;
    let cfg_path = out.join("train.toml");
    let cfg = if opts.resume {
        let text = std::fs::read_to_string(&cfg_path).map_err(|e| Error::io(&cfg_path, e))?;
        TrainConfig::from_toml(&text, None).map_err(|e| Error::model(&cfg_path, e.to_string()))?
    } else {
        if out.join("checkpoint.json").exists() {
            return Err(Error::Training(format!(
                "{} already holds a run; pass --resume to continue it or choose another --out",
                out.display()
            )));
        }
        config.validate()?;
        let text = toml::to_string_pretty(config).map_err(|e| Error::Config(e.to_string()))?;
        write_atomic(&cfg_path, text.as_bytes())?;
        config.clone()
    };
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
    } else if !t.init.is_empty() {
        let dir = store::model_dir(Path::new(&t.init));
        store::load_weights(&mut net, &dir.join(WEIGHTS_FILE))?;
    } else {
        if cfg.model.weights != "scratch" {
            load_backbone(&mut net, Path::new(&cfg.model.weights))?;
        } else if t.zero_residual {
            zero_residual_gammas(&mut net, cfg.model.alpha)?;
        }
        if t.blur_init {
            blur_depthwise(&mut net, cfg.seed)?;
        }
        if t.mirror_init {
            mirror_global(&mut net)?;
        }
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
        (state, optim) = load_checkpoint(out, &mut net, optim)?;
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
    let mut stream = PairStream::new(source, cfg.seed, t.batch_size, first_batch, t.prefetch)?;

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
                save_checkpoint(out, &net, &optim, &mut state)?;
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
            let (l, g, truth) = batch_tensors(&pairs, &cfg.model, &ad);
            let pred = net.forward(l, g);
            if let Ok(values) = pred.clone().into_data().try_to_vec::<f32>() {
                state.train_pred.extend(
                    values
                        .into_iter()
                        .zip(pairs.iter().map(|p| p.distance_m as f32)),
                );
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
            net = optim.step(t.learning_rate, net, grads);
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
            "epoch {epoch}: train {loss_name} {train_loss:.4} (r {train_corr:.3}), validation {val_loss:.4}, MAE {val_mae_m:.2} m, r {val_corr:.3}, {:.0} pairs/s",
            m.pairs_per_s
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
                &model_file(&cfg, &state, opts, val_loss),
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
        save_checkpoint(out, &net, &optim, &mut state)?;
        if early_stopped {
            break;
        }
    }
    bar.finish_and_clear();

    // The final model: the best epoch's weights, or the last ones.
    let model_dir = out.join("model");
    if t.restore_best && out.join("best").join(WEIGHTS_FILE).exists() {
        let (best, _) = store::load(&out.join("best"), &device)?;
        store::save(
            &model_dir,
            &best,
            &model_file(&cfg, &state, opts, state.best_val),
        )?;
    } else {
        let last = state.history.last().map(|m| m.val_loss).unwrap_or(f64::NAN);
        store::save(
            &model_dir,
            &net.valid(),
            &model_file(&cfg, &state, opts, last),
        )?;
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

/// Copies the local-branch backbone of a marsloc model into both branches
/// (the thesis's "weights from a file" option).
pub fn load_backbone(net: &mut SiameseNet, path: &Path) -> Result<()> {
    let bytes = std::fs::read(path).map_err(|e| Error::io(path, e))?;
    let st = safetensors::SafeTensors::deserialize(&bytes)
        .map_err(|e| Error::model(path, format!("not a safetensors file: {e}")))?;
    let ours = store::tensor_shapes(net);
    let mut renamed: Vec<(String, safetensors::tensor::TensorView)> = Vec::new();
    for (name, view) in st.tensors() {
        let Some(rest) = name.strip_prefix("local.backbone.") else {
            continue;
        };
        for branch in ["local", "global"] {
            let target = format!("{branch}.backbone.{rest}");
            match ours.get(&target) {
                Some(shape) if shape.as_slice() == view.shape() => {
                    renamed.push((target, view.clone()))
                }
                Some(shape) => {
                    return Err(Error::model(
                        path,
                        format!(
                            "backbone tensor {name} is {:?}, this model needs {shape:?} (another alpha?)",
                            view.shape()
                        ),
                    ));
                }
                None => {}
            }
        }
    }
    if renamed.is_empty() {
        return Err(Error::model(path, "holds no local.backbone.* tensors"));
    }
    let bytes = safetensors::serialize(renamed, None)
        .map_err(|e| Error::model(path, format!("cannot re-pack the backbone: {e}")))?;
    let mut store = SafetensorsStore::from_bytes(Some(bytes)).allow_partial(true);
    net.load_from(&mut store)
        .map_err(|e| Error::model(path, format!("cannot apply the backbone: {e}")))?;
    Ok(())
}

/// Rewrites a network's tensors through its safetensors form: `edit` gets
/// every tensor by name and returns the tensors to load back, same shape
/// (a name it returns must exist in the network; the rest keep their
/// values).
fn edit_tensors(
    net: &mut SiameseNet,
    edit: impl Fn(&str, Vec<f32>) -> Option<(String, Vec<f32>)>,
) -> Result<()> {
    let bytes = store::weights_bytes(net)?;
    let st = safetensors::SafeTensors::deserialize(&bytes)
        .map_err(|e| Error::Training(format!("cannot re-read the weights: {e}")))?;
    let mut edited: Vec<(String, Vec<usize>, Vec<u8>)> = Vec::new();
    for (name, view) in st.tensors() {
        let values: Vec<f32> = view
            .data()
            .chunks_exact(4)
            .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
            .collect();
        if let Some((target, values)) = edit(&name, values) {
            let raw = values.iter().flat_map(|v| v.to_le_bytes()).collect();
            edited.push((target, view.shape().to_vec(), raw));
        }
    }
    if edited.is_empty() {
        return Ok(());
    }
    let views = edited
        .iter()
        .map(|(name, shape, raw)| {
            safetensors::tensor::TensorView::new(safetensors::Dtype::F32, shape.clone(), raw)
                .map(|v| (name.clone(), v))
        })
        .collect::<std::result::Result<Vec<_>, _>>()
        .map_err(|e| Error::Training(format!("cannot re-pack the weights: {e}")))?;
    let bytes = safetensors::serialize(views, None)
        .map_err(|e| Error::Training(format!("cannot re-pack the weights: {e}")))?;
    let mut store = SafetensorsStore::from_bytes(Some(bytes)).allow_partial(true);
    net.load_from(&mut store)
        .map_err(|e| Error::Training(format!("cannot load the edited weights: {e}")))?;
    Ok(())
}

/// Zero-initialises the last batch-norm scale of every residual block
/// (Goyal et al. 2017), so that each such block starts as the identity and
/// the network starts effectively shallower. Meant for the observation that
/// a randomly initialised MobileNetV2 is so sensitive to its input that a
/// 2 m shift already moves the embedding as far as an unrelated patch does;
/// measured at alpha 0.35, this alone does not change that (the stride-2
/// and expanding blocks remain).
pub fn zero_residual_gammas(net: &mut SiameseNet, alpha: f64) -> Result<()> {
    let residual: Vec<String> = crate::mobilenet::residual_blocks(alpha)
        .into_iter()
        .flat_map(|id| {
            ["local", "global"].map(|b| format!("{b}.backbone.blocks.{id}.project.bn.gamma"))
        })
        .collect();
    edit_tensors(net, |name, v| {
        residual
            .iter()
            .any(|r| r == name)
            .then(|| (name.to_string(), vec![0.0; v.len()]))
    })
}

/// Starts every depthwise 3 x 3 kernel of both backbones as the binomial
/// blur `[1 2 1]^T [1 2 1] / 16` with a random sign, plus uniform noise of
/// up to 0.025 per tap. A stride-2 depthwise convolution then low-passes before
/// it subsamples (the anti-aliasing of Zhang 2019, "Making convolutional
/// networks shift-invariant again", here only as a starting point: the
/// kernels train freely). Meant for the observation that a randomly
/// initialised MobileNetV2 aliases so strongly that a 1-2 m shift moves the
/// embedding as far as an unrelated patch does; the architecture and
/// parameter count are Keras's.
pub fn blur_depthwise(net: &mut SiameseNet, seed: u64) -> Result<()> {
    use rand::{RngExt, SeedableRng};
    const BLUR: [f32; 9] = [1.0, 2.0, 1.0, 2.0, 4.0, 2.0, 1.0, 2.0, 1.0];
    let rng = std::sync::Mutex::new(rand_chacha::ChaCha8Rng::seed_from_u64(seed ^ 0xb1u64));
    edit_tensors(net, |name, v| {
        if !(name.contains(".depthwise.conv.weight") && v.len() % 9 == 0) {
            return None;
        }
        let mut rng = rng.lock().expect("no panic holds the lock");
        // Batch norm follows every depthwise convolution, so the kernel's
        // overall scale does not matter; its shape does.
        let mut out = Vec::with_capacity(v.len());
        for _ in 0..v.len() / 9 {
            let sign = if rng.random_bool(0.5) { 1.0 } else { -1.0 };
            for b in BLUR {
                let noise: f32 = rng.random_range(-0.1f32..0.1);
                out.push(sign * (b / 16.0 + noise * 0.25));
            }
        }
        Some((name.to_string(), out))
    })
}

/// Starts the global branch as an exact copy of the local one (separate
/// weights that then train apart). Two independently initialised branches
/// map the same terrain to unrelated embeddings, so training first has to
/// align them; mirrored branches give an unshifted, undistorted pair equal
/// embeddings from step 0. No-op with shared weights.
pub fn mirror_global(net: &mut SiameseNet) -> Result<()> {
    if net.global.is_none() {
        return Ok(());
    }
    edit_tensors(net, |name, v| {
        name.strip_prefix("local.")
            .map(|rest| (format!("global.{rest}"), v))
    })
}
