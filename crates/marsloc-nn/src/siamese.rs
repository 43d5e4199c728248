//! The Siamese network of thesis figure 3.1: two branches (input layer,
//! MobileNetV2, pooling, optional dense layers) and a comparison that turns
//! the two embeddings into a predicted distance in metres.
//!
//! With shared weights the global patch runs through the local branch, and
//! the `global` branch is absent. The global branch never sees the local
//! map, which is what lets the localizer cache global embeddings per
//! orbital map.

use crate::input::InputLayer;
use crate::mobilenet::{BnSettings, MobileNetV2, glorot};
use burn::module::{Module, Param};
use burn::nn::{Dropout, DropoutConfig, Linear, LinearConfig};
use burn::tensor::activation::{relu, softmax};
use burn::tensor::module::conv2d;
use burn::tensor::ops::ConvOptions;
use burn::tensor::{Device, Tensor, TensorData};
use marsloc_core::engine::correlate::offsets;
use marsloc_core::netconfig::{Activation, Comparison, ModelConfig, Pooling};

fn dense(cin: usize, cout: usize, device: &Device) -> Linear {
    LinearConfig::new(cin, cout)
        .with_initializer(glorot())
        .init(device)
}

/// One branch: raw map `[batch, 1, h, w]` to embedding `[batch, n]`.
#[derive(Module, Debug)]
pub struct Branch {
    /// Input processing.
    pub input: InputLayer,
    /// The MobileNetV2 feature extractor.
    pub backbone: MobileNetV2,
    /// Optional first dense layer.
    pub dense1: Option<Linear>,
    /// Dropout after the first dense layer (active only in training).
    pub dropout: Dropout,
    /// Optional second dense layer.
    pub dense2: Option<Linear>,
    #[module(skip)]
    pooling: Pooling,
    #[module(skip)]
    activation: Activation,
}

impl Branch {
    /// A fresh branch for inputs of `cells` x `cells`.
    pub fn new(config: &ModelConfig, cells: usize, device: &Device) -> Self {
        let bn = BnSettings {
            momentum: config.bn_momentum,
            epsilon: config.bn_epsilon,
        };
        let features = config.feature_len(cells);
        let dense1 = (config.dense1 > 0).then(|| dense(features, config.dense1, device));
        let after1 = if config.dense1 > 0 {
            config.dense1
        } else {
            features
        };
        let dense2 = (config.dense2 > 0).then(|| dense(after1, config.dense2, device));
        Self {
            input: InputLayer::new(config.input, device),
            backbone: MobileNetV2::new(config.alpha, config.depth, &bn, device),
            dense1,
            dropout: DropoutConfig::new(config.dropout).init(),
            dense2,
            pooling: config.pooling,
            activation: config.activation,
        }
    }

    fn act(&self, x: Tensor<2>) -> Tensor<2> {
        match self.activation {
            Activation::Relu => relu(x),
            Activation::None => x,
        }
    }

    /// The embedding of a batch of raw maps.
    pub fn forward(&self, x: Tensor<4>) -> Tensor<2> {
        let f = self.backbone.forward(self.input.forward(x));
        let [b, c, h, w] = f.dims();
        let mut e: Tensor<2> = match self.pooling {
            Pooling::Avg => f.reshape([b, c, h * w]).mean_dim(2).reshape([b, c]),
            Pooling::Max => f.reshape([b, c, h * w]).max_dim(2).reshape([b, c]),
            Pooling::None => f.reshape([b, c * h * w]),
        };
        if let Some(d) = &self.dense1 {
            // Dropout sits between the dense layers (thesis 3.2.3), so only
            // after a first dense layer: on the raw embedding it would
            // inflate training distances by 1/sqrt(1 - rate).
            e = self.dropout.forward(self.act(d.forward(e)));
        }
        if let Some(d) = &self.dense2 {
            e = self.act(d.forward(e));
        }
        e
    }
}

/// The learned comparison head: `[e_local, e_global]` -> dense -> 1.
#[derive(Module, Debug)]
pub struct LearnedHead {
    /// Optional hidden layer (`learn_size`, ReLU).
    pub hidden: Option<Linear>,
    /// The output layer, one unit.
    pub out: Linear,
}

/// The correlation comparison's two learned scalars (see
/// [`Comparison::Correlation`]), `[ln sharpness, ln metres per offset
/// cell]`: the softmax runs over `exp(v[0])` times the mean product of the
/// overlapping cells, and the distance is `exp(v[1])` times the expected
/// offset length in feature cells.
#[derive(Module, Debug)]
pub struct CorrelationHead {
    /// `[ln sharpness, ln metres per offset cell]`.
    pub log_scales: Param<Tensor<1>>,
    #[module(skip)]
    side: usize,
    #[module(skip)]
    channels: usize,
}

impl CorrelationHead {
    fn new(config: &ModelConfig, device: &Device) -> Self {
        let side = config.feature_cells(config.local_cells);
        // The feature map's stride in input cells, the metres per offset
        // cell of a map of 1 m cells; training adapts it to the data's.
        let stride = config.local_cells as f32 / side as f32;
        let init = [1.0f32.ln(), stride.ln()];
        Self {
            log_scales: Param::from_tensor(Tensor::from_data(
                TensorData::new(init.to_vec(), [2]),
                device,
            )),
            side,
            channels: config.feature_channels(),
        }
    }

    /// The offsets compared along each axis: `-radius..=radius` cells.
    pub fn radius(&self) -> usize {
        marsloc_core::engine::correlate::radius(self.side)
    }

    /// Predicted distances `[b]` from flattened `[b, c * side * side]`
    /// feature maps (channel-major, as [`Branch::forward`] flattens them).
    pub fn compare(&self, el: Tensor<2>, eg: Tensor<2>) -> Tensor<1> {
        let [b, _] = el.dims();
        let (n, c, r) = (self.side, self.channels, self.radius());
        let device = el.device();
        // One grouped convolution correlates every pair at once: group k's
        // kernel is local map k, its input global patch k, zero-padded by
        // the radius, so output (oy, ox) is the sum of the products of the
        // cells that overlap when the global map is moved by (oy - r, ox - r).
        let kernel = el.reshape([b, c, n, n]);
        let input = eg.reshape([1, b * c, n, n]);
        let raw = conv2d(
            input,
            kernel,
            None,
            ConvOptions::new([1, 1], [r, r], [1, 1], b),
        );
        let k = 2 * r + 1;
        let (per_cell, length): (Vec<f32>, Vec<f32>) = offsets(n).into_iter().unzip();
        let per_cell: Tensor<2> = Tensor::from_data(TensorData::new(per_cell, [1, k * k]), &device);
        let length: Tensor<2> = Tensor::from_data(TensorData::new(length, [1, k * k]), &device);
        let scales = self.log_scales.val().exp();
        let sharp = scales.clone().slice(0..1).reshape([1, 1]);
        let metres = scales.slice(1..2).reshape([1, 1]);
        let mean = raw.reshape([b, k * k]) * per_cell;
        let p = softmax(mean * sharp, 1);
        (p * length).sum_dim(1).reshape([b]) * metres.reshape([1])
    }
}

/// The whole Siamese network.
#[derive(Module, Debug)]
pub struct SiameseNet {
    /// The local map's branch (also the global one when weights are shared).
    pub local: Branch,
    /// The global patch's branch; `None` with shared weights.
    pub global: Option<Branch>,
    /// The learned comparison head; `None` for the Euclidean distance.
    pub head: Option<LearnedHead>,
    /// The correlation comparison; `None` unless the config asks for it.
    pub correlation: Option<CorrelationHead>,
}

impl SiameseNet {
    /// A freshly initialised network. Call [`ModelConfig::validate`] first.
    pub fn new(config: &ModelConfig, device: &Device) -> Self {
        let local = Branch::new(config, config.local_cells, device);
        let global = (!config.shared).then(|| Branch::new(config, config.global_cells, device));
        let head = (config.comparison == Comparison::Learned).then(|| {
            let n = 2 * config.embedding_len(config.local_cells);
            let hidden = (config.learn_size > 0).then(|| dense(n, config.learn_size, device));
            let cin = if config.learn_size > 0 {
                config.learn_size
            } else {
                n
            };
            LearnedHead {
                hidden,
                out: dense(cin, 1, device),
            }
        });
        let correlation = (config.comparison == Comparison::Correlation)
            .then(|| CorrelationHead::new(config, device));
        Self {
            local,
            global,
            head,
            correlation,
        }
    }

    /// Embeddings of local maps `[batch, 1, h, w]`.
    pub fn embed_local(&self, local: Tensor<4>) -> Tensor<2> {
        self.local.forward(local)
    }

    /// Embeddings of global patches `[batch, 1, h, w]`.
    pub fn embed_global(&self, global: Tensor<4>) -> Tensor<2> {
        self.global.as_ref().unwrap_or(&self.local).forward(global)
    }

    /// Predicted distance, metres, from two batches of embeddings.
    pub fn compare(&self, el: Tensor<2>, eg: Tensor<2>) -> Tensor<1> {
        if let Some(c) = &self.correlation {
            return c.compare(el, eg);
        }
        match &self.head {
            None => {
                let d2 = (el - eg).powi_scalar(2).sum_dim(1).clamp_min(1e-7);
                let [b, _] = d2.dims();
                d2.sqrt().reshape([b])
            }
            Some(head) => {
                let mut x = Tensor::cat(vec![el, eg], 1);
                if let Some(h) = &head.hidden {
                    x = relu(h.forward(x));
                }
                let y = head.out.forward(x);
                let [b, _] = y.dims();
                y.reshape([b])
            }
        }
    }

    /// Predicted distance between every local map and every global patch
    /// of each group of `size` consecutive embeddings: `[b * size]`, entry
    /// `g * size^2 + i * size + j` for local `i` and global `j` of group `g`
    /// (the order of [`marsloc_core::sim::pairs::group_distances`]). The
    /// branches run once per map; only the comparison runs `size` times.
    pub fn compare_groups(&self, el: Tensor<2>, eg: Tensor<2>, size: usize) -> Tensor<1> {
        let [b, d] = el.dims();
        let (g, k) = (b / size.max(1), size.max(1));
        let rows = el.reshape([g, k, 1, d]).expand([g, k, k, d]);
        let cols = eg.reshape([g, 1, k, d]).expand([g, k, k, d]);
        self.compare(rows.reshape([g * k * k, d]), cols.reshape([g * k * k, d]))
    }

    /// Predicted distance, metres, between each local map and global patch.
    pub fn forward(&self, local: Tensor<4>, global: Tensor<4>) -> Tensor<1> {
        let el = self.embed_local(local);
        let eg = self.embed_global(global);
        self.compare(el, eg)
    }
}
