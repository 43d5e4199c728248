//! The onboard inference engine: a trained marsloc network (the
//! `model.safetensors` and `model.toml` that `marsloc train` writes) run on
//! the CPU without burn, for flight software.
//!
//! What makes it fast, and why it is written here rather than taken from a
//! crate: no Rust inference runtime folds batch norm into MobileNetV2's
//! convolutions and keeps the whole network on one preallocated arena.
//! - Batch norm is folded into each convolution's weights and a bias at
//!   load; ReLU6, the bias and the residual addition are fused into the pass
//!   that writes each layer's output.
//! - Activations are channels-last (HWC), so a pointwise convolution over a
//!   chunk of images is a single matrix product on weights packed at load
//!   ([`packed`]), and the depthwise 3 x 3 kernels vectorise over channels
//!   ([`kernels`]).
//! - The raw input's three channels hold one value, so its stem sums their
//!   weights at load and reads one channel.
//! - Every buffer is allocated once, when the engine is built: an embedding
//!   call allocates nothing (the dense layers' `gemm` keeps a per-thread
//!   scratch that it allocates on first use). Batches go through in chunks
//!   (default 8 images) so the late, small feature maps still make products
//!   of useful height.
//! - Single-threaded by default; [`Engine::with_threads`] splits a batch
//!   over threads, each with its own arena.
//!
//! Every input processing mode, pooling, dense layers, shared or separate
//! branches and both comparisons are supported, and the outputs equal
//! burn's forward pass (the network crate's tests compare them option by
//! option). Weights are held as f32 (f16 and bf16 files
//! ([`crate::model::weights`]) are widened at load), except that a file of
//! int8 weights runs its pointwise layers in int8 arithmetic ([`quant`],
//! [`Arithmetic`]; [`Engine::with_arithmetic`] chooses either way).

pub mod conv3x3;
pub mod correlate;
pub mod dense;
pub mod descriptors;
pub mod embed;
pub mod input;
pub mod kernels;
pub mod packed;
pub mod planar;
pub mod quant;

use crate::error::{Error, Result};
use crate::model::weights::{Tensors, holds_int8, parse_safetensors};
use crate::model::{ModelFile, model_files};
use crate::netconfig::{
    Activation, BLOCKS, Comparison, InputMode, ModelConfig, Pooling, block_channels,
    first_channels, last_channels,
};
use kernels::{
    Geometry, depthwise_relu6, depthwise_relu6_padded, im2col3x3, matmul, pool, reads_padded, relu,
    zero_border,
};
use packed::Packed;
use quant::{QPacked, QRows};
use rand::{RngExt, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rayon::prelude::*;
use std::path::Path;
use std::sync::Arc;

/// The smallest map side whose expansion writes straight into the
/// depthwise kernel's padded map: below it a row is too few pixels to
/// fill the product's tiles, and copying so small a map costs little.
const PADDED_SIDE: usize = 10;

/// Which branch of the Siamese network.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Side {
    /// The branch of the rover's local map.
    Local,
    /// The branch of the orbital (global) patch.
    Global,
}

/// How the engine computes its pointwise convolutions (most of the
/// network's multiply-adds).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Arithmetic {
    /// f32 throughout (the default for f32, f16 and bf16 weights).
    F32,
    /// int8 weights and activations with i32 sums ([`quant`]; the default
    /// for int8 weights, `marsloc export --weights int8`). Depthwise layers,
    /// the stem and dense layers stay f32.
    Int8,
}

impl Arithmetic {
    /// The name reports use.
    pub fn name(self) -> &'static str {
        match self {
            Arithmetic::F32 => "f32",
            Arithmetic::Int8 => "int8",
        }
    }
}

/// A pointwise convolution's folded weights, in the form its arithmetic
/// reads.
#[derive(Debug, Clone)]
enum PointwiseWeights {
    F32(Packed),
    Int8(QPacked),
}

/// A pointwise convolution with batch norm folded in, its `[cin][cout]`
/// weights and bias packed for the fused product.
#[derive(Debug, Clone)]
struct Pointwise {
    weights: PointwiseWeights,
    relu6: bool,
}

impl Pointwise {
    /// Folded weights `w` (`[cin][cout]`) and bias `b`.
    fn new(cin: usize, cout: usize, w: &[f32], b: &[f32], relu6: bool) -> Self {
        Self {
            weights: PointwiseWeights::F32(Packed::new(cin, cout, w, b)),
            relu6,
        }
    }

    /// The same layer in `arithmetic`.
    fn to(&self, arithmetic: Arithmetic) -> Self {
        let weights = match (&self.weights, arithmetic) {
            (PointwiseWeights::F32(p), Arithmetic::Int8) => {
                PointwiseWeights::Int8(QPacked::from_packed(p))
            }
            (PointwiseWeights::Int8(q), Arithmetic::F32) => PointwiseWeights::F32(q.to_packed()),
            (w, _) => w.clone(),
        };
        Self {
            weights,
            relu6: self.relu6,
        }
    }

    /// Input channels.
    fn cin(&self) -> usize {
        match &self.weights {
            PointwiseWeights::F32(p) => p.k(),
            PointwiseWeights::Int8(q) => q.k(),
        }
    }

    /// Output channels.
    fn cout(&self) -> usize {
        match &self.weights {
            PointwiseWeights::F32(p) => p.n(),
            PointwiseWeights::Int8(q) => q.n(),
        }
    }

    /// Activation codes per row the int8 form needs (0 in f32).
    fn codes_per_row(&self) -> usize {
        match &self.weights {
            PointwiseWeights::F32(_) => 0,
            PointwiseWeights::Int8(q) => q.kq(),
        }
    }

    /// `out = x W + b` over `rows` pixels, then ReLU6 where the layer has
    /// it; `q` holds the int8 form's activation codes.
    fn apply(&self, rows: usize, x: &[f32], out: &mut [f32], q: &mut QRows) {
        match &self.weights {
            PointwiseWeights::F32(p) => p.apply(rows, x, out, self.relu6, false),
            PointwiseWeights::Int8(w) => w.apply(rows, x, q, out, self.relu6, false),
        }
    }

    /// `x += y W + b` over `rows` pixels: a projection onto its residual.
    fn add_into(&self, rows: usize, y: &[f32], x: &mut [f32], q: &mut QRows) {
        match &self.weights {
            PointwiseWeights::F32(p) => p.apply(rows, y, x, false, true),
            PointwiseWeights::Int8(w) => w.apply(rows, y, q, x, false, true),
        }
    }
}

/// A depthwise 3 x 3 convolution with batch norm folded in: `w` is `[9][c]`.
#[derive(Debug, Clone)]
struct Depthwise {
    c: usize,
    stride: usize,
    w: Vec<f32>,
    b: Vec<f32>,
}

#[derive(Debug, Clone)]
struct Block {
    expand: Option<Pointwise>,
    depthwise: Depthwise,
    project: Pointwise,
    residual: bool,
}

/// A dense layer: `w` is `[in][out]`.
#[derive(Debug, Clone)]
struct Dense {
    n_in: usize,
    n_out: usize,
    w: Vec<f32>,
    b: Vec<f32>,
}

/// The input layer's weights.
#[derive(Debug, Clone)]
enum Input {
    Raw,
    Rawmask,
    /// `w` is `[3][9]` (output channel, tap), `b` is `[3]`.
    Conv {
        w: Vec<f32>,
        b: Vec<f32>,
        partial: bool,
    },
    /// Skew-centrosymmetric coefficients `[3][4]` (a, b, c, d).
    Sym(Vec<f32>),
}

/// One branch's folded weights.
#[derive(Debug, Clone)]
struct BranchWeights {
    input: Input,
    /// The stem as a product with its im2col columns: `w` is
    /// `[ky][kx][3][cout]`.
    stem: Pointwise,
    blocks: Vec<Block>,
    /// The last 1 x 1 convolution; absent in a backbone cut short
    /// (`ModelConfig::depth`), which ends at its last block.
    head: Option<Pointwise>,
    pooling: Pooling,
    dense1: Option<Dense>,
    dense2: Option<Dense>,
    activation: Activation,
}

/// The preallocated buffers of one branch for chunks of `chunk` images.
#[derive(Debug, Clone)]
struct Arena {
    input: Vec<f32>,
    x: Vec<f32>,
    t1: Vec<f32>,
    t2: Vec<f32>,
    /// Zero-bordered copy of one image's depthwise input.
    pad: Vec<f32>,
    feat: Vec<f32>,
    d1: Vec<f32>,
    d2: Vec<f32>,
    /// Activation codes of the int8 pointwise layers (empty in f32).
    q: QRows,
}

/// A branch: shared weights and this input size's plan.
#[derive(Debug, Clone)]
struct Branch {
    weights: Arc<BranchWeights>,
    cells: usize,
    stem: Geometry,
    /// Per block: the depthwise geometry.
    geoms: Vec<Geometry>,
    /// Cells of the last feature map.
    fcells: usize,
    /// Length of the pooled (or flattened) feature vector.
    feat_len: usize,
    /// Length of the embedding.
    emb_len: usize,
}

/// A loaded network, ready to embed and compare.
#[derive(Debug)]
pub struct Engine {
    config: ModelConfig,
    scale_m: f64,
    /// The cell sizes it was trained at, when `model.toml` says.
    resolution: Option<crate::model::TrainedResolution>,
    /// The acceptance `marsloc calibrate` chose, when `model.toml` has one.
    calibration: Option<crate::model::NetCalibration>,
    /// [`crate::model::tensors_fingerprint`] of the weights.
    fingerprint: u64,
    arithmetic: Arithmetic,
    local: Branch,
    global: Branch,
    head: Option<(Option<Dense>, Dense)>,
    /// The correlation comparison, when the config asks for it.
    correlation: Option<correlate::Correlation>,
    chunk: usize,
    /// One (local, global) arena pair per thread.
    arenas: Vec<(Arena, Arena)>,
}

/// Takes tensors by name, checking shapes; or, for benchmarks, makes them
/// up (He-uniform weights, unit batch norm), so that activations stay of
/// order 1 and no denormal floats skew a timing.
enum Take<'a> {
    Tensors(&'a mut Tensors),
    Random(Box<ChaCha8Rng>),
}

impl Take<'_> {
    fn get(&mut self, name: &str, shape: &[usize]) -> std::result::Result<Vec<f32>, String> {
        let tensors = match self {
            Take::Tensors(t) => t,
            Take::Random(rng) => return Ok(random_tensor(name, shape, rng)),
        };
        let (s, v) = tensors.remove(name).ok_or_else(|| {
            format!("tensor {name} is missing: the weights do not match model.toml's config")
        })?;
        if s != shape {
            return Err(format!(
                "tensor {name} is {s:?}, model.toml's config needs {shape:?}: \
                 the weights do not match the config"
            ));
        }
        Ok(v)
    }

    /// Batch norm folded: per-channel scale and bias.
    fn bn(
        &mut self,
        prefix: &str,
        c: usize,
        eps: f64,
    ) -> std::result::Result<(Vec<f32>, Vec<f32>), String> {
        let gamma = self.get(&format!("{prefix}.bn.gamma"), &[c])?;
        let beta = self.get(&format!("{prefix}.bn.beta"), &[c])?;
        let mean = self.get(&format!("{prefix}.bn.running_mean"), &[c])?;
        let var = self.get(&format!("{prefix}.bn.running_var"), &[c])?;
        let mut scale = vec![0.0; c];
        let mut bias = vec![0.0; c];
        for i in 0..c {
            let s = gamma[i] as f64 / (var[i] as f64 + eps).sqrt();
            scale[i] = s as f32;
            bias[i] = (beta[i] as f64 - mean[i] as f64 * s) as f32;
        }
        Ok((scale, bias))
    }

    fn pointwise(
        &mut self,
        prefix: &str,
        cin: usize,
        cout: usize,
        act: bool,
        eps: f64,
    ) -> std::result::Result<Pointwise, String> {
        let w = self.get(&format!("{prefix}.conv.weight"), &[cout, cin, 1, 1])?;
        let (scale, b) = self.bn(prefix, cout, eps)?;
        // burn [cout][cin] to [cin][cout], scaled per output channel.
        let mut t = vec![0.0; cin * cout];
        for o in 0..cout {
            for i in 0..cin {
                t[i * cout + o] = w[o * cin + i] * scale[o];
            }
        }
        Ok(Pointwise::new(cin, cout, &t, &b, act))
    }

    fn depthwise(
        &mut self,
        prefix: &str,
        c: usize,
        stride: usize,
        eps: f64,
    ) -> std::result::Result<Depthwise, String> {
        let w = self.get(&format!("{prefix}.conv.weight"), &[c, 1, 3, 3])?;
        let (scale, b) = self.bn(prefix, c, eps)?;
        let mut t = vec![0.0; 9 * c];
        for ch in 0..c {
            for tap in 0..9 {
                t[tap * c + ch] = w[ch * 9 + tap] * scale[ch];
            }
        }
        Ok(Depthwise { c, stride, w: t, b })
    }

    fn dense(
        &mut self,
        prefix: &str,
        n_in: usize,
        n_out: usize,
    ) -> std::result::Result<Dense, String> {
        Ok(Dense {
            n_in,
            n_out,
            w: self.get(&format!("{prefix}.weight"), &[n_in, n_out])?,
            b: self.get(&format!("{prefix}.bias"), &[n_out])?,
        })
    }
}

fn random_tensor(name: &str, shape: &[usize], rng: &mut ChaCha8Rng) -> Vec<f32> {
    let n: usize = shape.iter().product();
    let fill = |v: f32| vec![v; n];
    if name.ends_with("bn.gamma") || name.ends_with("running_var") {
        return fill(1.0);
    }
    if name.ends_with("running_mean") || name.ends_with("bias") {
        return fill(0.0);
    }
    if name.ends_with("bn.beta") {
        return (0..n).map(|_| rng.random_range(0.0..0.1)).collect();
    }
    let fan_in = match shape {
        [_, i, h, w] => i * h * w,
        [i, _] if name.ends_with("weight") => *i,
        [_, k] => *k,
        _ => n,
    };
    let a = (6.0 / fan_in.max(1) as f32).sqrt();
    (0..n).map(|_| rng.random_range(-a..a)).collect()
}

fn branch_weights(
    t: &mut Take,
    side: &str,
    cfg: &ModelConfig,
    cells: usize,
) -> std::result::Result<BranchWeights, String> {
    let eps = cfg.bn_epsilon;
    let input = match cfg.input {
        InputMode::Raw => Input::Raw,
        InputMode::Rawmask => Input::Rawmask,
        InputMode::Conv | InputMode::Pconv => Input::Conv {
            w: t.get(&format!("{side}.input.conv.weight"), &[3, 1, 3, 3])?,
            b: t.get(&format!("{side}.input.conv.bias"), &[3])?,
            partial: cfg.input == InputMode::Pconv,
        },
        InputMode::Sobel => Input::Sym(
            crate::netconfig::SOBEL_ABCD
                .iter()
                .flatten()
                .copied()
                .collect(),
        ),
        InputMode::Symconv => Input::Sym(t.get(&format!("{side}.input.sym"), &[3, 4])?),
    };
    let bb = format!("{side}.backbone");
    let stem_c = first_channels(cfg.alpha);
    let w = t.get(&format!("{bb}.stem.conv.weight"), &[stem_c, 3, 3, 3])?;
    let (scale, stem_b) = t.bn(&format!("{bb}.stem"), stem_c, eps)?;
    // burn's [cout][3][ky][kx] to the im2col order [ky][kx][ci][cout]. The
    // raw input's three channels are one value, so its stem sums the three
    // channels' weights and reads one channel (a third of the products).
    let stem_in = input_channels(&input);
    let mut stem_w = vec![0.0; 9 * stem_in * stem_c];
    for o in 0..stem_c {
        for ci in 0..3 {
            for tap in 0..9 {
                let at = (tap * stem_in + ci.min(stem_in - 1)) * stem_c + o;
                stem_w[at] += w[(o * 3 + ci) * 9 + tap] * scale[o];
            }
        }
    }
    let mut cin = stem_c;
    let mut blocks = Vec::with_capacity(BLOCKS.len());
    for (id, spec) in BLOCKS.iter().enumerate().take(cfg.depth) {
        let cout = block_channels(cfg.alpha, spec);
        let hidden = cin * spec.expansion;
        let p = format!("{bb}.blocks.{id}");
        let expand = if id > 0 {
            Some(t.pointwise(&format!("{p}.expand"), cin, hidden, true, eps)?)
        } else {
            None
        };
        blocks.push(Block {
            expand,
            depthwise: t.depthwise(&format!("{p}.depthwise"), hidden, spec.stride, eps)?,
            project: t.pointwise(&format!("{p}.project"), hidden, cout, false, eps)?,
            residual: cin == cout && spec.stride == 1,
        });
        cin = cout;
    }
    let head = (cfg.depth == BLOCKS.len())
        .then(|| {
            t.pointwise(
                &format!("{bb}.head"),
                cin,
                last_channels(cfg.alpha),
                true,
                eps,
            )
        })
        .transpose()?;
    let feat = cfg.feature_len(cells);
    let dense1 = (cfg.dense1 > 0)
        .then(|| t.dense(&format!("{side}.dense1"), feat, cfg.dense1))
        .transpose()?;
    let after1 = if cfg.dense1 > 0 { cfg.dense1 } else { feat };
    let dense2 = (cfg.dense2 > 0)
        .then(|| t.dense(&format!("{side}.dense2"), after1, cfg.dense2))
        .transpose()?;
    Ok(BranchWeights {
        input,
        stem: Pointwise::new(9 * stem_in, stem_c, &stem_w, &stem_b, true),
        blocks,
        head,
        pooling: cfg.pooling,
        dense1,
        dense2,
        activation: cfg.activation,
    })
}

impl BranchWeights {
    /// Channels of the last feature map: the last convolution's, or the
    /// last block's in a backbone cut short.
    fn channels(&self) -> usize {
        match (&self.head, self.blocks.last()) {
            (Some(head), _) => head.cout(),
            (None, Some(b)) => b.project.cout(),
            (None, None) => self.stem.cout(),
        }
    }

    /// The same weights with the pointwise layers of the blocks and the
    /// head in `arithmetic` (the stem's nine or 27 inputs stay f32).
    fn to(&self, arithmetic: Arithmetic) -> Self {
        Self {
            blocks: self
                .blocks
                .iter()
                .map(|b| Block {
                    expand: b.expand.as_ref().map(|e| e.to(arithmetic)),
                    project: b.project.to(arithmetic),
                    ..b.clone()
                })
                .collect(),
            head: self.head.as_ref().map(|h| h.to(arithmetic)),
            ..self.clone()
        }
    }
}

impl Branch {
    fn new(weights: Arc<BranchWeights>, cells: usize) -> Self {
        let stem = Geometry::same(cells, cells, 2);
        let mut n = stem.oh;
        let geoms: Vec<Geometry> = weights
            .blocks
            .iter()
            .map(|b| {
                let g = Geometry::same(n, n, b.depthwise.stride);
                n = g.oh;
                g
            })
            .collect();
        let last = weights.channels();
        let feat_len = match weights.pooling {
            Pooling::Avg | Pooling::Max => last,
            Pooling::None => last * n * n,
        };
        let emb_len = weights
            .dense2
            .as_ref()
            .or(weights.dense1.as_ref())
            .map_or(feat_len, |d| d.n_out);
        Self {
            weights,
            cells,
            stem,
            geoms,
            fcells: n,
            feat_len,
            emb_len,
        }
    }

    /// The arena this branch needs for `chunk` images.
    fn arena(&self, chunk: usize) -> Arena {
        let w = &self.weights;
        let mut big = self.stem.oh * self.stem.ow * w.stem.cout().max(27);
        let mut pad = 0;
        let mut n = self.stem.oh;
        for (b, g) in w.blocks.iter().zip(&self.geoms) {
            let hidden = b.depthwise.c;
            pad = pad.max((n + 2) * (n + 2) * hidden);
            big = big
                .max(n * n * hidden)
                .max(g.oh * g.ow * hidden.max(b.project.cout()));
            n = g.oh;
        }
        big = big.max(n * n * w.channels());
        // Rows x codes of the widest int8 layer input.
        let (mut rows, mut codes) = (0, 0);
        let mut side = self.stem.oh;
        for (b, g) in w.blocks.iter().zip(&self.geoms) {
            if let Some(e) = &b.expand {
                rows = rows.max(side * side);
                codes = codes.max(side * side * e.codes_per_row());
            }
            rows = rows.max(g.oh * g.ow);
            codes = codes.max(g.oh * g.ow * b.project.codes_per_row());
            side = g.oh;
        }
        if let Some(head) = &w.head {
            rows = rows.max(side * side);
            codes = codes.max(side * side * head.codes_per_row());
        }
        let q = if codes == 0 {
            QRows::default()
        } else {
            QRows::new(chunk * rows, chunk * codes)
        };
        let d1 = w.dense1.as_ref().map_or(0, |d| d.n_out);
        let d2 = w.dense2.as_ref().map_or(0, |d| d.n_out);
        Arena {
            input: vec![0.0; chunk * self.cells * self.cells * 3],
            x: vec![0.0; chunk * big],
            t1: vec![0.0; chunk * big],
            t2: vec![0.0; chunk * big],
            pad: vec![0.0; pad],
            feat: vec![0.0; chunk * self.feat_len],
            d1: vec![0.0; chunk * d1],
            d2: vec![0.0; chunk * d2],
            q,
        }
    }

    /// Embeds `n` maps (`n * cells * cells` values, NaN where unseen) into
    /// `out` (`n * emb_len`).
    fn run(&self, a: &mut Arena, n: usize, maps: &[f32], out: &mut [f32]) {
        let w = &*self.weights;
        let hw = self.cells * self.cells;
        let ch = input_channels(&w.input);
        for i in 0..n {
            input_layer(
                &w.input,
                self.cells,
                &maps[i * hw..][..hw],
                &mut a.input[i * hw * ch..][..hw * ch],
            );
        }
        // Stem: im2col into t1, then one product with the bias and ReLU6 fused.
        let s = &self.stem;
        let (shw, k) = (s.oh * s.ow, 9 * ch);
        for i in 0..n {
            im2col3x3(
                s,
                ch,
                &a.input[i * hw * ch..][..hw * ch],
                &mut a.t1[i * shw * k..][..shw * k],
            );
        }
        w.stem.apply(n * shw, &a.t1, &mut a.x, &mut a.q);
        let mut side = s.oh;
        for (b, g) in w.blocks.iter().zip(&self.geoms) {
            let (inp, hid, ohw) = (side * side, b.depthwise.c, g.oh * g.ow);
            match &b.expand {
                // A large map's expansion is written image by image, row by
                // row, into the middle of the depthwise kernel's padded map,
                // which then reads it without the copy (about a tenth of a
                // batch-1 branch at alpha 0.35); the same sums, since each
                // output value's sum does not depend on the rows beside it.
                Some(e) if side >= PADDED_SIDE && reads_padded(hid) => {
                    let (cin, pw) = (e.cin(), (side + 2) * hid);
                    for i in 0..n {
                        for y in 0..side {
                            e.apply(
                                side,
                                &a.x[(i * inp + y * side) * cin..],
                                &mut a.pad[(y + 1) * pw + hid..],
                                &mut a.q,
                            );
                        }
                        zero_border(side, side, hid, &mut a.pad);
                        depthwise_relu6_padded(
                            g,
                            hid,
                            &a.pad,
                            &b.depthwise.w,
                            &b.depthwise.b,
                            &mut a.t2[i * ohw * hid..][..ohw * hid],
                        );
                    }
                }
                expand => {
                    // Expand into t1 (or use x directly in block 0).
                    let src: &[f32] = match expand {
                        Some(e) => {
                            e.apply(n * inp, &a.x, &mut a.t1, &mut a.q);
                            &a.t1
                        }
                        None => &a.x,
                    };
                    for i in 0..n {
                        depthwise_relu6(
                            g,
                            hid,
                            &src[i * inp * hid..][..inp * hid],
                            &b.depthwise.w,
                            &b.depthwise.b,
                            &mut a.t2[i * ohw * hid..][..ohw * hid],
                            &mut a.pad,
                        );
                    }
                }
            }
            if b.residual {
                b.project.add_into(n * ohw, &a.t2, &mut a.x, &mut a.q);
            } else {
                b.project.apply(n * ohw, &a.t2, &mut a.t1, &mut a.q);
                std::mem::swap(&mut a.x, &mut a.t1);
            }
            side = g.oh;
        }
        let fhw = self.fcells * self.fcells;
        let features: &[f32] = match &w.head {
            Some(head) => {
                head.apply(n * fhw, &a.x, &mut a.t1, &mut a.q);
                &a.t1
            }
            None => &a.x,
        };
        let c = w.channels();
        for i in 0..n {
            let f = &features[i * fhw * c..][..fhw * c];
            let o = &mut a.feat[i * self.feat_len..][..self.feat_len];
            match w.pooling {
                Pooling::Avg => pool(fhw, c, f, false, o),
                Pooling::Max => pool(fhw, c, f, true, o),
                // burn flattens [c, h, w]: channel-major.
                Pooling::None => {
                    for p in 0..fhw {
                        for ch in 0..c {
                            o[ch * fhw + p] = f[p * c + ch];
                        }
                    }
                }
            }
        }
        let mut cur: &[f32] = &a.feat;
        if let Some(d) = &w.dense1 {
            dense(d, n, cur, &mut a.d1, w.activation);
            cur = &a.d1;
        }
        if let Some(d) = &w.dense2 {
            dense(d, n, cur, &mut a.d2, w.activation);
            cur = &a.d2;
        }
        out[..n * self.emb_len].copy_from_slice(&cur[..n * self.emb_len]);
    }
}

fn dense(d: &Dense, n: usize, x: &[f32], out: &mut [f32], act: Activation) {
    let o = &mut out[..n * d.n_out];
    for row in o.chunks_exact_mut(d.n_out) {
        row.copy_from_slice(&d.b);
    }
    matmul(n, d.n_out, d.n_in, x, &d.w, o, true);
    if act == Activation::Relu {
        relu(o);
    }
}

/// The skew-centrosymmetric partial convolution of one map: the four
/// neighbour differences of the raw values carry a NaN exactly when one of
/// the eight neighbours is NaN, so with the centre checked too the window
/// test costs nothing extra. The border (a window reaching outside) is 0.
fn symconv(coef: &[f32], cells: usize, map: &[f32], out: &mut [f32]) {
    out[..cells * cells * 3].fill(0.0);
    if cells < 3 {
        return;
    }
    for y in 1..cells - 1 {
        let (up, mid, down) = (
            &map[(y - 1) * cells..][..cells],
            &map[y * cells..][..cells],
            &map[(y + 1) * cells..][..cells],
        );
        for x in 1..cells - 1 {
            let d = [
                up[x - 1] - down[x + 1],
                up[x] - down[x],
                up[x + 1] - down[x - 1],
                mid[x - 1] - mid[x + 1],
            ];
            if mid[x].is_nan() || d.iter().any(|v| v.is_nan()) {
                continue;
            }
            let o = &mut out[(y * cells + x) * 3..][..3];
            for (c, oc) in o.iter_mut().enumerate() {
                let k = &coef[c * 4..c * 4 + 4];
                *oc = k[0] * d[0] + k[1] * d[1] + k[2] * d[2] + k[3] * d[3];
            }
        }
    }
}

/// Channels the input layer gives the stem: one for the raw elevation
/// (the network's three input channels are that one value), else three.
fn input_channels(input: &Input) -> usize {
    match input {
        Input::Raw => 1,
        _ => 3,
    }
}

/// Input processing of one `cells x cells` map into `cells x cells x`
/// [`input_channels`].
fn input_layer(input: &Input, cells: usize, map: &[f32], out: &mut [f32]) {
    match input {
        Input::Sym(coef) => return symconv(coef, cells, map, out),
        Input::Raw => {
            for (o, &v) in out[..cells * cells].iter_mut().zip(map) {
                *o = if v.is_nan() { 0.0 } else { v };
            }
            return;
        }
        _ => {}
    }
    // Other modes, cell by cell.
    let at = |y: isize, x: isize| -> f32 {
        if y < 0 || x < 0 || y >= cells as isize || x >= cells as isize {
            return 0.0;
        }
        let v = map[y as usize * cells + x as usize];
        if v.is_nan() { 0.0 } else { v }
    };
    // 1 where the 3 x 3 window is inside the map and holds no NaN.
    let valid = |y: usize, x: usize| -> bool {
        if y == 0 || x == 0 || y + 1 >= cells || x + 1 >= cells {
            return false;
        }
        (y - 1..=y + 1).all(|r| (x - 1..=x + 1).all(|c| !map[r * cells + c].is_nan()))
    };
    for y in 0..cells {
        for x in 0..cells {
            let o = &mut out[(y * cells + x) * 3..][..3];
            let v = map[y * cells + x];
            let v0 = if v.is_nan() { 0.0 } else { v };
            let (yi, xi) = (y as isize, x as isize);
            match input {
                Input::Rawmask => {
                    o[0] = v0;
                    o[1] = v0;
                    o[2] = if v.is_nan() { 1.0 } else { 0.0 };
                }
                Input::Conv { w, b, partial } => {
                    if *partial && !valid(y, x) {
                        o.fill(0.0);
                        continue;
                    }
                    for (c, oc) in o.iter_mut().enumerate() {
                        let mut s = b[c];
                        for ky in 0..3 {
                            for kx in 0..3 {
                                s += w[c * 9 + ky * 3 + kx]
                                    * at(yi + ky as isize - 1, xi + kx as isize - 1);
                            }
                        }
                        *oc = s;
                    }
                }
                // Handled above.
                Input::Sym(_) | Input::Raw => unreachable!("returned early"),
            }
        }
    }
}

/// Squared Euclidean distance, with eight running sums so that the
/// compiler vectorises it (one sequential sum would not be reassociated).
pub fn squared_distance(a: &[f32], b: &[f32]) -> f32 {
    let mut acc = [0.0f32; 8];
    let (ca, cb) = (a.chunks_exact(8), b.chunks_exact(8));
    let tail: f32 = ca
        .remainder()
        .iter()
        .zip(cb.remainder())
        .map(|(x, y)| (x - y) * (x - y))
        .sum();
    for (x, y) in ca.zip(cb) {
        for i in 0..8 {
            let d = x[i] - y[i];
            acc[i] += d * d;
        }
    }
    acc.iter().sum::<f32>() + tail
}

/// A local embedding made ready by [`Engine::prepare_local`], so the work
/// that depends on the local side alone is done once per search.
#[derive(Debug, Clone)]
pub struct PreparedLocal(Vec<f32>);

impl Engine {
    /// Loads a model directory (or its `model.safetensors`): `model.toml`
    /// gives the architecture, the weights must match it exactly. Weights
    /// stored as int8 run in [`Arithmetic::Int8`], others in f32.
    pub fn load(dir: &Path) -> Result<Self> {
        let (_, st_path) = model_files(dir);
        let file = ModelFile::read(dir)?;
        let (config, scale_m) = (file.model, file.scale_m);
        let bytes = std::fs::read(&st_path).map_err(|e| Error::io(&st_path, e))?;
        let bad = |reason| Error::Format {
            path: st_path.clone(),
            format: "safetensors",
            reason,
        };
        let tensors = parse_safetensors(&bytes).map_err(bad)?;
        let arithmetic = if holds_int8(&bytes) {
            Arithmetic::Int8
        } else {
            Arithmetic::F32
        };
        let engine = Self::from_tensors(config, scale_m, tensors).map_err(|e| match e {
            Error::Invalid(reason) => Error::Format {
                path: st_path.clone(),
                format: "safetensors",
                reason,
            },
            e => e,
        })?;
        Ok(engine
            .with_resolution(file.resolution)
            .with_calibration(file.calibration)
            .with_arithmetic(arithmetic))
    }

    /// Runs the pointwise layers in `arithmetic`: int8 quantizes the
    /// folded f32 weights per output channel (an int8 file's codes come
    /// back exactly), f32 widens int8 codes. Reallocates the arenas. The
    /// fingerprint stays the weights': the two arithmetics' embeddings
    /// differ by rounding only (about 1 % for `models/shipped`).
    pub fn with_arithmetic(mut self, arithmetic: Arithmetic) -> Self {
        if arithmetic == self.arithmetic {
            return self;
        }
        let local = Arc::new(self.local.weights.to(arithmetic));
        let global = if Arc::ptr_eq(&self.local.weights, &self.global.weights) {
            local.clone()
        } else {
            Arc::new(self.global.weights.to(arithmetic))
        };
        self.local = Branch::new(local, self.local.cells);
        self.global = Branch::new(global, self.global.cells);
        self.arithmetic = arithmetic;
        let threads = self.arenas.len();
        self.arenas = (0..threads).map(|_| self.arena_pair()).collect();
        self
    }

    /// How the pointwise layers compute.
    pub fn arithmetic(&self) -> Arithmetic {
        self.arithmetic
    }

    /// Records the cell sizes the model was trained at (what
    /// [`crate::matching::net::NetMatcher`] resamples local maps to).
    pub fn with_resolution(mut self, resolution: Option<crate::model::TrainedResolution>) -> Self {
        self.resolution = resolution;
        self
    }

    /// The cell sizes the model was trained at, when known.
    pub fn resolution(&self) -> Option<crate::model::TrainedResolution> {
        self.resolution
    }

    /// Records the acceptance calibrated for these weights (what
    /// [`crate::matching::net::NetMatcher`] accepts fixes by).
    pub fn with_calibration(mut self, calibration: Option<crate::model::NetCalibration>) -> Self {
        self.calibration = calibration;
        self
    }

    /// The calibrated acceptance, when the model has one.
    pub fn calibration(&self) -> Option<&crate::model::NetCalibration> {
        self.calibration.as_ref()
    }

    /// Builds an engine from a config and its tensors (names as in
    /// `model.safetensors`); every tensor must be used.
    pub fn from_tensors(config: ModelConfig, scale_m: f64, mut tensors: Tensors) -> Result<Self> {
        let fingerprint = crate::model::tensors_fingerprint(&tensors);
        let mut engine =
            Self::build(config, scale_m, Take::Tensors(&mut tensors))?.check_used(&tensors)?;
        engine.fingerprint = fingerprint;
        Ok(engine)
    }

    /// What the weights are ([`crate::model::tensors_fingerprint`]), so a
    /// cache made by another model is told apart from this one's.
    pub fn fingerprint(&self) -> u64 {
        self.fingerprint
    }

    /// An engine of `config`'s architecture with random weights, for
    /// benchmarks and resource tables (latency does not depend on the
    /// values).
    /// Its fingerprint comes from the seed.
    pub fn random(config: ModelConfig, seed: u64) -> Result<Self> {
        let mut engine = Self::build(
            config,
            1.0,
            Take::Random(Box::new(ChaCha8Rng::seed_from_u64(seed))),
        )?;
        engine.fingerprint = crate::model::fnv1a(format!("random:{seed}").as_bytes());
        Ok(engine)
    }

    fn check_used(self, left: &Tensors) -> Result<Self> {
        match left.keys().min() {
            Some(extra) => Err(Error::Invalid(format!(
                "tensor {extra} is not part of the model model.toml describes"
            ))),
            None => Ok(self),
        }
    }

    fn build(config: ModelConfig, scale_m: f64, mut take: Take) -> Result<Self> {
        config.validate()?;
        let local_w = Arc::new(
            branch_weights(&mut take, "local", &config, config.local_cells)
                .map_err(Error::Invalid)?,
        );
        let global_w = if config.shared {
            local_w.clone()
        } else {
            Arc::new(
                branch_weights(&mut take, "global", &config, config.global_cells)
                    .map_err(Error::Invalid)?,
            )
        };
        let local = Branch::new(local_w, config.local_cells);
        let global = Branch::new(global_w, config.global_cells);
        let head = if config.comparison == Comparison::Learned {
            let n = local.emb_len + global.emb_len;
            let hidden = (config.learn_size > 0)
                .then(|| take.dense("head.hidden", n, config.learn_size))
                .transpose()
                .map_err(Error::Invalid)?;
            let cin = if config.learn_size > 0 {
                config.learn_size
            } else {
                n
            };
            Some((
                hidden,
                take.dense("head.out", cin, 1).map_err(Error::Invalid)?,
            ))
        } else {
            if local.emb_len != global.emb_len {
                return Err(Error::Invalid(format!(
                    "the Euclidean comparison needs embeddings of one length, not {} and {}",
                    local.emb_len, global.emb_len
                )));
            }
            None
        };
        let correlation = (config.comparison == Comparison::Correlation)
            .then(|| {
                let side = config.feature_cells(config.local_cells);
                take.get("correlation.log_scales", &[2])
                    .map(|v| correlate::Correlation::new(side, config.feature_channels(), &v))
            })
            .transpose()
            .map_err(Error::Invalid)?;
        let mut engine = Self {
            config,
            scale_m,
            resolution: None,
            calibration: None,
            fingerprint: 0,
            arithmetic: Arithmetic::F32,
            local,
            global,
            head,
            correlation,
            chunk: 8,
            arenas: Vec::new(),
        };
        engine.arenas = vec![engine.arena_pair()];
        Ok(engine)
    }

    fn arena_pair(&self) -> (Arena, Arena) {
        (self.local.arena(self.chunk), self.global.arena(self.chunk))
    }

    /// Splits batches over `threads` threads (each with its own arena,
    /// allocated now); 1 (the default) runs on the caller's thread.
    pub fn with_threads(mut self, threads: usize) -> Self {
        self.arenas = (0..threads.max(1)).map(|_| self.arena_pair()).collect();
        self
    }

    /// Images per internal chunk (default 8); reallocates the arenas.
    pub fn with_chunk(mut self, chunk: usize) -> Self {
        self.chunk = chunk.max(1);
        let threads = self.arenas.len();
        self.arenas = (0..threads).map(|_| self.arena_pair()).collect();
        self
    }

    /// The architecture.
    pub fn config(&self) -> &ModelConfig {
        &self.config
    }

    /// The score scale, metres (the shift standard deviation of training).
    pub fn scale_m(&self) -> f64 {
        self.scale_m
    }

    /// Side of the maps a branch takes, in cells.
    pub fn cells(&self, side: Side) -> usize {
        self.branch(side).cells
    }

    /// Length of a branch's embedding.
    pub fn embedding_len(&self, side: Side) -> usize {
        self.branch(side).emb_len
    }

    fn branch(&self, side: Side) -> &Branch {
        match side {
            Side::Local => &self.local,
            Side::Global => &self.global,
        }
    }

    /// Embeds a batch of maps (row-major `cells x cells` each, NaN where
    /// unseen) into `out` (`embedding_len` values per map).
    pub fn embed(&mut self, side: Side, maps: &[f32], out: &mut [f32]) -> Result<()> {
        let branch = match side {
            Side::Local => &self.local,
            Side::Global => &self.global,
        };
        let hw = branch.cells * branch.cells;
        if !maps.len().is_multiple_of(hw) {
            return Err(Error::Invalid(format!(
                "{} values are not a whole number of {} x {} maps",
                maps.len(),
                branch.cells,
                branch.cells
            )));
        }
        let n = maps.len() / hw;
        if out.len() != n * branch.emb_len {
            return Err(Error::Invalid(format!(
                "the output holds {} values, {n} embeddings need {}",
                out.len(),
                n * branch.emb_len
            )));
        }
        let (chunk, len) = (self.chunk, branch.emb_len);
        let threads = self.arenas.len();
        let per = n.div_ceil(threads).max(1);
        let work = |arenas: &mut (Arena, Arena), maps: &[f32], out: &mut [f32]| {
            let a = match side {
                Side::Local => &mut arenas.0,
                Side::Global => &mut arenas.1,
            };
            for (m, o) in maps.chunks(chunk * hw).zip(out.chunks_mut(chunk * len)) {
                branch.run(a, m.len() / hw, m, o);
            }
        };
        if threads == 1 || n <= chunk {
            work(&mut self.arenas[0], maps, out);
        } else {
            self.arenas
                .par_iter_mut()
                .zip(maps.par_chunks(per * hw).zip(out.par_chunks_mut(per * len)))
                .for_each(|(a, (m, o))| work(a, m, o));
        }
        Ok(())
    }

    /// A local embedding made ready for [`Self::compare_prepared`] with every
    /// candidate of a search: laid out once for the correlation comparison
    /// ([`correlate::Correlation::lay_out`]), as it is for the others.
    pub fn prepare_local(&self, local: &[f32]) -> PreparedLocal {
        PreparedLocal(match &self.correlation {
            Some(c) => c.lay_out(local),
            None => local.to_vec(),
        })
    }

    /// [`Self::compare`] of a local embedding from [`Self::prepare_local`].
    pub fn compare_prepared(&self, local: &PreparedLocal, global: &[f32]) -> f32 {
        match &self.correlation {
            Some(c) => c.distance_laid_out(&local.0, global),
            None => self.compare(&local.0, global),
        }
    }

    /// The predicted distance, metres, between a local and a global embedding.
    pub fn compare(&self, local: &[f32], global: &[f32]) -> f32 {
        if let Some(c) = &self.correlation {
            return c.distance(local, global);
        }
        match &self.head {
            None => squared_distance(local, global).max(1e-7).sqrt(),
            Some((hidden, out)) => {
                // The concatenation [local, global] is never built: row i of
                // a weight matrix multiplies local[i] or global[i - n].
                let x = |i: usize| {
                    if i < local.len() {
                        local[i]
                    } else {
                        global[i - local.len()]
                    }
                };
                match hidden {
                    Some(h) => {
                        let mut y = out.b[0];
                        for j in 0..h.n_out {
                            let hj: f32 = h.b[j]
                                + (0..h.n_in)
                                    .map(|i| x(i) * h.w[i * h.n_out + j])
                                    .sum::<f32>();
                            y += hj.max(0.0) * out.w[j];
                        }
                        y
                    }
                    None => out.b[0] + (0..out.n_in).map(|i| x(i) * out.w[i]).sum::<f32>(),
                }
            }
        }
    }

    /// The predicted distance, metres, between one local map and one global patch.
    pub fn predict(&mut self, local: &[f32], global: &[f32]) -> Result<f32> {
        let mut el = vec![0.0; self.local.emb_len];
        let mut eg = vec![0.0; self.global.emb_len];
        self.embed(Side::Local, local, &mut el)?;
        self.embed(Side::Global, global, &mut eg)?;
        Ok(self.compare(&el, &eg))
    }
}
