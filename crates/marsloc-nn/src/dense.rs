//! The learned dense matcher in burn: the fully convolutional branches of
//! [`marsloc_core::engine::dense`] and their training on whole score maps.
//!
//! A training example is a simulated local map and an orbital window that
//! holds it anywhere within `radius_cells` of the window's centre. Both go
//! through their branch; the local descriptor map is correlated over every
//! placement of the window, and the loss is the softmax cross-entropy of
//! the score map (times a learned temperature) against a Gaussian around
//! the true, sub-cell offset, so every candidate of the window is
//! supervised at once.
//!
//! The correlation and its gradients run on the host, by FFT from one set
//! of spectra per pair ([`CcorrPlan::channel_spectra`], which tests hold to
//! the direct sums of [`marsloc_core::matching::correlate`]), and reach the
//! model through the chain rule: with `g_l` and `g_g` the loss's gradients with
//! respect to the local and global descriptor maps, the scalar
//! `sum(local * g_l) + sum(global * g_g)` has exactly the gradients of the
//! loss with respect to every weight, and burn's autodiff backpropagates it
//! through the convolutions. So the model stays one burn model on every
//! backend, and no large-kernel convolution is asked of burn-flex. On the
//! CPU backend the branches' 3 x 3 layers run on [`crate::ops::conv3x3`].
//!
//! A run directory holds `train.toml`, `metrics.csv`, `loss.png`,
//! `error.png`, `checkpoint.json` with `checkpoints/` (resume with
//! `--resume`), `best/` and, at the end, `model/` with its acceptance
//! threshold calibrated on validation fixes ([`calibrate`]).

use crate::error::{Error, Result};
use crate::train::{
    CheckpointState, DataConfig, LrSchedule, OptimizerKind, Shaping, Start, TrainOptions,
    epoch_bar, load_checkpoint_state, load_dem, make_optimizer_of, resolve_path,
    save_checkpoint_state,
};
use burn::module::{Module, Param};
use burn::nn::conv::{Conv2d, Conv2dConfig};
use burn::nn::{Initializer, PaddingConfig2d};
use burn::optim::GradientsParams;
use burn::store::{ModuleSnapshot, SafetensorsStore};
use burn::tensor::activation::relu;
use burn::tensor::{Device, Tensor, TensorData};
use indicatif::{ProgressBar, ProgressStyle};
use marsloc_core::Raster;
use marsloc_core::calibration::{Seen, calibration_cases, case_seed, localize_cases, worst_wrong};
use marsloc_core::config::{Valid, Validate};
use marsloc_core::engine::dense::{
    DenseCalibration, DenseConfig, DenseModel, DenseModelFile, INPUT_CHANNELS, centre_descriptors,
    dense_input,
};
use marsloc_core::io::write_atomic;
use marsloc_core::localize::Acceptance;
use marsloc_core::matching::correlate::MapShape;
use marsloc_core::matching::dense::{DenseMatcher, confidence};
use marsloc_core::matching::ncc::CcorrPlan;
use marsloc_core::model::{CONFIG_FILE, DENSE_KIND, MODEL_FORMAT, WEIGHTS_FILE};
use marsloc_core::plot::{self, ChartStyle, Series};
use marsloc_core::sim::pairs::{Pair, PairGenerator, PairMix, PairSource, ShiftMode, SimConfig};
use rayon::prelude::*;
use serde::{Deserialize, Serialize};
use std::io::IsTerminal;
use std::path::Path;
use std::sync::atomic::Ordering;
use std::time::Instant;

/// One branch: 3 x 3 convolutions, ReLU between them.
#[derive(Module, Debug)]
pub struct DenseBranchNet {
    /// The convolutions, in order.
    pub layers: Vec<Conv2d>,
}

impl DenseBranchNet {
    /// A freshly initialised branch (He-uniform weights, zero bias).
    pub fn new(config: &DenseConfig, device: &Device) -> Self {
        let layers = config
            .layers()
            .into_iter()
            .map(|(cin, cout)| {
                Conv2dConfig::new([cin, cout], [3, 3])
                    .with_padding(PaddingConfig2d::Explicit(1, 1, 1, 1))
                    .with_initializer(Initializer::KaimingUniform {
                        gain: 1.0 / 3f64.sqrt(),
                        fan_out_only: false,
                    })
                    .init(device)
            })
            .collect();
        Self { layers }
    }

    /// Unit-length descriptors `[b, d, h, w]` of inputs `[b, 3, h, w]`
    /// ([`dense_input`]), zero where the mask channel is 0.
    pub fn forward(&self, x: Tensor<4>) -> Tensor<4> {
        let [b, _, h, w] = x.dims();
        let mask = x.clone().slice([0..b, 2..3, 0..h, 0..w]);
        let last = self.layers.len() - 1;
        let mut y = x;
        for (k, conv) in self.layers.iter().enumerate() {
            y = convolve(conv, y);
            if k < last {
                y = relu(y);
            }
        }
        let norm = (y.clone() * y.clone()).sum_dim(1).add_scalar(1e-12).sqrt();
        y / norm * mask
    }
}

/// One layer of a branch: on the CPU backend the crate's own 3 x 3
/// convolution (the same function with far fewer copies,
/// [`crate::ops::conv3x3`]), elsewhere burn's.
fn convolve(conv: &Conv2d, x: Tensor<4>) -> Tensor<4> {
    #[cfg(feature = "flex")]
    if let Some(bias) = &conv.bias
        && conv.kernel_size == [3, 3]
        && conv.stride == [1, 1]
        && conv.dilation == [1, 1]
        && conv.groups == 1
        && crate::ops::runs_here(&x.device())
    {
        let c = bias.dims()[0];
        return crate::ops::conv3x3(x, conv.weight.val(), 1) + bias.val().reshape([1, c, 1, 1]);
    }
    conv.forward(x)
}

/// The dense matcher's network: a local and (unless shared) a global
/// branch, and the softmax temperature of the score map.
#[derive(Module, Debug)]
pub struct DenseNet {
    /// The local map's branch.
    pub local: DenseBranchNet,
    /// The orbital map's branch (absent with shared weights).
    pub global: Option<DenseBranchNet>,
    /// Natural log of the temperature.
    pub log_temperature: Param<Tensor<1>>,
}

impl DenseNet {
    /// A fresh network.
    pub fn new(config: &DenseConfig, device: &Device) -> Self {
        Self {
            local: DenseBranchNet::new(config, device),
            global: (!config.shared).then(|| DenseBranchNet::new(config, device)),
            log_temperature: Param::from_tensor(Tensor::from_data(
                TensorData::new(vec![20f32.ln()], [1]),
                device,
            )),
        }
    }

    /// The orbital branch.
    pub fn global_branch(&self) -> &DenseBranchNet {
        self.global.as_ref().unwrap_or(&self.local)
    }

    /// The temperature's current value.
    pub fn temperature(&self) -> f32 {
        self.log_temperature
            .val()
            .into_data()
            .try_to_vec::<f32>()
            .map(|v| v[0].exp())
            .unwrap_or(f32::NAN)
    }
}

/// The `[train]` table of a dense training config.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct DenseTrainSettings {
    /// `adam` or `sgd`.
    pub optimizer: OptimizerKind,
    /// Learning rate.
    pub learning_rate: f64,
    /// How the rate moves over the steps: warm-up and cosine decay
    /// (`lr_schedule = { warmup_steps = 200, cosine_epochs = 40, final_rate
    /// = 1e-6 }`); by default constant.
    pub lr_schedule: LrSchedule,
    /// Pairs per step.
    pub batch_size: usize,
    /// Most epochs.
    pub epochs: usize,
    /// Steps per epoch.
    pub steps_per_epoch: usize,
    /// Validation pairs, made once from the validation DEM.
    pub validation_pairs: usize,
    /// The true offset lies anywhere within this many cells of the
    /// window's centre, on each axis; the score map is `2r + 1` square.
    pub radius_cells: usize,
    /// The window radius of each training step in turn: step `k` uses
    /// entry `k mod n` (empty: `radius_cells` for every step). Mixing
    /// narrow and wide windows keeps the fine peak's supervision while the
    /// wide ones teach the far placements a fix also searches; validation
    /// uses `radius_cells`.
    pub radius_cycle_cells: Vec<usize>,
    /// Standard deviation of the Gaussian target around the true offset, cells.
    pub sigma_cells: f64,
    /// Each pair's elevations are scaled by a factor drawn log-uniformly
    /// from `1 / relief_augment .. relief_augment` (1: off), so the network
    /// sees gentler and steeper versions of every terrain.
    pub relief_augment: f64,
    /// Each pair gets a plane of slope drawn uniformly from `0 ..
    /// tilt_augment` (m/m) in a direction drawn uniformly, added to its
    /// local map and its window alike (0: off). Synthesized tiles are
    /// nearly level at a map's scale while real ones lean (gale's 80 m
    /// patches: median 0.10, St Helens' 0.24); a lean adds a constant to
    /// every slope the branches see, which moves the point where the two
    /// (separate) branches agree, and so the fix
    /// (`experiments/dense_lean/README.md`).
    pub tilt_augment: f64,
    /// Training DEM `k` simulates its local maps with noise
    /// `noise_levels_m[k % n]` (empty: `sim.noise_m` for all), so one run
    /// sees clean and rough sensors.
    pub noise_levels_m: Vec<f64>,
    /// Likewise the mast height, `mast_heights_m[k % n]` (empty: `sim.mast_height_m`).
    pub mast_heights_m: Vec<f64>,
    /// Epochs without improvement of the validation error before stopping; 0: never.
    pub patience: usize,
    /// `flex` (CPU), `cuda` or `wgpu`.
    pub device: String,
    /// How the weights start (ignored on resume): fresh, or every tensor
    /// of a trained dense model with the same `[dense]` table
    /// (`start = { model = "DIR" }`), to train in stages or fine-tune.
    pub start: Start,
    /// Validation fixes (localize at the evaluation's sizes) the acceptance
    /// threshold is calibrated on; 0 skips calibration.
    pub calibration_fixes: usize,
    /// DEMs the calibration fixes are spread over (empty: the validation
    /// DEM alone); never training DEMs. Several styles of terrain give the
    /// threshold wrong fixes to stay above.
    pub calibration_dems: Vec<String>,
    /// Local map side for calibration fixes, cells.
    pub calibration_local_cells: usize,
    /// Search window for calibration fixes, cells.
    pub calibration_window_cells: usize,
    /// A fix more than this many cells off is wrong; the threshold is set
    /// so that no wrong calibration fix is accepted.
    pub calibration_wrong_cells: f64,
    /// The confidence's rival is the best candidate farther than this from
    /// the peak, cells (stored in `model.toml` with the threshold). The
    /// default is the acceptance rules' peak radius, so that a broad peak
    /// on smooth terrain is not its own rival, as for every other matcher.
    pub confidence_radius_cells: f64,
}

impl Default for DenseTrainSettings {
    fn default() -> Self {
        Self {
            optimizer: OptimizerKind::Adam,
            learning_rate: 1e-3,
            lr_schedule: LrSchedule::default(),
            batch_size: 16,
            epochs: 40,
            steps_per_epoch: 50,
            validation_pairs: 200,
            radius_cells: 16,
            radius_cycle_cells: Vec::new(),
            sigma_cells: 0.8,
            relief_augment: 3.0,
            tilt_augment: 0.0,
            noise_levels_m: Vec::new(),
            mast_heights_m: Vec::new(),
            patience: 0,
            device: "flex".into(),
            start: Start::default(),
            calibration_fixes: 200,
            calibration_dems: Vec::new(),
            calibration_local_cells: 80,
            calibration_window_cells: 100,
            calibration_wrong_cells: 5.0,
            confidence_radius_cells: Acceptance::default().peak_radius_cells,
        }
    }
}

/// A whole dense training config (`marsloc train --config` with a `[dense]` table).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct DenseTrainConfig {
    /// Always `dense`: tells this config from the thesis network's.
    pub kind: String,
    /// Seed of weights and data.
    pub seed: u64,
    /// The branches.
    pub dense: DenseConfig,
    /// How local maps are simulated (`map_length_m` is the local map's
    /// side; the window follows from `train.radius_cells`).
    pub sim: SimConfig,
    /// Optimisation, stopping and calibration.
    pub train: DenseTrainSettings,
    /// Training and validation DEMs (`synthvar:SEED`, `synthmix:SEED` for terrain of varied style).
    pub data: DataConfig,
}

impl Default for DenseTrainConfig {
    fn default() -> Self {
        Self {
            kind: DENSE_KIND.into(),
            seed: 1,
            dense: DenseConfig::default(),
            sim: SimConfig {
                map_length_m: 48.0,
                ..SimConfig::default()
            },
            train: DenseTrainSettings::default(),
            data: DataConfig::default(),
        }
    }
}

impl DenseTrainConfig {
    /// True when a training TOML is a dense one (`kind = "dense"` or a `[dense]` table).
    pub fn is_dense(text: &str) -> bool {
        text.parse::<toml::Table>().is_ok_and(|t| {
            t.get("kind").and_then(|k| k.as_str()) == Some(DENSE_KIND) || t.contains_key("dense")
        })
    }

    /// Parses and checks: [`DenseTrainConfig::parse`], then [`Valid::new`].
    pub fn from_toml(text: &str, base: Option<&Path>) -> Result<Valid<Self>> {
        Valid::new(Self::parse(text, base)?)
    }

    /// Parses without checking (to apply overrides, then check once);
    /// relative DEM paths are taken relative to `base`.
    pub fn parse(text: &str, base: Option<&Path>) -> Result<Self> {
        let mut cfg: DenseTrainConfig =
            toml::from_str(text).map_err(|e| Error::Config(e.message().to_string()))?;
        if let Some(base) = base {
            cfg.data.resolve_paths(base);
            if let Some(p) = cfg.train.start.path_mut() {
                resolve_path(base, p);
            }
            for p in &mut cfg.train.calibration_dems {
                resolve_path(base, p);
            }
        }
        Ok(cfg)
    }

    /// The cell size of the descriptor maps, metres: the orbital patch's
    /// (`sim.global_resolution_m`, default `sim.resolution_m`). A local map
    /// simulated at another cell size (a rover map finer than the orbital
    /// one) is resampled to it before the local branch, as
    /// [`marsloc_core::localize::localize`] does at a fix, since the
    /// descriptor maps are correlated cell with cell.
    pub fn grid_m(&self) -> f64 {
        self.sim
            .global_resolution_m
            .unwrap_or(self.sim.resolution_m)
    }

    /// Cells per side of the local map on the descriptor grid.
    pub fn local_cells(&self) -> usize {
        (self.sim.map_length_m / self.grid_m()).round().max(1.0) as usize
    }

    /// Cells per side of the orbital input of a training window of
    /// `radius` cells: `local + 2 radius + 2 margin`.
    pub fn window_cells(&self, radius: usize) -> usize {
        self.local_cells() + 2 * radius + 2 * self.dense.margin()
    }

    /// The window radius of each training step in turn
    /// (`train.radius_cycle_cells`, or `train.radius_cells` alone).
    pub fn radius_cycle(&self) -> Vec<usize> {
        if self.train.radius_cycle_cells.is_empty() {
            vec![self.train.radius_cells]
        } else {
            self.train.radius_cycle_cells.clone()
        }
    }

    /// The pair simulation of the validation window (`train.radius_cells`).
    pub fn pair_sim(&self) -> SimConfig {
        self.pair_sim_at(self.train.radius_cells)
    }

    /// The pair simulation of a window of `radius` cells: the local map as
    /// `[sim]` says, the window [`Self::window_cells`] square, the offset
    /// uniform.
    pub fn pair_sim_at(&self, radius: usize) -> SimConfig {
        let grid = self.grid_m();
        SimConfig {
            global_map_length_m: Some(self.window_cells(radius) as f64 * grid),
            global_resolution_m: self.sim.global_resolution_m,
            // Aligned-uniform shifts: whole cells for the window, any offset for the truth.
            shift_mode: ShiftMode::Uniform,
            shift_std_m: (radius as f64 - 0.5) * grid,
            ..self.sim.clone()
        }
    }
}

impl Validate for DenseTrainConfig {
    type Error = Error;

    fn validate(&self) -> Result<()> {
        let bad = |m: &str| Err(Error::Config(m.to_string()));
        if self.kind != DENSE_KIND {
            return bad("kind must be \"dense\" in a dense training config");
        }
        self.dense.validate()?;
        self.sim.validate()?;
        let t = &self.train;
        if t.batch_size == 0 || t.epochs == 0 || t.steps_per_epoch == 0 || t.validation_pairs == 0 {
            return bad(
                "train.batch_size, epochs, steps_per_epoch and validation_pairs must be at least 1",
            );
        }
        if !(t.learning_rate > 0.0 && t.learning_rate.is_finite()) {
            return bad("train.learning_rate must be positive");
        }
        t.lr_schedule.check(t.learning_rate)?;
        t.start.validate()?;
        match &t.start {
            Start::Backbone(_) => {
                return bad(
                    "train.start: a dense run starts fresh or from a dense model ({ model = \"DIR\" }); backbone is for the thesis network",
                );
            }
            Start::Fresh(shaping) if *shaping != Shaping::default() => {
                return bad(
                    "train.start: identity_residuals, blur_depthwise and mirror_global shape the thesis network; a dense run starts fresh or from { model = \"DIR\" }",
                );
            }
            _ => {}
        }
        if t.radius_cells == 0 || t.radius_cells > 64 {
            return bad("train.radius_cells must be within 1..64");
        }
        if t.radius_cycle_cells.iter().any(|&r| r == 0 || r > 64) {
            return bad("train.radius_cycle_cells must hold radii within 1..64");
        }
        if !(t.confidence_radius_cells >= 1.0 && t.confidence_radius_cells <= 32.0) {
            return bad("train.confidence_radius_cells must be within 1..32");
        }
        if !(t.sigma_cells > 0.0 && t.sigma_cells.is_finite()) {
            return bad("train.sigma_cells must be positive");
        }
        if !(t.relief_augment >= 1.0 && t.relief_augment.is_finite()) {
            return bad("train.relief_augment must be at least 1");
        }
        if !(0.0..=2.0).contains(&t.tilt_augment) {
            return bad("train.tilt_augment must be a slope within 0..2 (m/m)");
        }
        if t.calibration_fixes > 0
            && (t.calibration_local_cells < 8 || t.calibration_window_cells < 3)
        {
            return bad(
                "train.calibration_local_cells must be at least 8 and calibration_window_cells at least 3",
            );
        }
        let cells = self.sim.map_length_m / self.grid_m();
        if (cells - cells.round()).abs() > 1e-6 {
            return bad(
                "sim.map_length_m must be a whole number of orbital cells (sim.global_resolution_m)",
            );
        }
        if t.noise_levels_m
            .iter()
            .chain(&t.mast_heights_m)
            .any(|v| !(v.is_finite() && *v >= 0.0))
        {
            return bad("train.noise_levels_m and mast_heights_m must not be negative");
        }
        if self.data.train.is_empty() {
            return bad("data.train must name at least one DEM");
        }
        if self.data.train.contains(&self.data.validation) {
            return bad("data.validation must not be one of the training DEMs");
        }
        if t.calibration_dems
            .iter()
            .any(|d| self.data.train.contains(d))
        {
            return bad("train.calibration_dems must not hold training DEMs");
        }
        Ok(())
    }
}

/// One batch ready for the network: inputs, true offsets, observed counts.
struct Batch {
    local: Vec<f32>,
    global: Vec<f32>,
    /// True placement (u, v) in the score map, cells (sub-cell).
    truth: Vec<(f64, f64)>,
    observed: Vec<usize>,
    b: usize,
    /// The window radius, cells.
    radius: usize,
}

/// One pair's local and global inputs, true placement and observed cells.
type PreparedPair = (Vec<f32>, Vec<f32>, (f64, f64), usize);

fn prepare(pairs: &[Pair], cfg: &DenseTrainConfig, radius: usize, seed: u64) -> Batch {
    use rand::{RngExt, SeedableRng};
    let res = cfg.grid_m();
    let l = cfg.local_cells();
    let g = cfg.window_cells(radius);
    let r = radius as f64;
    let sim_l = cfg.sim.local_size();
    let s = cfg.dense.slope_scale;
    let aug = cfg.train.relief_augment.ln();
    let tilt = cfg.train.tilt_augment;
    let parts: Vec<PreparedPair> = pairs
        .par_iter()
        .enumerate()
        .map(|(k, p)| {
            let mut rng =
                rand_chacha::ChaCha8Rng::seed_from_u64(seed ^ (k as u64).wrapping_mul(0x9e37));
            let f = if aug > 0.0 {
                rng.random_range(-aug..aug).exp() as f32
            } else {
                1.0
            };
            // Drawn after the relief factor, so configs without a tilt
            // keep their pairs.
            let (tx, ty) = if tilt > 0.0 {
                let (m, a) = (
                    rng.random_range(0.0..tilt),
                    rng.random_range(0.0..std::f64::consts::TAU),
                );
                ((m * a.cos() * res) as f32, (m * a.sin() * res) as f32)
            } else {
                (0.0, 0.0)
            };
            // The plane in a map's own cells: the same slope in both, and a
            // constant between them, which the slope inputs do not see.
            let lean = |map: &[f32], n: usize| -> Vec<f32> {
                map.iter()
                    .enumerate()
                    .map(|(k, v)| v * f + tx * (k % n) as f32 + ty * (k / n) as f32)
                    .collect()
            };
            let lm = lean(&on_grid(&p.local, sim_l.cells, sim_l.resolution_m, res), l);
            let gm = lean(&p.global, g);
            let li = dense_input(&lm, l, l, res, s);
            let gi = dense_input(&gm, g, g, res, s);
            let observed = li[2 * l * l..].iter().filter(|&&m| m > 0.0).count().max(1);
            (li, gi, (r - p.dx / res, r + p.dy / res), observed)
        })
        .collect();
    let mut batch = Batch {
        local: Vec::with_capacity(pairs.len() * INPUT_CHANNELS * l * l),
        global: Vec::with_capacity(pairs.len() * INPUT_CHANNELS * g * g),
        truth: Vec::new(),
        observed: Vec::new(),
        b: pairs.len(),
        radius,
    };
    for (li, gi, t, o) in parts {
        batch.local.extend(li);
        batch.global.extend(gi);
        batch.truth.push(t);
        batch.observed.push(o);
    }
    batch
}

/// A simulated local map (`n` x `n` cells of `from_m`) on the descriptor
/// grid of `to_m` cells: itself, or resampled as a fix resamples it
/// ([`marsloc_core::localize::local_for`]).
fn on_grid(local: &[f32], n: usize, from_m: f64, to_m: f64) -> std::borrow::Cow<'_, [f32]> {
    if (from_m - to_m).abs() <= 1e-6 * to_m {
        return std::borrow::Cow::Borrowed(local);
    }
    let gt = marsloc_core::raster::GeoTransform::with_resolution(from_m)
        .expect("a validated resolution");
    let raster = marsloc_core::Raster::new(n, n, local.to_vec(), gt).expect("n x n cells");
    let resampled = marsloc_core::resample::resample_area(&raster, to_m)
        .expect("a validated resolution and a small map");
    std::borrow::Cow::Owned(resampled.into_data())
}

/// What one pass gives per pair: the score map's loss, the error of its peak
/// (between cells, as a fix) and peak mass.
struct PairResult {
    loss: f64,
    error_cells: f64,
    peak_mass: f64,
    grad_local: Vec<f32>,
    grad_global: Vec<f32>,
    grad_log_t: f64,
}

/// Scores, loss and gradients of one pair on the host.
#[allow(clippy::too_many_arguments)]
fn score_pair(
    plan: &CcorrPlan,
    ld: &[f32],
    gd: &[f32],
    t: MapShape,
    g: MapShape,
    truth: (f64, f64),
    observed: usize,
    temperature: f64,
    sigma: f64,
    grads: bool,
    centre_mask: Option<&[f32]>,
) -> Result<PairResult> {
    // The template the matcher correlates: the local descriptors, less
    // their mean over the observed cells where the model centres them.
    let centred = centre_mask.map(|mask| {
        let mut c = ld.to_vec();
        centre_descriptors(&mut c, mask);
        c
    });
    let ld = centred.as_deref().unwrap_or(ld);
    let spectra = plan.channel_spectra(gd, ld, t)?;
    let raw = spectra.scores();
    let side = g.width - t.width + 1;
    let inv = 1.0 / observed as f64;
    let s: Vec<f64> = raw.iter().map(|&v| f64::from(v) * inv).collect();
    let max = s.iter().copied().fold(f64::NEG_INFINITY, f64::max);
    let e: Vec<f64> = s.iter().map(|&v| ((v - max) * temperature).exp()).collect();
    let z: f64 = e.iter().sum();
    let p: Vec<f64> = e.iter().map(|v| v / z).collect();
    let mut q: Vec<f64> = (0..s.len())
        .map(|k| {
            let (u, v) = ((k % side) as f64, (k / side) as f64);
            (-((u - truth.0).powi(2) + (v - truth.1).powi(2)) / (2.0 * sigma * sigma)).exp()
        })
        .collect();
    let qs: f64 = q.iter().sum::<f64>().max(1e-300);
    q.iter_mut().for_each(|v| *v /= qs);
    let loss = -q
        .iter()
        .zip(&p)
        .map(|(a, b)| a * b.max(1e-30).ln())
        .sum::<f64>();
    let best = (0..s.len())
        .max_by(|&a, &b| s[a].total_cmp(&s[b]))
        .unwrap_or(0);
    let (bi, bj) = (best % side, best / side);
    let (bu, bv) = (bi as f64, bj as f64);
    // The error of the fix the matcher would report: between cells.
    let (du, dv) = marsloc_core::matching::peak_offset(side, side, bi, bj, |i, j| s[j * side + i]);
    let peak_mass = (0..s.len())
        .filter(|&k| ((k % side) as f64 - bu).hypot((k / side) as f64 - bv) <= 2.0)
        .map(|k| p[k])
        .sum();
    let mut out = PairResult {
        loss,
        error_cells: (bu + du - truth.0).hypot(bv + dv - truth.1),
        peak_mass,
        grad_local: Vec::new(),
        grad_global: Vec::new(),
        grad_log_t: 0.0,
    };
    if grads {
        // d loss / d s = T (p - q); s = raw / observed; d / d log T = T sum s (p - q).
        let d_raw: Vec<f32> = p
            .iter()
            .zip(&q)
            .map(|(a, b)| (temperature * (a - b) * inv) as f32)
            .collect();
        out.grad_log_t = temperature
            * s.iter()
                .zip(p.iter().zip(&q))
                .map(|(sv, (a, b))| sv * (a - b))
                .sum::<f64>();
        let (grad_local, grad_global) = spectra.gradients(&d_raw)?;
        out.grad_local = grad_local;
        // Centring is self-adjoint: the same projection carries the
        // gradient of the centred map back to the raw one.
        if let Some(mask) = centre_mask {
            centre_descriptors(&mut out.grad_local, mask);
        }
        out.grad_global = grad_global;
    }
    Ok(out)
}

/// One forward pass of a batch; with `ad` set, the surrogate whose gradients
/// are the loss's (see the module doc). Returns per-pair results.
fn pass(
    net: &DenseNet,
    batch: &Batch,
    cfg: &DenseTrainConfig,
    device: &Device,
    train: bool,
) -> Result<(Vec<PairResult>, Option<Tensor<1>>)> {
    let l = cfg.local_cells();
    let m = cfg.dense.margin();
    let g = cfg.window_cells(batch.radius);
    let gc = g - 2 * m;
    let d = cfg.dense.descriptor;
    let b = batch.b;
    let li = Tensor::from_data(
        TensorData::new(batch.local.clone(), [b, INPUT_CHANNELS, l, l]),
        device,
    );
    let gi = Tensor::from_data(
        TensorData::new(batch.global.clone(), [b, INPUT_CHANNELS, g, g]),
        device,
    );
    let ld = net.local.forward(li);
    let gd = net
        .global_branch()
        .forward(gi)
        .slice([0..b, 0..d, m..g - m, m..g - m]);
    let read = |t: &Tensor<4>| {
        t.clone()
            .into_data()
            .try_to_vec::<f32>()
            .map_err(|e| Error::Training(format!("cannot read the descriptors: {e:?}")))
    };
    let (lv, gv) = (read(&ld)?, read(&gd)?);
    let temperature = f64::from(net.temperature());
    let ts = MapShape {
        channels: d,
        height: l,
        width: l,
    };
    let gs = MapShape {
        channels: d,
        height: gc,
        width: gc,
    };
    let sigma = cfg.train.sigma_cells;
    let plan = CcorrPlan::new(gc, gc);
    let results: Vec<PairResult> = (0..b)
        .into_par_iter()
        .map(|k| {
            score_pair(
                &plan,
                &lv[k * ts.len()..(k + 1) * ts.len()],
                &gv[k * gs.len()..(k + 1) * gs.len()],
                ts,
                gs,
                batch.truth[k],
                batch.observed[k],
                temperature,
                sigma,
                train,
                cfg.dense.centre_local.then(|| {
                    let at = k * INPUT_CHANNELS * l * l;
                    &batch.local[at + 2 * l * l..at + INPUT_CHANNELS * l * l]
                }),
            )
        })
        .collect::<Result<_>>()?;
    if !train {
        return Ok((results, None));
    }
    let scale = 1.0 / b as f32;
    let gl: Vec<f32> = results
        .iter()
        .flat_map(|r| r.grad_local.iter().map(|v| v * scale))
        .collect();
    let gg: Vec<f32> = results
        .iter()
        .flat_map(|r| r.grad_global.iter().map(|v| v * scale))
        .collect();
    let gt = results.iter().map(|r| r.grad_log_t).sum::<f64>() / b as f64;
    let gl = Tensor::from_data(TensorData::new(gl, [b, d, l, l]), device);
    let gg = Tensor::from_data(TensorData::new(gg, [b, d, gc, gc]), device);
    let surrogate =
        (ld * gl).sum() + (gd * gg).sum() + net.log_temperature.val().mul_scalar(gt as f32);
    Ok((results, Some(surrogate)))
}

/// One finished epoch of dense training.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct DenseEpoch {
    /// 1-based epoch.
    pub epoch: usize,
    /// Mean training cross-entropy.
    pub train_loss: f64,
    /// Validation cross-entropy.
    pub val_loss: f64,
    /// Median validation error of the score map's peak (between cells, as a
    /// fix), cells.
    pub val_median_cells: f64,
    /// Fraction of validation pairs whose peak is within 2 cells.
    pub val_within_2: f64,
    /// Mean validation peak mass (softmax mass within 2 cells of the argmax).
    pub val_peak_mass: f64,
    /// The temperature at the end of the epoch.
    pub temperature: f64,
    /// Training pairs per second.
    pub pairs_per_s: f64,
    /// Wall time, seconds.
    pub seconds: f64,
}

/// `checkpoint.json` of a dense run.
#[derive(Debug, Clone, Serialize, Deserialize)]
struct DenseState {
    epoch: usize,
    best_val: f64,
    best_epoch: usize,
    wait: usize,
    dir: String,
    history: Vec<DenseEpoch>,
    finished: bool,
    #[serde(default)]
    train_seconds: f64,
}

impl CheckpointState for DenseState {
    fn dir_mut(&mut self) -> &mut String {
        &mut self.dir
    }
    fn name(&self) -> String {
        format!("epoch-{:04}", self.epoch)
    }
}

fn median(v: &mut [f64]) -> f64 {
    if v.is_empty() {
        return f64::NAN;
    }
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}

/// Trains a dense matcher into the run directory `out`; `--resume`
/// continues from its checkpoint.
pub fn train_dense(
    config: &Valid<DenseTrainConfig>,
    out: &Path,
    opts: &TrainOptions,
) -> Result<DenseOutcome> {
    let cfg_path = out.join("train.toml");
    let cfg = crate::train::run_config(config, out, opts.resume, |text| {
        DenseTrainConfig::from_toml(text, None)
    })?;
    let t = &cfg.train;
    let device = crate::device::select(&t.device)?;
    let ad = device.clone().autodiff();
    ad.seed(cfg.seed);
    // Check and load everything before creating anything.
    let sim = cfg.pair_sim();
    let cycle = cfg.radius_cycle();
    let mut train_dems = Vec::new();
    for name in &cfg.data.train {
        train_dems.push(load_dem(name, &cfg.data)?);
    }
    // One pair source per window radius of the cycle, over the same DEMs.
    let mut sources = Vec::new();
    for &radius in &cycle {
        let sim_r = cfg.pair_sim_at(radius);
        let mut generators = Vec::new();
        for (k, (name, dem)) in cfg.data.train.iter().zip(&train_dems).enumerate() {
            let mut sim_k = sim_r.clone();
            if !t.noise_levels_m.is_empty() {
                sim_k.noise_m = t.noise_levels_m[k % t.noise_levels_m.len()];
            }
            if !t.mast_heights_m.is_empty() {
                sim_k.mast_height_m = t.mast_heights_m[k % t.mast_heights_m.len()];
            }
            generators.push(
                PairGenerator::new(dem, sim_k)
                    .map_err(|e| Error::Config(format!("{name}: {e}")))?,
            );
        }
        sources.push(PairMix::new(generators)?);
    }
    drop(train_dems);
    let val_dem = load_dem(&cfg.data.validation, &cfg.data)?;
    let val_gen = PairGenerator::new(&val_dem, sim.clone())
        .map_err(|e| Error::Config(format!("{}: {e}", cfg.data.validation)))?;
    let val_pairs = val_gen.batch(cfg.seed ^ 0x7661_6c69_6461_7465, 0, t.validation_pairs)?;
    // Validation pairs are never relief-scaled or tilted.
    let plain_cfg = DenseTrainConfig {
        train: DenseTrainSettings {
            relief_augment: 1.0,
            tilt_augment: 0.0,
            ..t.clone()
        },
        ..(*cfg).clone()
    };
    let val_batches: Vec<Batch> = val_pairs
        .chunks(t.batch_size)
        .enumerate()
        .map(|(k, c)| prepare(c, &plain_cfg, t.radius_cells, k as u64))
        .collect();
    // The calibration DEMs are read now, so a bad name fails before training.
    let mut calibration_dems = Vec::new();
    for name in &t.calibration_dems {
        let dem = load_dem(name, &cfg.data).map_err(|e| Error::Config(format!("{name}: {e}")))?;
        calibration_dems.push((name.clone(), dem));
    }
    if calibration_dems.is_empty() {
        calibration_dems.push((cfg.data.validation.clone(), val_dem));
    }
    let start = match (&t.start, opts.resume) {
        (Start::Model(dir), false) => Some(start_net(Path::new(dir), &cfg.dense, &ad)?),
        _ => None,
    };
    std::fs::create_dir_all(out).map_err(|e| Error::io(out, e))?;
    if !opts.resume {
        let text = toml::to_string_pretty(&cfg).map_err(|e| Error::Config(e.to_string()))?;
        write_atomic(&cfg_path, text.as_bytes())?;
    }
    let mut net = start.unwrap_or_else(|| DenseNet::new(&cfg.dense, &ad));
    let mut optim = make_optimizer_of(t.optimizer, 0.0);
    let mut state = DenseState {
        epoch: 0,
        best_val: f64::MAX,
        best_epoch: 0,
        wait: 0,
        dir: String::new(),
        history: Vec::new(),
        finished: false,
        train_seconds: 0.0,
    };
    if opts.resume {
        (state, optim) = load_checkpoint_state(out, &mut net, optim)?;
        // A run stopped after its last epoch but before its model was
        // written (calibration interrupted or failed) resumes at that step.
        if state.finished && out.join("model").join(CONFIG_FILE).exists() {
            return Err(Error::Training(format!(
                "the run in {} has already finished ({} epochs); its model is in {}",
                out.display(),
                state.history.len(),
                out.join("model").display()
            )));
        }
    }
    let bar = epoch_bar(t.steps_per_epoch, opts.quiet);
    let log_lines = !std::io::stderr().is_terminal() && !opts.quiet;
    let interrupted = || {
        opts.interrupt
            .as_ref()
            .is_some_and(|f| f.load(Ordering::SeqCst))
    };
    while !state.finished && state.epoch < t.epochs {
        let epoch = state.epoch + 1;
        bar.set_prefix(format!("epoch {epoch}/{}", t.epochs));
        bar.set_position(0);
        let started = Instant::now();
        let mut loss_sum = 0.0;
        for step in 0..t.steps_per_epoch {
            if interrupted() {
                bar.abandon_with_message("interrupted; the last finished epoch is checkpointed");
                return Ok(DenseOutcome {
                    history: state.history,
                    model_dir: None,
                    interrupted: true,
                    calibration: None,
                });
            }
            let index = (state.epoch * t.steps_per_epoch + step) as u64;
            let turn = index as usize % cycle.len();
            let pairs = sources[turn].batch(cfg.seed, index * t.batch_size as u64, t.batch_size)?;
            let batch = prepare(
                &pairs,
                &cfg,
                cycle[turn],
                cfg.seed ^ index.wrapping_mul(0x5851_f42d),
            );
            let (results, surrogate) = pass(&net, &batch, &cfg, &ad, true)?;
            let loss = results.iter().map(|r| r.loss).sum::<f64>() / results.len() as f64;
            if !loss.is_finite() {
                bar.abandon();
                return Err(Error::Training(format!(
                    "the loss became {loss} at epoch {epoch}, step {}; the last good checkpoint is kept (lower train.learning_rate, then --resume)",
                    step + 1
                )));
            }
            let surrogate = surrogate.expect("training pass gives a surrogate");
            let grads = GradientsParams::from_grads(surrogate.backward(), &net);
            let lr = t
                .lr_schedule
                .rate(t.learning_rate, index as usize, t.steps_per_epoch);
            net = optim.step(lr, net, grads);
            loss_sum += loss;
            let rate =
                ((step + 1) * t.batch_size) as f64 / started.elapsed().as_secs_f64().max(1e-9);
            bar.set_position(step as u64 + 1);
            bar.set_message(format!(
                "loss {:.3} {rate:.1} pairs/s",
                loss_sum / (step + 1) as f64
            ));
        }
        let seconds = started.elapsed().as_secs_f64();
        let plain = net.valid();
        let mut val = Vec::new();
        for b in &val_batches {
            val.extend(pass(&plain, b, &cfg, &device, false)?.0);
        }
        let val_loss = val.iter().map(|r| r.loss).sum::<f64>() / val.len() as f64;
        if !val_loss.is_finite() {
            bar.abandon();
            return Err(Error::Training(format!(
                "the weights became non-finite in epoch {epoch}; the last good checkpoint is kept"
            )));
        }
        let mut errors: Vec<f64> = val.iter().map(|r| r.error_cells).collect();
        let within = errors.iter().filter(|&&e| e <= 2.0).count() as f64 / errors.len() as f64;
        let m = DenseEpoch {
            epoch,
            train_loss: loss_sum / t.steps_per_epoch as f64,
            val_loss,
            val_median_cells: median(&mut errors),
            val_within_2: within,
            val_peak_mass: val.iter().map(|r| r.peak_mass).sum::<f64>() / val.len() as f64,
            temperature: f64::from(net.temperature()),
            pairs_per_s: (t.steps_per_epoch * t.batch_size) as f64 / seconds.max(1e-9),
            seconds,
        };
        let line = format!(
            "epoch {epoch}: train CE {:.4}, validation CE {:.4}, median error {:.2} cells, within 2 cells {:.1} %, peak mass {:.2}, T {:.1}, {:.1} pairs/s{}",
            m.train_loss,
            m.val_loss,
            m.val_median_cells,
            100.0 * m.val_within_2,
            m.val_peak_mass,
            m.temperature,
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
        state.train_seconds += seconds;
        if val_loss < state.best_val {
            state.best_val = val_loss;
            state.best_epoch = epoch;
            state.wait = 0;
            save_model(&out.join("best"), &plain, &cfg, &state, opts, None)?;
        } else {
            state.wait += 1;
        }
        write_plots(out, &state.history)?;
        if (t.patience > 0 && state.wait >= t.patience) || state.epoch >= t.epochs {
            state.finished = true;
        }
        save_checkpoint_state(out, &net, &optim, &mut state)?;
        if state.finished {
            break;
        }
    }
    bar.finish_and_clear();
    // The final model: the best epoch's weights, calibrated.
    let best = DenseModel::load(&out.join("best"))?;
    let calibration = if t.calibration_fixes > 0 {
        Some(calibrate(&best, &calibration_dems, &cfg, opts.quiet)?)
    } else {
        None
    };
    let (best_net, _) = load_net(&out.join("best"), &device)?;
    let model_dir = out.join("model");
    save_model(&model_dir, &best_net, &cfg, &state, opts, calibration)?;
    Ok(DenseOutcome {
        history: state.history,
        model_dir: Some(model_dir),
        interrupted: false,
        calibration,
    })
}

/// How a dense training call ended.
#[derive(Debug, Clone)]
pub struct DenseOutcome {
    /// Every finished epoch.
    pub history: Vec<DenseEpoch>,
    /// The final model directory (absent when interrupted).
    pub model_dir: Option<std::path::PathBuf>,
    /// True when stopped by an interrupt.
    pub interrupted: bool,
    /// The calibrated acceptance.
    pub calibration: Option<DenseCalibration>,
}

fn write_plots(out: &Path, history: &[DenseEpoch]) -> Result<()> {
    let mut csv = String::from(
        "epoch,train_loss,val_loss,val_median_cells,val_within_2,val_peak_mass,temperature,pairs_per_s,seconds\n",
    );
    for m in history {
        csv += &format!(
            "{},{:.6},{:.6},{:.4},{:.4},{:.4},{:.3},{:.2},{:.1}\n",
            m.epoch,
            m.train_loss,
            m.val_loss,
            m.val_median_cells,
            m.val_within_2,
            m.val_peak_mass,
            m.temperature,
            m.pairs_per_s,
            m.seconds
        );
    }
    write_atomic(out.join("metrics.csv"), csv.as_bytes())?;
    let series = |name: &str, f: &dyn Fn(&DenseEpoch) -> f64| Series {
        name: name.into(),
        points: history.iter().map(|m| (m.epoch as f64, f(m))).collect(),
    };
    plot::save(
        &plot::lines(
            &ChartStyle::new("score-map cross-entropy", "epoch", "cross-entropy"),
            &[
                series("training", &|m| m.train_loss),
                series("validation", &|m| m.val_loss),
            ],
        )?,
        out.join("loss.png"),
    )?;
    plot::save(
        &plot::lines(
            &ChartStyle::new("validation peak", "epoch", "fraction / cells"),
            &[
                series("within 2 cells", &|m| m.val_within_2),
                series("peak mass", &|m| m.val_peak_mass),
                series("median error (cells)", &|m| m.val_median_cells),
            ],
        )?,
        out.join("error.png"),
    )?;
    Ok(())
}

/// Writes a dense model directory in the format
/// [`marsloc_core::engine::dense`] reads.
fn save_model(
    dir: &Path,
    net: &DenseNet,
    cfg: &DenseTrainConfig,
    state: &DenseState,
    opts: &TrainOptions,
    calibration: Option<DenseCalibration>,
) -> Result<()> {
    std::fs::create_dir_all(dir).map_err(|e| Error::io(dir, e))?;
    let bytes = crate::store::module_bytes(net)?;
    let mut training = toml::Table::new();
    training.insert(
        "train_dems".into(),
        toml::Value::Array(cfg.data.train.iter().map(|s| s.clone().into()).collect()),
    );
    training.insert("validation_dem".into(), cfg.data.validation.clone().into());
    training.insert("epochs".into(), (state.history.len() as i64).into());
    training.insert("best_epoch".into(), (state.best_epoch as i64).into());
    training.insert(
        "pairs_seen".into(),
        ((state.epoch * cfg.train.steps_per_epoch * cfg.train.batch_size) as i64).into(),
    );
    training.insert("train_seconds".into(), state.train_seconds.into());
    training.insert("command".into(), opts.command.clone().into());
    training.insert("local_resolution_m".into(), cfg.sim.resolution_m.into());
    training.insert("start".into(), cfg.train.start.describe().into());
    let file = DenseModelFile {
        format: MODEL_FORMAT.into(),
        kind: DENSE_KIND.into(),
        dense: cfg.dense.clone(),
        resolution_m: cfg.grid_m(),
        temperature: net.temperature(),
        calibration,
        training,
    };
    let text = toml::to_string_pretty(&file)
        .map_err(|e| Error::Training(format!("cannot write model.toml: {e}")))?;
    write_atomic(dir.join(WEIGHTS_FILE), &bytes)?;
    write_atomic(dir.join(CONFIG_FILE), text.as_bytes())?;
    Ok(())
}

/// A dense model directory as a burn network (for fine-tuning and tests).
pub fn load_net(dir: &Path, device: &Device) -> Result<(DenseNet, DenseModelFile)> {
    let model = DenseModel::load(dir)?;
    let mut net = DenseNet::new(&model.file.dense, device);
    let path = dir.join(WEIGHTS_FILE);
    let bytes = std::fs::read(&path).map_err(|e| Error::io(&path, e))?;
    let mut store = SafetensorsStore::from_bytes(Some(bytes)).validate(true);
    net.load_from(&mut store)
        .map_err(|e| Error::model(&path, format!("cannot apply the weights: {e}")))?;
    Ok((net, model.file))
}

/// The weights of the dense model in `dir` (its directory or its
/// `model.safetensors`) as the start of a run whose branches are `dense`;
/// refused, naming the model, when its `[dense]` table differs in anything
/// but `centre_local`, which changes how the score is taken, not the
/// weights (a run may start centring a model trained without it).
fn start_net(dir: &Path, dense: &DenseConfig, device: &Device) -> Result<DenseNet> {
    let dir = crate::store::model_dir(dir);
    let (net, file) = load_net(&dir, device)?;
    let same_weights = DenseConfig {
        centre_local: dense.centre_local,
        ..file.dense.clone()
    };
    if same_weights != *dense {
        return Err(Error::Config(format!(
            "train.start: {} has [dense] {:?} but this config has {:?}: a run continues a model of the same architecture",
            dir.display(),
            file.dense,
            dense
        )));
    }
    Ok(net)
}

/// Added to the highest confidence of a wrong calibration fix.
pub const CALIBRATION_MARGIN: f32 = 0.05;
/// The lowest threshold calibration may choose (a peak whose log-odds
/// against its rival is at least 0.29); the wrong calibration fixes set it
/// higher.
pub const CONFIDENCE_FLOOR: f32 = 0.25;

/// Chooses the acceptance threshold on validation fixes: localizes
/// `calibration_fixes` simulated local maps spread over `dems` (the
/// evaluation's sizes; on each DEM a third with the base sensor, a third
/// with the roughest noise and lowest mast of the training, a third from a
/// simulated rover traverse, `sim traverse`'s maps) and takes the lowest
/// confidence above every wrong fix's (more than `calibration_wrong_cells`
/// off), plus [`CALIBRATION_MARGIN`], at least [`CONFIDENCE_FLOOR`].
pub fn calibrate(
    model: &DenseModel,
    dems: &[(String, Raster)],
    cfg: &DenseTrainConfig,
    quiet: bool,
) -> Result<DenseCalibration> {
    if dems.is_empty() {
        return Err(Error::Config("calibration needs at least one DEM".into()));
    }
    let t = &cfg.train;
    let n = t.calibration_fixes;
    let bar = if quiet {
        ProgressBar::hidden()
    } else {
        ProgressBar::new(n as u64)
    };
    bar.set_style(
        ProgressStyle::with_template("calibrating [{bar:30}] {pos}/{len} ETA {eta}")
            .expect("valid template")
            .progress_chars("=> "),
    );
    let mut seen = Vec::new();
    for (k, (name, dem)) in dems.iter().enumerate() {
        let share = n / dems.len() + usize::from(k < n % dems.len());
        if share > 0 {
            // A DEM too small or too empty for its fixes (or for a rover
            // traverse) fails with its name.
            let fixes = calibration_fixes(model, dem, cfg, share, k, &bar)
                .map_err(|e| Error::Config(format!("calibration DEM {name}: {e}")))?;
            seen.extend(fixes);
        }
    }
    bar.finish_and_clear();
    let worst = worst_wrong(&seen, t.calibration_wrong_cells).unwrap_or(0.0);
    let min_confidence = (worst.max(0.0) + CALIBRATION_MARGIN).clamp(CONFIDENCE_FLOOR, 0.99);
    let accepted = seen.iter().filter(|s| s.value >= min_confidence).count();
    Ok(DenseCalibration {
        min_confidence,
        radius_cells: t.confidence_radius_cells,
        local_cells: t.calibration_local_cells,
        window_cells: t.calibration_window_cells,
        fixes: seen.len(),
        accepted,
    })
}

/// `count` simulated fixes on `dem` ([`calibration_cases`]), localized,
/// with their confidences.
fn calibration_fixes(
    model: &DenseModel,
    dem: &Raster,
    cfg: &DenseTrainConfig,
    count: usize,
    salt: usize,
    bar: &ProgressBar,
) -> Result<Vec<Seen>> {
    let t = &cfg.train;
    // The orbital map at the model's grid, or at the DEM's own cells where
    // those are coarser (a 10 m DEM stays 10 m); the local maps at the
    // training's ratio of local to orbital cell size.
    let res = dem.resolution_m().max(cfg.grid_m());
    let local_res = res * cfg.sim.resolution_m / cfg.grid_m();
    let sim = SimConfig {
        map_length_m: t.calibration_local_cells as f64 * res,
        resolution_m: local_res,
        global_resolution_m: Some(res),
        global_map_length_m: None,
        ..cfg.sim.clone()
    };
    let window = t.calibration_window_cells as f64 * res;
    // The roughest sensor the training saw (most noise, lowest mast).
    let hard = SimConfig {
        noise_m: t.noise_levels_m.iter().copied().fold(sim.noise_m, f64::max),
        mast_height_m: t
            .mast_heights_m
            .iter()
            .copied()
            .fold(sim.mast_height_m, f64::min),
        ..sim.clone()
    };
    let cases = calibration_cases(dem, &sim, &hard, count, window, case_seed(cfg.seed, salt))?;
    let orbital = marsloc_core::eval::orbital_map(dem.clone(), &sim)?;
    let matcher = DenseMatcher::new(model.clone());
    let seen = localize_cases(
        &matcher,
        &cases,
        &orbital,
        window,
        |_, map| confidence(map, model.file.temperature, t.confidence_radius_cells),
        || bar.inc(1),
    )?;
    Ok(seen)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn host_gradients_match_finite_differences_of_the_loss() {
        use rand::{RngExt, SeedableRng};
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(8);
        let t = MapShape {
            channels: 2,
            height: 4,
            width: 4,
        };
        let g = MapShape {
            channels: 2,
            height: 9,
            width: 9,
        };
        let ld: Vec<f32> = (0..t.len()).map(|_| rng.random_range(-1.0..1.0)).collect();
        let gd: Vec<f32> = (0..g.len()).map(|_| rng.random_range(-1.0..1.0)).collect();
        let (truth, obs, temp) = ((2.3, 3.6), 12, 3.0);
        // Plain, and centred over a mask that leaves four cells unobserved.
        let mask: Vec<f32> = (0..16).map(|k| f32::from(k % 5 != 1)).collect();
        let plan = CcorrPlan::new(g.width, g.height);
        let p = &plan;
        for centre in [None, Some(&mask[..])] {
            let r = score_pair(p, &ld, &gd, t, g, truth, obs, temp, 0.8, true, centre).unwrap();
            let loss = |ld: &[f32], gd: &[f32], temp: f64| {
                score_pair(p, ld, gd, t, g, truth, obs, temp, 0.8, false, centre)
                    .unwrap()
                    .loss
            };
            let h = 1e-3f32;
            for k in [0, 6, 7, 21] {
                let (mut a, mut b) = (ld.clone(), ld.clone());
                a[k] += h;
                b[k] -= h;
                let num = (loss(&a, &gd, temp) - loss(&b, &gd, temp)) / (2.0 * f64::from(h));
                assert!(
                    (num - f64::from(r.grad_local[k])).abs() < 1e-3,
                    "local {k}: {num} {}",
                    r.grad_local[k]
                );
            }
            for k in [0, 40, 100, 161] {
                let (mut a, mut b) = (gd.clone(), gd.clone());
                a[k] += h;
                b[k] -= h;
                let num = (loss(&ld, &a, temp) - loss(&ld, &b, temp)) / (2.0 * f64::from(h));
                assert!(
                    (num - f64::from(r.grad_global[k])).abs() < 1e-3,
                    "global {k}: {num} {}",
                    r.grad_global[k]
                );
            }
            let e = 1e-4;
            let num =
                (loss(&ld, &gd, temp * (1.0 + e)) - loss(&ld, &gd, temp * (1.0 - e))) / (2.0 * e);
            assert!((num - r.grad_log_t).abs() < 1e-3, "{num} {}", r.grad_log_t);
        }
        // Centring changes the scores: the mean descriptor no longer counts.
        let plain = score_pair(p, &ld, &gd, t, g, truth, obs, temp, 0.8, false, None).unwrap();
        let centred =
            score_pair(p, &ld, &gd, t, g, truth, obs, temp, 0.8, false, Some(&mask)).unwrap();
        assert!((plain.loss - centred.loss).abs() > 1e-6);
    }

    /// The (east, south) slope a cell's input holds, m/m ([`dense_input`]).
    fn slope_at(input: &[f32], n: usize, at: usize, cfg: &DenseTrainConfig) -> (f64, f64) {
        let k = 8.0 * cfg.grid_m() * cfg.dense.slope_scale;
        let un = |v: f32| f64::from(v).sinh() * k / 8.0;
        (un(input[at]), un(input[n * n + at]))
    }

    #[test]
    fn a_tilted_pair_leans_its_map_and_window_alike_and_a_plain_one_does_not() {
        let mut cfg = DenseTrainConfig::default();
        cfg.train.relief_augment = 1.0;
        let (l, radius) = (cfg.local_cells(), 4);
        let g = cfg.window_cells(radius);
        let level = Pair {
            local: vec![0.0; cfg.sim.local_size().cells.pow(2)],
            global: vec![0.0; g * g],
            x: 0.0,
            y: 0.0,
            dx: 0.0,
            dy: 0.0,
            distance_m: 0.0,
        };
        let pairs = vec![level; 8];
        let plain = prepare(&pairs, &cfg, radius, 3);
        assert!(plain.local.iter().chain(&plain.global).all(|v| {
            // Slopes are 0 on level ground; the mask is 0 or 1.
            *v == 0.0 || *v == 1.0
        }));
        cfg.train.tilt_augment = 0.5;
        let tilted = prepare(&pairs, &cfg, radius, 3);
        let (ln, gn) = (INPUT_CHANNELS * l * l, INPUT_CHANNELS * g * g);
        let mut leans = Vec::new();
        for k in 0..pairs.len() {
            let (li, gi) = (
                &tilted.local[k * ln..(k + 1) * ln],
                &tilted.global[k * gn..(k + 1) * gn],
            );
            let a = slope_at(li, l, l + 1, &cfg);
            let b = slope_at(li, l, (l - 2) * l + l - 2, &cfg);
            let c = slope_at(gi, g, g * (g / 2) + g / 2, &cfg);
            for s in [b, c] {
                assert!(
                    (a.0 - s.0).abs() < 1e-4 && (a.1 - s.1).abs() < 1e-4,
                    "{a:?} {s:?}"
                );
            }
            let m = a.0.hypot(a.1);
            assert!(m < 0.5 + 1e-4, "slope {m}");
            leans.push(m);
        }
        // Pairs draw their own lean.
        assert!(
            leans.iter().any(|&m| (m - leans[0]).abs() > 1e-3),
            "{leans:?}"
        );
        let mut bad = cfg.clone();
        bad.train.tilt_augment = -0.1;
        assert!(bad.validate().is_err());
    }
}
