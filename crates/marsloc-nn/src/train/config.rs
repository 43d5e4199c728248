//! The training config of the thesis network: the `[train]` and `[data]`
//! tables and the whole TOML of `marsloc train --config`.

use crate::error::{Error, Result};
use crate::loss::{Loss, LossKind};
use crate::train::schedule::LrSchedule;
use crate::train::start::{Start, migrate_legacy_start};
use burn::optim::momentum::MomentumConfig;
use burn::optim::{AdamConfig, ModuleOptimizer, SgdConfig};
use marsloc_core::Raster;
use marsloc_core::config::{Valid, Validate, variant_from_str};
use marsloc_core::io::{ReadOptions, read_dem};
use marsloc_core::netconfig::ModelConfig;
use marsloc_core::sim::pairs::{Grouping, SimConfig};
use marsloc_core::sim::terrain::{TerrainStyle, synthesize};
use serde::{Deserialize, Serialize};
use std::path::Path;

/// The optimizer.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum OptimizerKind {
    /// Stochastic gradient descent, with optional momentum (Keras's form).
    Sgd,
    /// Adam (Keras's epsilon, 1e-7).
    Adam,
}

impl std::str::FromStr for OptimizerKind {
    type Err = String;
    /// The config spelling, `sgd` or `adam` (for `--optimizer`).
    fn from_str(s: &str) -> std::result::Result<Self, String> {
        variant_from_str(s)
    }
}

/// The `[train]` table: optimisation, schedule and stopping.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct TrainSettings {
    /// `sgd` or `adam` (thesis: SGD, section 4.2.1).
    pub optimizer: OptimizerKind,
    /// Learning rate (thesis: "low"; no value given).
    pub learning_rate: f64,
    /// How the rate moves over the steps: warm-up and cosine decay
    /// (`lr_schedule = { warmup_steps = 200, cosine_epochs = 40, final_rate
    /// = 1e-6 }`); by default constant.
    pub lr_schedule: LrSchedule,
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
    /// Pairs per group (1: independent pairs). With more, a batch is groups
    /// of pairs around one anchor each, and the loss takes every local map
    /// against every global patch of its group: `group_size^2` distances
    /// per group for `group_size` passes per branch (see
    /// [`marsloc_core::sim::pairs::Grouping`]). `batch_size` must be a
    /// multiple of it.
    pub group_size: usize,
    /// Local map centres of a group lie within this distance of its anchor,
    /// metres (default: `sim.shift_std_m`, so cross distances span the
    /// pairs' own range).
    pub group_radius_m: Option<f64>,
    /// Simulated fixes the final model's acceptance is calibrated on
    /// (`marsloc calibrate`'s, [`marsloc_core::calibration::calibrate_net`]);
    /// 0 (the default) leaves the model uncalibrated, as it costs minutes.
    pub calibration_fixes: usize,
    /// The calibration DEMs (empty: eight synthesized tiles,
    /// [`marsloc_core::calibration::DEFAULT_NET_CALIBRATION_DEMS`]); never a
    /// training DEM.
    pub calibration_dems: Vec<String>,
    /// Side of each synthesized calibration tile, cells.
    pub calibration_tile_cells: usize,
    /// Search window of each calibration fix, orbital cells a side.
    pub calibration_window_cells: usize,
    /// How the weights start (ignored on resume); see [`Start`].
    pub start: Start,
}

impl Default for TrainSettings {
    fn default() -> Self {
        Self {
            optimizer: OptimizerKind::Sgd,
            learning_rate: 1e-3,
            lr_schedule: LrSchedule::default(),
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
            group_size: 1,
            group_radius_m: None,
            calibration_fixes: 0,
            calibration_dems: Vec::new(),
            calibration_tile_cells: marsloc_core::calibration::DEFAULT_NET_CALIBRATION_TILE_CELLS,
            calibration_window_cells: 100,
            start: Start::default(),
        }
    }
}

/// The `[data]` table: where pairs come from.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct DataConfig {
    /// Training DEMs: file paths, or `synth:SEED` for synthesized Mars-like terrain, `synthvar:SEED` / `synthmix:SEED` / `synthpatch:SEED` for varied styles ([`load_dem`]).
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
    /// Parses and checks a training TOML: [`TrainConfig::parse`], then
    /// [`Valid::new`].
    pub fn from_toml(text: &str, base: Option<&Path>) -> Result<Valid<Self>> {
        Valid::new(Self::parse(text, base)?)
    }

    /// Parses a training TOML without checking it (to apply overrides,
    /// then check once); relative DEM and `train.start` paths are taken
    /// relative to `base` (the config file's directory). The start options
    /// of earlier releases are read too ([`migrate_legacy_start`]).
    pub fn parse(text: &str, base: Option<&Path>) -> Result<Self> {
        let mut table: toml::Table = text
            .parse()
            .map_err(|e: toml::de::Error| Error::Config(e.message().to_string()))?;
        migrate_legacy_start(&mut table)?;
        let mut cfg: TrainConfig = table
            .try_into()
            .map_err(|e: toml::de::Error| Error::Config(e.message().to_string()))?;
        if let Some(base) = base {
            cfg.data.resolve_paths(base);
            cfg.train
                .calibration_dems
                .iter_mut()
                .for_each(|p| resolve_path(base, p));
            if let Some(p) = cfg.train.start.path_mut() {
                resolve_path(base, p);
            }
        }
        Ok(cfg)
    }

    /// How the trainer draws its pairs: `None` for independent pairs, else
    /// groups of `train.group_size` around one anchor each.
    pub fn grouping(&self) -> Option<Grouping> {
        (self.train.group_size > 1).then(|| Grouping {
            size: self.train.group_size,
            radius_m: self.train.group_radius_m.unwrap_or(self.sim.shift_std_m),
        })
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

impl Validate for TrainConfig {
    type Error = Error;

    fn validate(&self) -> Result<()> {
        let bad = |m: &str| Err(Error::Config(m.to_string()));
        self.model.validate()?;
        self.sim.validate()?;
        self.train.start.validate()?;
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
        if t.group_size == 0 || !t.batch_size.is_multiple_of(t.group_size) {
            return Err(Error::Config(format!(
                "train.group_size = {} must be at least 1 and divide train.batch_size = {}",
                t.group_size, t.batch_size
            )));
        }
        if t.group_radius_m
            .is_some_and(|r| !(r.is_finite() && r >= 0.0))
        {
            return bad("train.group_radius_m must be 0 or more");
        }
        if !(t.learning_rate > 0.0 && t.learning_rate.is_finite()) {
            return bad("train.learning_rate must be positive");
        }
        t.lr_schedule.check(t.learning_rate)?;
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
        if t.calibration_fixes > 0 {
            if t.calibration_window_cells < l.cells || t.calibration_tile_cells < 16 {
                return bad(
                    "train.calibration_window_cells must hold the local map and calibration_tile_cells be at least 16",
                );
            }
            if let Some(d) = t
                .calibration_dems
                .iter()
                .find(|d| self.data.train.contains(d))
            {
                return Err(Error::Config(format!(
                    "train.calibration_dems: {d} is a training DEM; calibrate on terrain the model never saw"
                )));
            }
        }
        Ok(())
    }
}

/// Takes a relative file path in a training config relative to `base`
/// (the config file's directory); synthesized names and absolute
/// paths are left as they are.
pub(crate) fn resolve_path(base: &Path, p: &mut String) {
    if !is_synthesized(p) && Path::new(p.as_str()).is_relative() {
        *p = base.join(&*p).to_string_lossy().into_owned();
    }
}

/// True for a DEM name [`load_dem`] synthesizes ([`TerrainStyle::parse_name`]).
fn is_synthesized(name: &str) -> bool {
    TerrainStyle::parse_name(name).is_some()
}

impl DataConfig {
    /// Takes the training and validation DEM paths relative to `base`
    /// ([`resolve_path`]).
    pub(crate) fn resolve_paths(&mut self, base: &Path) {
        self.train.iter_mut().for_each(|p| resolve_path(base, p));
        resolve_path(base, &mut self.validation);
    }
}

/// Reads a DEM by name: a file, `synth:SEED` (the default Mars-like style),
/// `synthvar:SEED` (a style drawn from the seed, [`marsloc_core::sim::terrain::TerrainConfig::varied`])
/// `synthmix:SEED` (that widened towards eroded, stepped Earth DEMs,
/// [`marsloc_core::sim::terrain::TerrainConfig::mixed`]) or `synthpatch:SEED`
/// (that with sand patches, [`marsloc_core::sim::terrain::TerrainConfig::patchy`]),
/// synthesized at the configured size.
pub fn load_dem(name: &str, data: &DataConfig) -> Result<Raster> {
    if let Some(named) = TerrainStyle::parse_name(name) {
        let (style, seed) = named.map_err(|e| Error::Config(e.to_string()))?;
        let (cells, res) = (data.synth_cells, data.synth_resolution_m);
        return Ok(synthesize(&style.config(cells, cells, res, seed))?);
    }
    Ok(read_dem(Path::new(name), &ReadOptions::default())?.raster)
}

pub(crate) fn make_optimizer(t: &TrainSettings) -> ModuleOptimizer {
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

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn relative_paths_follow_the_config_file_and_synthesized_names_stay() {
        let text = r#"
            [train]
            start = { model = "stage1" }
            [data]
            train = ["synthvar:1", "synth:2", "synthmix:4", "dems/a.tif", "/abs/b.tif"]
            validation = "synthvar:3"
        "#;
        let cfg = TrainConfig::parse(text, Some(Path::new("/cfg"))).unwrap();
        assert_eq!(
            cfg.data.train,
            [
                "synthvar:1",
                "synth:2",
                "synthmix:4",
                "/cfg/dems/a.tif",
                "/abs/b.tif"
            ]
        );
        assert_eq!(cfg.data.validation, "synthvar:3");
        assert_eq!(cfg.train.start, Start::Model("/cfg/stage1".into()));
    }

    #[test]
    fn each_synthesized_style_loads_and_a_bad_seed_is_named() {
        let data = DataConfig {
            synth_cells: 64,
            ..DataConfig::default()
        };
        let mix = load_dem("synthmix:5", &data).unwrap();
        assert_eq!((mix.width(), mix.height()), (64, 64));
        assert_eq!(
            mix.data(),
            synthesize(&marsloc_core::sim::terrain::TerrainConfig::mixed(
                64, 64, 1.0, 5
            ))
            .unwrap()
            .data()
        );
        assert_ne!(mix.data(), load_dem("synthvar:5", &data).unwrap().data());
        assert_ne!(mix.data(), load_dem("synth:5", &data).unwrap().data());
        let e = load_dem("synthmix:five", &data).unwrap_err().to_string();
        assert!(
            e.contains("\"synthmix:five\": synthmix: needs an integer seed"),
            "{e}"
        );
    }
}
