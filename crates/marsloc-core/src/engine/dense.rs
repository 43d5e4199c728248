//! The learned dense matcher's network, onboard: a fully convolutional
//! branch (SiamFC, Bertinetto et al. 2016) that turns an elevation grid
//! into a map of unit-length descriptors at full resolution, and the model
//! directory it is stored in.
//!
//! The branch and its input are defined here once, for training and for
//! flight: `marsloc-nn` trains the same layers in burn and writes the
//! tensors this module reads.
//!
//! - **Input** ([`dense_input`]): three channels per cell, the slope east
//!   and south (Horn's Sobel difference, rise over run) compressed by
//!   `asinh(slope / slope_scale)`, and a mask that is 1 where the cell and
//!   its eight neighbours hold data. Slopes make the network blind to the
//!   absolute elevation (adding a constant changes nothing), the `asinh`
//!   keeps gentle Mars plains and steep Earth volcanoes in one range, and
//!   unobserved cells (occlusion, no-data) are 0 with mask 0, so the
//!   network knows them from flat ground.
//! - **Branch**: 3 x 3 convolutions with zero padding, a bias and ReLU
//!   between them, the last one linear; every cell's descriptor is then
//!   scaled to unit length and multiplied by the mask. The local and the
//!   global branch have their own weights unless `shared`.
//! - **Score**: the correlation of the local descriptor map (less its mean
//!   over the observed cells, with `centre_local`) over the window's,
//!   divided by the local map's observed cells, so it lies in -1..1 (1:
//!   every observed cell's descriptor equals the orbital one).
//!
//! Each convolution is three accumulated GEMMs (`gemm` crate, through
//! [`super::kernels::matmul_rows`]), one per kernel row, on shifted,
//! overlapping-row views of a channels-last map kept with a zero border,
//! so no im2col copy is made; a
//! map larger than a strip is processed in strips of rows with a halo as
//! deep as the receptive field, so the result is exactly that of one pass
//! and memory stays bounded for a whole orbital DTM.

use super::kernels::{matmul_rows, relu};
use crate::error::{Error, Result};
use crate::model::weights::{Tensors, parse_safetensors};
use crate::model::{DENSE_KIND, fnv1a, model_files, model_kind};
use serde::{Deserialize, Serialize};
use std::path::Path;

/// The dense branch's architecture and input (`[dense]` in `model.toml`
/// and in a training config).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct DenseConfig {
    /// Output channels of each hidden 3 x 3 convolution (each followed by ReLU).
    pub channels: Vec<usize>,
    /// Channels of the descriptor (the last, linear convolution).
    pub descriptor: usize,
    /// Slopes are fed as `asinh(slope / slope_scale)`.
    pub slope_scale: f64,
    /// One set of weights for the local and the global branch.
    pub shared: bool,
    /// Subtract the local map's mean descriptor (over its observed cells)
    /// before correlating ([`centre_descriptors`]): a zero-mean template, as
    /// in ZNCC. Without it a placement scores higher wherever the orbital
    /// texture resembles the local map's on average, which on terrain of
    /// patchy texture (smooth sand beside rough bedrock) outweighs the
    /// alignment. Absent in a file: false, as every model trained before it.
    #[serde(default)]
    pub centre_local: bool,
}

impl Default for DenseConfig {
    fn default() -> Self {
        Self {
            channels: vec![32, 32, 32],
            descriptor: 16,
            slope_scale: 0.1,
            shared: false,
            centre_local: false,
        }
    }
}

/// Input channels of the branch (slope east, slope south, mask).
pub const INPUT_CHANNELS: usize = 3;

impl DenseConfig {
    /// Checks every field; the error names the field at fault.
    pub fn validate(&self) -> Result<()> {
        if self.channels.len() > 16 || self.channels.iter().any(|&c| c == 0 || c > 512) {
            return Err(Error::invalid(
                "dense config: channels must hold at most 16 layer widths, each 1..512",
            ));
        }
        if self.descriptor == 0 || self.descriptor > 512 {
            return Err(Error::invalid(
                "dense config: descriptor must be within 1..512",
            ));
        }
        if !(self.slope_scale.is_finite() && self.slope_scale > 0.0) {
            return Err(Error::invalid("dense config: slope_scale must be positive"));
        }
        Ok(())
    }

    /// (input, output) channels of every convolution, in order.
    pub fn layers(&self) -> Vec<(usize, usize)> {
        let mut cin = INPUT_CHANNELS;
        let mut out = Vec::new();
        for &c in self
            .channels
            .iter()
            .chain(std::iter::once(&self.descriptor))
        {
            out.push((cin, c));
            cin = c;
        }
        out
    }

    /// Cells beyond a map's edge that influence a descriptor: one for the
    /// slope, one per convolution. A window cut with this margin and
    /// cropped after the branch gives exactly the descriptors of the whole
    /// map.
    pub fn margin(&self) -> usize {
        1 + self.layers().len()
    }

    /// Tensor names and shapes of a branch (`local` or `global`).
    pub fn tensor_shapes(&self, branch: &str) -> Vec<(String, Vec<usize>)> {
        self.layers()
            .iter()
            .enumerate()
            .flat_map(|(k, &(cin, cout))| {
                [
                    (format!("{branch}.layers.{k}.weight"), vec![cout, cin, 3, 3]),
                    (format!("{branch}.layers.{k}.bias"), vec![cout]),
                ]
            })
            .collect()
    }
}

/// Subtracts from each channel of a channel-major descriptor map its mean
/// over the cells where `mask` (one value per cell) is positive, at those
/// cells only; the others stay as they are (zero). The map is then a
/// zero-mean template ([`DenseConfig::centre_local`]), and its correlation
/// with any window gains nothing from a constant descriptor there. The
/// operation is linear and self-adjoint, so training applies it to the
/// gradient of the centred map to get the gradient of the raw one.
pub fn centre_descriptors(desc: &mut [f32], mask: &[f32]) {
    let n = mask.len();
    let observed = mask.iter().filter(|&&m| m > 0.0).count();
    if n == 0 || observed == 0 {
        return;
    }
    for ch in desc.chunks_exact_mut(n) {
        let sum: f64 = ch
            .iter()
            .zip(mask)
            .filter(|(_, m)| **m > 0.0)
            .map(|(v, _)| f64::from(*v))
            .sum();
        let mean = (sum / observed as f64) as f32;
        for (v, m) in ch.iter_mut().zip(mask) {
            if *m > 0.0 {
                *v -= mean;
            }
        }
    }
}

/// The network input of an elevation grid (`width x height`, row-major,
/// NaN for no data) at `resolution_m`: channel-major
/// `[slope east, slope south, mask]`, each `height x width`. A cell whose
/// 3 x 3 neighbourhood is not complete (no data, or past the edge) is 0 in
/// every channel.
pub fn dense_input(
    map: &[f32],
    width: usize,
    height: usize,
    resolution_m: f64,
    slope_scale: f64,
) -> Vec<f32> {
    let n = width * height;
    let mut out = vec![0.0f32; INPUT_CHANNELS * n];
    let k = (1.0 / (8.0 * resolution_m * slope_scale)) as f32;
    if width < 3 || height < 3 || map.len() != n {
        return out;
    }
    for r in 1..height - 1 {
        let (up, mid, down) = (
            &map[(r - 1) * width..r * width],
            &map[r * width..(r + 1) * width],
            &map[(r + 1) * width..(r + 2) * width],
        );
        for c in 1..width - 1 {
            let gx = (up[c + 1] - up[c - 1])
                + 2.0 * (mid[c + 1] - mid[c - 1])
                + (down[c + 1] - down[c - 1]);
            let gy =
                (down[c - 1] - up[c - 1]) + 2.0 * (down[c] - up[c]) + (down[c + 1] - up[c + 1]);
            // NaN anywhere in the neighbourhood reaches gx or gy (every
            // neighbour but the centre has weight; the centre is checked).
            if gx.is_finite() && gy.is_finite() && mid[c].is_finite() {
                let at = r * width + c;
                out[at] = (gx * k).asinh();
                out[n + at] = (gy * k).asinh();
                out[2 * n + at] = 1.0;
            }
        }
    }
    out
}

/// One 3 x 3 convolution: `w` is `[ky][kx][cin][cout]`.
#[derive(Debug, Clone)]
struct Conv {
    cin: usize,
    cout: usize,
    w: Vec<f32>,
    b: Vec<f32>,
}

/// One branch's convolutions.
#[derive(Debug, Clone)]
pub struct DenseBranch {
    convs: Vec<Conv>,
}

/// Rows per strip when a large map is processed in strips.
const STRIP_ROWS: usize = 96;

impl DenseBranch {
    fn from_tensors(
        config: &DenseConfig,
        branch: &str,
        t: &mut Tensors,
    ) -> std::result::Result<Self, String> {
        let mut convs = Vec::new();
        for (k, &(cin, cout)) in config.layers().iter().enumerate() {
            let take = |t: &mut Tensors, name: String, shape: &[usize]| {
                let (s, v) = t.remove(&name).ok_or_else(|| {
                    format!("tensor {name} is missing: the weights do not match model.toml")
                })?;
                if s != shape {
                    return Err(format!(
                        "tensor {name} is {s:?}, model.toml's config needs {shape:?}"
                    ));
                }
                if v.iter().any(|x| !x.is_finite()) {
                    return Err(format!("tensor {name} holds non-finite values"));
                }
                Ok(v)
            };
            let w = take(t, format!("{branch}.layers.{k}.weight"), &[cout, cin, 3, 3])?;
            let b = take(t, format!("{branch}.layers.{k}.bias"), &[cout])?;
            // [cout][cin][ky][kx] -> [ky][kx][cin][cout], the im2col order.
            let mut hwio = vec![0.0f32; w.len()];
            for o in 0..cout {
                for i in 0..cin {
                    for tap in 0..9 {
                        hwio[(tap * cin + i) * cout + o] = w[(o * cin + i) * 9 + tap];
                    }
                }
            }
            convs.push(Conv {
                cin,
                cout,
                w: hwio,
                b,
            });
        }
        Ok(Self { convs })
    }

    /// Output channels (the descriptor length).
    pub fn descriptor(&self) -> usize {
        self.convs.last().map_or(0, |c| c.cout)
    }

    /// The descriptors of a prepared input ([`dense_input`], channel-major,
    /// `width x height`): channel-major `descriptor x height x width`, unit
    /// length per cell where the mask is 1, zero elsewhere.
    pub fn descriptors(&self, input: &[f32], width: usize, height: usize) -> Vec<f32> {
        let n = width * height;
        let d = self.descriptor();
        let mut out = vec![0.0f32; d * n];
        if n == 0 || input.len() != INPUT_CHANNELS * n {
            return out;
        }
        let halo = self.convs.len();
        let mut r0 = 0;
        while r0 < height {
            let r1 = (r0 + STRIP_ROWS).min(height);
            let (s0, s1) = (r0.saturating_sub(halo), (r1 + halo).min(height));
            let rows = s1 - s0;
            // Channels-last strip of the input.
            let mut x = vec![0.0f32; rows * width * INPUT_CHANNELS];
            for ch in 0..INPUT_CHANNELS {
                for r in 0..rows {
                    for c in 0..width {
                        x[(r * width + c) * INPUT_CHANNELS + ch] =
                            input[ch * n + (s0 + r) * width + c];
                    }
                }
            }
            let y = self.forward_hwc(&x, width, rows);
            for r in r0..r1 {
                for c in 0..width {
                    let at = r * width + c;
                    if input[2 * n + at] == 0.0 {
                        continue;
                    }
                    let v = &y[((r - s0) * width + c) * d..][..d];
                    let norm = v.iter().map(|a| a * a).sum::<f32>().sqrt();
                    if norm > 1e-12 {
                        for (k, a) in v.iter().enumerate() {
                            out[k * n + at] = a / norm;
                        }
                    }
                }
            }
            r0 = r1;
        }
        out
    }

    /// The convolutions on a channels-last map (zero padding).
    ///
    /// No im2col: each map is kept with a border of zero cells (one row
    /// above and below, one column each side) and two cells of slack, so
    /// that for a kernel row `dy` the three input cells of every output
    /// cell, taken in order over the bordered grid, are one contiguous run
    /// of `3 * cin` values starting `dy` rows in, each output's run `cin`
    /// values after the last one's. A layer is then three accumulated
    /// GEMMs on overlapping-row views of the map itself; the outputs that
    /// fall on border columns are reset to zero, which is the next layer's
    /// padding.
    fn forward_hwc(&self, x: &[f32], width: usize, height: usize) -> Vec<f32> {
        let pw = width + 2;
        // Bordered cells, plus the slack the last tap's run reaches into.
        let cells = (height + 2) * pw + 2;
        let Some(first) = self.convs.first() else {
            return x.to_vec();
        };
        let mut cur = vec![0.0f32; cells * first.cin];
        for r in 0..height {
            cur[((r + 1) * pw + 1) * first.cin..][..width * first.cin]
                .copy_from_slice(&x[r * width * first.cin..][..width * first.cin]);
        }
        // Output cell (r, c) of the bordered grid is cell o = r * pw + c;
        // it is written at bordered cell (r + 1, c + 1) = o + pw + 1.
        let m = height * pw;
        let last = self.convs.len() - 1;
        for (k, conv) in self.convs.iter().enumerate() {
            let (cin, cout) = (conv.cin, conv.cout);
            let mut y = vec![0.0f32; cells * cout];
            let out = &mut y[(pw + 1) * cout..][..m * cout];
            for cell in out.chunks_exact_mut(cout) {
                cell.copy_from_slice(&conv.b);
            }
            // The three taps of a kernel row read three neighbouring
            // cells: one run of 3 * cin values, rows `cin` apart.
            for dy in 0..3 {
                let a = &cur[dy * pw * cin..][..(m - 1) * cin + 3 * cin];
                let b = &conv.w[dy * 3 * cin * cout..][..3 * cin * cout];
                matmul_rows(m, cout, 3 * cin, a, cin, b, out, true);
            }
            if k < last {
                relu(out);
            }
            // The border columns (and the last row's wrap into the bottom
            // border) held outputs of no cell: zero, as padding.
            for r in 0..height + 2 {
                y[r * pw * cout..][..cout].fill(0.0);
                y[(r * pw + pw - 1) * cout..][..cout].fill(0.0);
            }
            cur = y;
        }
        let d = self.convs[last].cout;
        let mut out = Vec::with_capacity(width * height * d);
        for r in 0..height {
            out.extend_from_slice(&cur[((r + 1) * pw + 1) * d..][..width * d]);
        }
        out
    }
}

/// What the training calibrated for acceptance, kept in `model.toml`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct DenseCalibration {
    /// Lowest confidence (softmax mass near the peak) that is accepted.
    pub min_confidence: f32,
    /// Radius around the best candidate whose softmax mass is the
    /// confidence, cells.
    pub radius_cells: f64,
    /// Local map side the calibration used, cells.
    pub local_cells: usize,
    /// Search window the calibration used, cells.
    pub window_cells: usize,
    /// Validation fixes the threshold was chosen on (local maps refused
    /// before the search, as too little observed, are left out).
    pub fixes: usize,
    /// Of those, accepted at the threshold.
    pub accepted: usize,
}

/// The contents of a dense model's `model.toml`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct DenseModelFile {
    /// Always [`crate::model::MODEL_FORMAT`].
    pub format: String,
    /// Always [`DENSE_KIND`].
    pub kind: String,
    /// The architecture.
    pub dense: DenseConfig,
    /// Cell size the model was trained at, metres.
    pub resolution_m: f64,
    /// The softmax temperature learned with the score map.
    pub temperature: f32,
    /// The acceptance operating point, when calibrated.
    pub calibration: Option<DenseCalibration>,
    /// Free-form training provenance (DEMs, pairs, time, command).
    #[serde(default)]
    pub training: toml::Table,
}

/// A trained dense model, ready for inference.
#[derive(Debug, Clone)]
pub struct DenseModel {
    /// What `model.toml` says.
    pub file: DenseModelFile,
    local: DenseBranch,
    global: Option<DenseBranch>,
    fingerprint: u64,
}

impl DenseModel {
    /// Loads a dense model directory; a model of another kind, weights that
    /// do not match the config, or values that make no sense are refused
    /// with the file named.
    pub fn load(dir: &Path) -> Result<Self> {
        let (config, weights) = model_files(dir);
        let kind = model_kind(dir)?;
        if kind != DENSE_KIND {
            return Err(Error::format(
                &config,
                "model.toml",
                format!("this is a {kind} model, not a dense one: use --method nn for it"),
            ));
        }
        let text = std::fs::read_to_string(&config).map_err(|e| Error::io(&config, e))?;
        let file: DenseModelFile =
            toml::from_str(&text).map_err(|e| Error::format(&config, "model.toml", e.message()))?;
        let bytes = std::fs::read(&weights).map_err(|e| Error::io(&weights, e))?;
        let tensors = parse_safetensors(&bytes).map_err(|reason| Error::Format {
            path: weights.clone(),
            format: "safetensors",
            reason,
        })?;
        Self::from_tensors(file, tensors, fnv1a(&bytes))
            .map_err(|e| Error::format(&weights, "model.safetensors", e))
    }

    /// A model from its file contents and tensors; `fingerprint` identifies
    /// the weights (a hash of the file, to tell models apart).
    pub fn from_tensors(
        file: DenseModelFile,
        mut tensors: Tensors,
        fingerprint: u64,
    ) -> std::result::Result<Self, String> {
        file.dense.validate().map_err(|e| e.to_string())?;
        if !(file.resolution_m.is_finite() && file.resolution_m > 0.0) {
            return Err("resolution_m must be positive".into());
        }
        if !(file.temperature.is_finite() && file.temperature > 0.0) {
            return Err(format!(
                "temperature must be positive, got {}",
                file.temperature
            ));
        }
        if let Some(c) = file.calibration
            && !(c.min_confidence.is_finite()
                && (0.0..=1.0).contains(&c.min_confidence)
                && c.radius_cells >= 0.0)
        {
            return Err("calibration.min_confidence must be within 0..1".into());
        }
        let local = DenseBranch::from_tensors(&file.dense, "local", &mut tensors)?;
        let global = if file.dense.shared {
            None
        } else {
            Some(DenseBranch::from_tensors(
                &file.dense,
                "global",
                &mut tensors,
            )?)
        };
        tensors.remove("log_temperature");
        if let Some(extra) = tensors.keys().next() {
            return Err(format!(
                "tensor {extra} is not part of the model model.toml describes"
            ));
        }
        Ok(Self {
            file,
            local,
            global,
            fingerprint,
        })
    }

    /// The branch for local maps.
    pub fn local(&self) -> &DenseBranch {
        &self.local
    }

    /// The branch for the orbital map.
    pub fn global(&self) -> &DenseBranch {
        self.global.as_ref().unwrap_or(&self.local)
    }

    /// A hash of the weights file's bytes.
    pub fn fingerprint(&self) -> u64 {
        self.fingerprint
    }
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;
    use crate::model::MODEL_FORMAT;

    #[test]
    fn input_is_blind_to_absolute_elevation_and_marks_gaps() {
        let (w, h) = (7, 6);
        let map: Vec<f32> = (0..w * h).map(|k| ((k * 37 % 11) as f32) * 0.3).collect();
        let a = dense_input(&map, w, h, 1.0, 0.1);
        let raised: Vec<f32> = map.iter().map(|v| v + 1234.0).collect();
        let b = dense_input(&raised, w, h, 1.0, 0.1);
        for (x, y) in a.iter().zip(&b) {
            assert!((x - y).abs() < 1e-3, "{x} {y}");
        }
        let n = w * h;
        // The border ring has no complete neighbourhood.
        assert_eq!(a[2 * n], 0.0);
        assert_eq!(a[2 * n + w + 1], 1.0);
        let mut holed = map.clone();
        holed[2 * w + 3] = f32::NAN;
        let c = dense_input(&holed, w, h, 1.0, 0.1);
        // The hole and its eight neighbours are masked and zero.
        for (dr, dc) in [(-1i32, -1i32), (0, 0), (1, 1), (0, 1)] {
            let at = ((2 + dr) as usize) * w + (3 + dc) as usize;
            assert_eq!((c[at], c[n + at], c[2 * n + at]), (0.0, 0.0, 0.0));
        }
        assert!(c.iter().all(|v| v.is_finite()));
    }

    #[test]
    fn centred_descriptors_have_zero_mean_where_observed_and_ignore_a_constant_window() {
        let (n, d) = (12, 2);
        let mask: Vec<f32> = (0..n).map(|k| f32::from(k % 4 != 0)).collect();
        let raw: Vec<f32> = (0..d * n)
            .map(|k| {
                if mask[k % n] > 0.0 {
                    (k as f32 * 0.37).sin()
                } else {
                    0.0
                }
            })
            .collect();
        let mut c = raw.clone();
        centre_descriptors(&mut c, &mask);
        for ch in c.chunks(n) {
            let sum: f32 = ch.iter().zip(&mask).map(|(v, m)| v * m).sum();
            assert!(sum.abs() < 1e-5, "{sum}");
        }
        // Unobserved cells stay zero; observed ones moved.
        assert!((0..d * n).filter(|k| k % n % 4 == 0).all(|k| c[k] == 0.0));
        assert_ne!(c, raw);
        // Against a window of one constant descriptor the correlation is 0.
        let constant = [0.6f32, -0.8];
        let corr: f32 = (0..d * n).map(|k| c[k] * constant[k / n]).sum();
        assert!(corr.abs() < 1e-5, "{corr}");
        // With no observed cell nothing changes.
        let mut none = raw.clone();
        centre_descriptors(&mut none, &[0.0; 12]);
        assert_eq!(none, raw);
    }

    pub(crate) fn random_model(shared: bool) -> DenseModel {
        use rand::{RngExt, SeedableRng};
        let cfg = DenseConfig {
            channels: vec![5, 4],
            descriptor: 3,
            shared,
            ..DenseConfig::default()
        };
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(3);
        let mut t = Tensors::new();
        for branch in if shared {
            vec!["local"]
        } else {
            vec!["local", "global"]
        } {
            for (name, shape) in cfg.tensor_shapes(branch) {
                let n = shape.iter().product();
                t.insert(
                    name,
                    (
                        shape,
                        (0..n).map(|_| rng.random_range(-0.5f32..0.5)).collect(),
                    ),
                );
            }
        }
        let file = DenseModelFile {
            format: MODEL_FORMAT.into(),
            kind: DENSE_KIND.into(),
            dense: cfg,
            resolution_m: 1.0,
            temperature: 20.0,
            calibration: None,
            training: toml::Table::new(),
        };
        // A fingerprint per variant, so that the two are told apart.
        DenseModel::from_tensors(file, t, 1 + u64::from(shared)).unwrap()
    }

    #[test]
    fn strips_give_the_descriptors_of_one_pass_and_unit_length() {
        let m = random_model(false);
        let (w, h) = (23, 2 * STRIP_ROWS + 17);
        let map: Vec<f32> = (0..w * h)
            .map(|k| (((k % w) as f32) * 0.31).sin() * 3.0 + (((k / w) as f32) * 0.17).cos() * 2.0)
            .collect();
        let input = dense_input(&map, w, h, 1.0, 0.1);
        let d = m.global().descriptors(&input, w, h);
        // The same rows computed as one small map (with the halo) agree.
        let (r0, rows) = (STRIP_ROWS - 4, 12);
        let sub: Vec<f32> = map[(r0 - 5) * w..(r0 + rows + 5) * w].to_vec();
        let sin = dense_input(&sub, w, rows + 10, 1.0, 0.1);
        let sd = m.global().descriptors(&sin, w, rows + 10);
        let (n, sn) = (w * h, w * (rows + 10));
        for k in 0..3 {
            for r in 0..rows {
                for c in 0..w {
                    let a = d[k * n + (r0 + r) * w + c];
                    let b = sd[k * sn + (r + 5) * w + c];
                    assert!((a - b).abs() < 1e-5, "{a} {b}");
                }
            }
        }
        let at = 40 * w + 10;
        let len: f32 = (0..3).map(|k| d[k * n + at].powi(2)).sum();
        assert!((len - 1.0).abs() < 1e-4);
        assert!((0..3).all(|k| d[k * n] == 0.0), "masked cells are zero");
        let shared = random_model(true);
        assert!(std::ptr::eq(shared.global(), shared.local()));
    }
}
