//! The network's configuration and MobileNetV2's layer table: one struct
//! per choice the thesis tests, all of it the `[model]` table of a TOML file.
//!
//! It lives in the core crate, without any ML dependency, because both the
//! burn network (training) and the onboard [`crate::engine`] (inference)
//! build the same architecture from it.
//!
//! Every field has the thesis's default (its chosen model, section 4.3), so
//! an empty table builds that model. The same struct is written into
//! `model.toml` beside the weights, so a model on disk always says how it was
//! built.

use crate::error::{Error, Result};

use serde::{Deserialize, Serialize};

/// How a raw elevation map (NaN where unseen) becomes the three channels the
/// MobileNetV2 backbone takes (thesis section 3.2.1).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum InputMode {
    /// NaN to 0, three copies of the map.
    Raw,
    /// NaN to 0, two copies and the NaN mask (1 where unseen).
    Rawmask,
    /// NaN to 0, then a learned 3 x 3 convolution from 1 to 3 channels.
    Conv,
    /// Partial convolution: a learned 3 x 3 convolution whose output is 0
    /// wherever its window holds a NaN.
    Pconv,
    /// Fixed Sobel x, y and diagonal kernels as a partial convolution.
    Sobel,
    /// Skew-centrosymmetric partial convolution: kernels
    /// `[[a,b,c],[d,0,-d],[-c,-b,-a]]` learned, initialised from Sobel. Blind
    /// to the absolute elevation by construction.
    Symconv,
}

/// How the backbone's last feature map becomes a vector.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Pooling {
    /// Global average pooling (Keras `pooling="avg"`).
    Avg,
    /// Global max pooling (Keras `pooling="max"`).
    Max,
    /// No pooling: the feature map is flattened.
    None,
}

/// Activation of the optional dense layers.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Activation {
    /// max(x, 0).
    Relu,
    /// Linear.
    None,
}

/// How two embeddings become one predicted distance (thesis section 3.2.5).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Comparison {
    /// Euclidean distance of the embeddings.
    Euclidean,
    /// A learned head (Wu et al.): concatenation, an optional dense layer of
    /// `learn_size` with ReLU, then a dense layer of 1.
    Learned,
    /// Cross-correlation of the two feature maps (not pooled) over every
    /// offset up to half their side, a softmax over the offsets, and the
    /// expected length of the offset as the distance: the comparison keeps
    /// where each feature lies, which pooling throws away. Two learned
    /// scalars: the softmax's sharpness and the metres per offset cell.
    /// Needs `pooling = "none"`, no dense layers and equal sides.
    Correlation,
}

impl Comparison {
    /// How it compares two embeddings, for messages: "by Euclidean
    /// distance", "with a learned head", "by correlating feature maps".
    pub fn how(self) -> &'static str {
        match self {
            Comparison::Euclidean => "by Euclidean distance",
            Comparison::Learned => "with a learned head",
            Comparison::Correlation => "by correlating feature maps",
        }
    }
}

/// The Siamese network of thesis figure 3.1, one field per option.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ModelConfig {
    /// Input processing (thesis default: `symconv`).
    pub input: InputMode,
    /// MobileNetV2 width multiplier: 0.35, 0.5, 0.75, 1.0 or 1.4 (thesis: 1.0).
    pub alpha: f64,
    /// Pooling after the backbone (thesis: `avg`).
    pub pooling: Pooling,
    /// Units of the first dense layer; 0 removes it (thesis: 0).
    pub dense1: usize,
    /// Units of the second dense layer; 0 removes it (thesis: 0).
    pub dense2: usize,
    /// Activation of the dense layers (thesis: `relu`).
    pub activation: Activation,
    /// Dropout rate after the first dense layer, 0 to <1 (thesis: 0.5);
    /// without a first dense layer there is no dropout.
    pub dropout: f64,
    /// One set of weights for both branches (thesis: false, separate).
    pub shared: bool,
    /// Comparison of the embeddings (thesis: `euclidean`).
    pub comparison: Comparison,
    /// Units of the learned head's hidden layer; 0 removes it.
    pub learn_size: usize,
    /// MobileNetV2 blocks kept, 1-17 (thesis: all 17, then the last 1 x 1
    /// convolution). Fewer keep a finer feature map (stride 4 after 3
    /// blocks, 8 after 6) and drop the last convolution: the branch ends at
    /// its last block's linear projection.
    pub depth: usize,
    /// Side of the local map in cells (thesis: 80).
    pub local_cells: usize,
    /// Side of the global patch in cells (thesis: 80).
    pub global_cells: usize,
    /// Batch-norm momentum in Keras's convention (thesis, Keras: 0.999).
    pub bn_momentum: f64,
    /// Batch-norm epsilon (Keras: 1e-3).
    pub bn_epsilon: f64,
}

impl Default for ModelConfig {
    fn default() -> Self {
        Self {
            input: InputMode::Symconv,
            alpha: 1.0,
            pooling: Pooling::Avg,
            dense1: 0,
            dense2: 0,
            activation: Activation::Relu,
            dropout: 0.5,
            shared: false,
            comparison: Comparison::Euclidean,
            learn_size: 0,
            depth: BLOCKS.len(),
            local_cells: 80,
            global_cells: 80,
            bn_momentum: 0.999,
            bn_epsilon: 1e-3,
        }
    }
}

/// The width multipliers Keras has MobileNetV2 for (and the thesis tests).
pub const ALPHAS: [f64; 5] = [0.35, 0.5, 0.75, 1.0, 1.4];

impl ModelConfig {
    /// Checks every field; the error names the field and the allowed values.
    pub fn validate(&self) -> Result<()> {
        let bad = |m: String| Err(Error::Invalid(format!("config: {m}")));
        if !ALPHAS.iter().any(|a| (a - self.alpha).abs() < 1e-9) {
            return bad(format!(
                "model.alpha = {} is not one of 0.35, 0.5, 0.75, 1.0, 1.4",
                self.alpha
            ));
        }
        if !(0.0..1.0).contains(&self.dropout) {
            return bad(format!(
                "model.dropout = {} must be in [0, 1)",
                self.dropout
            ));
        }
        for (name, cells) in [
            ("local_cells", self.local_cells),
            ("global_cells", self.global_cells),
        ] {
            if !(8..=1024).contains(&cells) {
                return bad(format!("model.{name} = {cells} must be between 8 and 1024"));
            }
        }
        if self.pooling == Pooling::None
            && self.local_cells != self.global_cells
            && self.dense1 == 0
            && self.dense2 == 0
        {
            return bad(
                "model.pooling = \"none\" flattens the feature map, so local_cells and \
                 global_cells must be equal (or use a dense layer and separate weights)"
                    .into(),
            );
        }
        if self.pooling == Pooling::None && self.shared && self.local_cells != self.global_cells {
            return bad(
                "model.pooling = \"none\" with shared weights needs local_cells = global_cells"
                    .into(),
            );
        }
        if !(1..=BLOCKS.len()).contains(&self.depth) {
            return bad(format!(
                "model.depth = {} must be between 1 and {}",
                self.depth,
                BLOCKS.len()
            ));
        }
        if self.comparison == Comparison::Correlation
            && (self.pooling != Pooling::None
                || self.dense1 > 0
                || self.dense2 > 0
                || self.local_cells != self.global_cells)
        {
            return bad(
                "model.comparison = \"correlation\" correlates the two feature maps, so it \
                 needs pooling = \"none\", dense1 = dense2 = 0 and local_cells = global_cells"
                    .into(),
            );
        }
        if !(0.0..1.0).contains(&self.bn_momentum)
            || self.bn_epsilon.is_nan()
            || self.bn_epsilon <= 0.0
        {
            return bad("model.bn_momentum must be in [0, 1) and bn_epsilon > 0".into());
        }
        Ok(())
    }

    /// Reads the `[model]` table of a TOML text (or the top level when there
    /// is no such table) and validates it.
    pub fn from_toml(text: &str) -> Result<Self> {
        let value: toml::Table = text
            .parse()
            .map_err(|e: toml::de::Error| Error::Invalid(format!("config: {e}")))?;
        let mut table = match value.get("model") {
            Some(toml::Value::Table(t)) => t.clone(),
            _ => value,
        };
        drop_legacy_weights(&mut table);
        let cfg: ModelConfig = table.try_into().map_err(|e: toml::de::Error| {
            Error::Invalid(format!("config: [model]: {}", e.message()))
        })?;
        cfg.validate()?;
        Ok(cfg)
    }

    /// The side, in cells, of the backbone's last feature map for an input
    /// of `cells`: the stem's and the kept blocks' stride-2 stages, each
    /// with "same" padding.
    pub fn feature_cells(&self, cells: usize) -> usize {
        let halvings = 1 + BLOCKS[..self.depth]
            .iter()
            .filter(|b| b.stride == 2)
            .count();
        (0..halvings).fold(cells, |n, _| n.div_ceil(2))
    }

    /// Channels of the backbone's last feature map: the last convolution's
    /// with every block kept, else the last kept block's.
    pub fn feature_channels(&self) -> usize {
        if self.depth == BLOCKS.len() {
            last_channels(self.alpha)
        } else {
            block_channels(self.alpha, &BLOCKS[self.depth - 1])
        }
    }

    /// Length of one branch's features after pooling (before any dense
    /// layer) for an input of `cells`.
    pub fn feature_len(&self, cells: usize) -> usize {
        let c = self.feature_channels();
        match self.pooling {
            Pooling::Avg | Pooling::Max => c,
            Pooling::None => c * self.feature_cells(cells).pow(2),
        }
    }

    /// Length of one branch's embedding for an input of `cells`.
    pub fn embedding_len(&self, cells: usize) -> usize {
        if self.dense2 > 0 {
            return self.dense2;
        }
        if self.dense1 > 0 {
            return self.dense1;
        }
        self.feature_len(cells)
    }
}

/// The thesis's Sobel kernels (equation 3.1) as skew-centrosymmetric
/// coefficients `a, b, c, d` (its table after equation 3.2): x, y, diagonal.
pub const SOBEL_ABCD: [[f32; 4]; 3] = [
    [1.0, 0.0, -1.0, 2.0],
    [1.0, 2.0, 1.0, 0.0],
    [2.0, 1.0, 0.0, 1.0],
];

/// Keras's `_make_divisible(v, 8)`: round to the nearest multiple of 8, never
/// more than 10 % below `v`.
pub fn make_divisible(v: f64) -> usize {
    let divisor = 8.0;
    let mut new_v = ((v + divisor / 2.0) / divisor).floor() * divisor;
    new_v = new_v.max(divisor);
    if new_v < 0.9 * v {
        new_v += divisor;
    }
    new_v as usize
}

/// One inverted residual block of the table in Sandler et al.: output
/// filters before the width multiplier, stride, expansion factor.
#[derive(Debug, Clone, Copy)]
pub struct BlockSpec {
    /// Output filters at alpha 1.
    pub filters: usize,
    /// Stride of the depthwise convolution.
    pub stride: usize,
    /// Expansion factor of the first pointwise convolution.
    pub expansion: usize,
}

const fn b(filters: usize, stride: usize, expansion: usize) -> BlockSpec {
    BlockSpec {
        filters,
        stride,
        expansion,
    }
}

/// The 17 blocks of Keras's MobileNetV2, `block_id` 0 to 16.
pub const BLOCKS: [BlockSpec; 17] = [
    b(16, 1, 1),
    b(24, 2, 6),
    b(24, 1, 6),
    b(32, 2, 6),
    b(32, 1, 6),
    b(32, 1, 6),
    b(64, 2, 6),
    b(64, 1, 6),
    b(64, 1, 6),
    b(64, 1, 6),
    b(96, 1, 6),
    b(96, 1, 6),
    b(96, 1, 6),
    b(160, 2, 6),
    b(160, 1, 6),
    b(160, 1, 6),
    b(320, 1, 6),
];

/// Channels of the stem convolution (`Conv1`).
pub fn first_channels(alpha: f64) -> usize {
    make_divisible(32.0 * alpha)
}

/// Channels of the last 1 x 1 convolution (`Conv_1`): 1280, more when alpha > 1.
pub fn last_channels(alpha: f64) -> usize {
    if alpha > 1.0 {
        make_divisible(1280.0 * alpha)
    } else {
        1280
    }
}

/// Channels each block outputs at width `alpha`.
pub fn block_channels(alpha: f64, spec: &BlockSpec) -> usize {
    make_divisible((spec.filters as f64 * alpha).floor())
}

/// The blocks with a residual connection (same channels in and out,
/// stride 1) at width `alpha`.
pub fn residual_blocks(alpha: f64) -> Vec<usize> {
    let mut cin = first_channels(alpha);
    let mut out = Vec::new();
    for (id, spec) in BLOCKS.iter().enumerate() {
        let cout = block_channels(alpha, spec);
        if cin == cout && spec.stride == 1 {
            out.push(id);
        }
        cin = cout;
    }
    out
}

/// Parameters of the backbone as Keras counts them (batch-norm moving mean
/// and variance included), from the architecture alone.
pub fn keras_param_count(alpha: f64) -> usize {
    keras_param_count_to(alpha, BLOCKS.len())
}

/// [`keras_param_count`] of a backbone cut after its first `depth` blocks
/// (`ModelConfig::depth`; the last convolution only with all 17).
pub fn keras_param_count_to(alpha: f64, depth: usize) -> usize {
    let bn = |c: usize| 4 * c;
    let mut cin = first_channels(alpha);
    let mut n = 3 * 3 * 3 * cin + bn(cin);
    for (id, spec) in BLOCKS.iter().enumerate().take(depth) {
        let cout = block_channels(alpha, spec);
        let hidden = cin * spec.expansion;
        if id > 0 {
            n += cin * hidden + bn(hidden);
        }
        n += 9 * hidden + bn(hidden);
        n += hidden * cout + bn(cout);
        cin = cout;
    }
    if depth < BLOCKS.len() {
        return n;
    }
    let last = last_channels(alpha);
    n + cin * last + bn(last)
}

/// Removes `weights` from a `[model]` table. Until `[train] start` (in
/// marsloc-nn) took its place, every `model.toml` carried this training
/// option, which never changed what a trained model computes; such files
/// still read.
pub fn drop_legacy_weights(model: &mut toml::Table) {
    model.remove("weights");
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn empty_table_is_the_thesis_model_and_bad_fields_are_named() {
        let c = ModelConfig::from_toml("").unwrap();
        assert_eq!(c, ModelConfig::default());
        assert_eq!(c.input, InputMode::Symconv);
        let c = ModelConfig::from_toml("[model]\ninput = \"pconv\"\nalpha = 0.35\n").unwrap();
        assert_eq!((c.input, c.alpha), (InputMode::Pconv, 0.35));
        let e = ModelConfig::from_toml("alpha = 0.6")
            .unwrap_err()
            .to_string();
        assert!(e.contains("model.alpha = 0.6"), "{e}");
        let e = ModelConfig::from_toml("inptu = \"raw\"")
            .unwrap_err()
            .to_string();
        assert!(e.contains("inptu"), "{e}");
        let e = ModelConfig::from_toml("input = \"fancy\"")
            .unwrap_err()
            .to_string();
        assert!(e.contains("fancy") || e.contains("variant"), "{e}");
        let e = ModelConfig::from_toml("pooling = \"none\"\nglobal_cells = 100")
            .unwrap_err()
            .to_string();
        assert!(e.contains("flattens"), "{e}");
    }

    #[test]
    fn feature_map_sizes_follow_same_padding() {
        let full = ModelConfig::default();
        assert_eq!(full.feature_cells(80), 3);
        assert_eq!(full.feature_cells(224), 7);
        assert_eq!(full.feature_cells(100), 4);
        let stride4 = ModelConfig {
            depth: 3,
            alpha: 0.35,
            ..ModelConfig::default()
        };
        assert_eq!(stride4.feature_cells(80), 20);
        assert_eq!(stride4.feature_channels(), 8);
        assert_eq!(full.feature_channels(), 1280);
    }

    #[test]
    fn channel_rounding_matches_keras() {
        assert_eq!(make_divisible(32.0 * 0.35), 16);
        assert_eq!(make_divisible((16.0f64 * 0.35).floor()), 8);
        assert_eq!(make_divisible((24.0f64 * 0.35).floor()), 8);
        assert_eq!(make_divisible((320.0f64 * 0.35).floor()), 112);
        assert_eq!(last_channels(1.4), 1792);
        assert_eq!(last_channels(0.5), 1280);
    }

    #[test]
    fn parameter_counts_equal_keras() {
        // keras.applications.MobileNetV2(include_top=False, weights=None).count_params()
        assert_eq!(keras_param_count(1.0), 2_257_984);
        assert_eq!(keras_param_count(0.35), 410_208);
    }
}
