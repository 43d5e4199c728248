//! Parameter counts from the architecture alone, as Keras counts them
//! (batch-norm running statistics included), for the resource tables
//! (thesis Table 4.1) without building a network.

use crate::mobilenet::keras_param_count_to;
use marsloc_core::netconfig::{ALPHAS, Comparison, InputMode, ModelConfig};

/// Parameters of the input layer of a mode.
pub fn input_param_count(mode: InputMode) -> usize {
    match mode {
        InputMode::Raw | InputMode::Rawmask | InputMode::Sobel => 0,
        InputMode::Conv | InputMode::Pconv => 3 * 9 + 3,
        InputMode::Symconv => 3 * 4,
    }
}

/// Parameters of one branch for inputs of `cells` x `cells`.
pub fn branch_param_count(config: &ModelConfig, cells: usize) -> usize {
    let mut features = config.feature_len(cells);
    let mut n = input_param_count(config.input) + keras_param_count_to(config.alpha, config.depth);
    for size in [config.dense1, config.dense2] {
        if size > 0 {
            n += features * size + size;
            features = size;
        }
    }
    n
}

/// Parameters of the whole Siamese network.
pub fn network_param_count(config: &ModelConfig) -> usize {
    let mut n = branch_param_count(config, config.local_cells);
    if !config.shared {
        n += branch_param_count(config, config.global_cells);
    }
    if config.comparison == Comparison::Correlation {
        n += 2;
    }
    if config.comparison == Comparison::Learned {
        let e = 2 * config.embedding_len(config.local_cells);
        n += if config.learn_size > 0 {
            e * config.learn_size + config.learn_size + config.learn_size + 1
        } else {
            e + 1
        };
    }
    n
}

/// One cell of thesis Table 4.1.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ParamCell {
    /// Width multiplier.
    pub alpha: f64,
    /// Units of the dense layer (0: none).
    pub layer_size: usize,
    /// Parameters of one branch (the thesis's table counts one).
    pub params: usize,
}

/// The layer sizes of thesis Tables 4.1-4.3.
pub const THESIS_LAYER_SIZES: [usize; 5] = [1000, 500, 100, 50, 0];

/// Parameter counts of one branch (symconv input, 80 x 80, avg pooling,
/// one dense layer) for the given widths and layer sizes.
pub fn param_table(alphas: &[f64], layer_sizes: &[usize], cells: usize) -> Vec<ParamCell> {
    let mut out = Vec::new();
    for &alpha in alphas {
        for &layer_size in layer_sizes {
            let cfg = ModelConfig {
                alpha,
                dense1: layer_size,
                ..ModelConfig::default()
            };
            out.push(ParamCell {
                alpha,
                layer_size,
                params: branch_param_count(&cfg, cells),
            });
        }
    }
    out
}

/// Thesis Table 4.1: every width by every layer size, 80 x 80 input.
pub fn thesis_table_4_1() -> Vec<ParamCell> {
    let mut alphas = ALPHAS.to_vec();
    alphas.reverse();
    param_table(&alphas, &THESIS_LAYER_SIZES, 80)
}
