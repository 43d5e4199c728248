//! MobileNetV2 as Keras builds it with `include_top=False` (Sandler et al.
//! 2018; `keras.applications.MobileNetV2`).
//!
//! The layer list, the channel rounding (`_make_divisible`), the "same"
//! padding of the stride-2 layers, bias-free convolutions and the batch-norm
//! constants all follow Keras, so parameter counts equal Keras's and a
//! Keras-trained backbone maps onto these tensors one to one. ReLU6 is
//! written `relu(x) - relu(x - 6)`, which trains about 20 % faster on
//! burn-flex than burn's clamp (`../shared/notes/burn-on-cpu.md`) and is the
//! same function. The layer table and channel rounding live in
//! [`marsloc_core::netconfig`] (the onboard engine builds the same layers)
//! and are re-exported here.

use burn::module::Module;
use burn::nn::conv::{Conv2d, Conv2dConfig};
use burn::nn::{BatchNorm, BatchNormConfig, Initializer, PaddingConfig2d};
use burn::tensor::activation::relu;
use burn::tensor::{Device, Tensor};
pub use marsloc_core::netconfig::{
    BLOCKS, BlockSpec, block_channels, first_channels, keras_param_count, keras_param_count_to,
    last_channels, make_divisible, residual_blocks,
};

/// ReLU6 as `relu(x) - relu(x - 6)`.
pub fn relu6<const D: usize>(x: Tensor<D>) -> Tensor<D> {
    relu(x.clone()) - relu(x.sub_scalar(6.0))
}

/// Batch-norm constants in Keras's convention.
#[derive(Debug, Clone, Copy)]
pub struct BnSettings {
    /// Keras momentum (0.999 keeps 99.9 % of the running statistic each step).
    pub momentum: f64,
    /// Added to the variance.
    pub epsilon: f64,
}

impl BnSettings {
    fn init(&self, channels: usize, device: &Device) -> BatchNorm {
        // burn's momentum is the weight of the new batch: Keras's 1 - momentum.
        BatchNormConfig::new(channels)
            .with_momentum(1.0 - self.momentum)
            .with_epsilon(self.epsilon)
            .init(device)
    }
}

/// Keras's default kernel initialiser (`glorot_uniform`).
pub fn glorot() -> Initializer {
    Initializer::XavierUniform { gain: 1.0 }
}

fn conv(
    cin: usize,
    cout: usize,
    k: usize,
    stride: usize,
    groups: usize,
    device: &Device,
) -> Conv2d {
    Conv2dConfig::new([cin, cout], [k, k])
        .with_stride([stride, stride])
        .with_groups(groups)
        .with_padding(PaddingConfig2d::Same)
        .with_bias(false)
        .with_initializer(glorot())
        .init(device)
}

/// A convolution followed by batch norm and optionally ReLU6.
#[derive(Module, Debug)]
pub struct ConvBn {
    /// The convolution (no bias, as in Keras).
    pub conv: Conv2d,
    /// Its batch norm.
    pub bn: BatchNorm,
    #[module(skip)]
    relu6: bool,
}

impl ConvBn {
    fn new(
        [cin, cout]: [usize; 2],
        k: usize,
        stride: usize,
        groups: usize,
        relu6: bool,
        bn: &BnSettings,
        device: &Device,
    ) -> Self {
        Self {
            conv: conv(cin, cout, k, stride, groups, device),
            bn: bn.init(cout, device),
            relu6,
        }
    }

    fn forward(&self, x: Tensor<4>) -> Tensor<4> {
        let y = self.convolve(x);
        #[cfg(feature = "flex")]
        if y.device().is_autodiff()
            && self.bn.training.is_enabled()
            && crate::ops::own_ops().norm
            && crate::ops::runs_here(&y.device())
        {
            return crate::ops::batch_norm_train(&self.bn, y, self.relu6);
        }
        let y = self.bn.forward(y);
        if self.relu6 { relu6(y) } else { y }
    }

    /// The convolution, the same function on every path: a depthwise
    /// 3 x 3 layer runs on this crate's own operation where it can, a 1 x 1
    /// layer as matrix products over the batch, the stem as shifted matrix
    /// products (all have faster backward passes on the CPU, [`crate::ops`],
    /// as has the batch norm in `forward`).
    fn convolve(&self, x: Tensor<4>) -> Tensor<4> {
        #[cfg(feature = "flex")]
        if self.conv.groups > 1
            && self.conv.kernel_size == [3, 3]
            && crate::ops::own_ops().depthwise
            && crate::ops::runs_here(&x.device())
        {
            return crate::ops::depthwise3x3(x, self.conv.weight.val(), self.conv.stride[0]);
        }
        #[cfg(feature = "flex")]
        if self.conv.kernel_size == [1, 1]
            && self.conv.groups == 1
            && self.conv.stride == [1, 1]
            && crate::ops::own_ops().pointwise
            && crate::ops::runs_here(&x.device())
        {
            return crate::ops::pointwise(x, self.conv.weight.val());
        }
        #[cfg(feature = "flex")]
        if self.conv.kernel_size == [3, 3]
            && self.conv.groups == 1
            && self.conv.stride[0] == self.conv.stride[1]
            && self.conv.bias.is_none()
            && crate::ops::own_ops().full
            && crate::ops::runs_here(&x.device())
        {
            return crate::ops::conv3x3(x, self.conv.weight.val(), self.conv.stride[0]);
        }
        self.conv.forward(x)
    }
}

/// An inverted residual block: expand (1 x 1), depthwise 3 x 3, project (1 x 1).
#[derive(Module, Debug)]
pub struct InvertedResidual {
    /// The expanding pointwise convolution (absent in block 0).
    pub expand: Option<ConvBn>,
    /// The depthwise convolution.
    pub depthwise: ConvBn,
    /// The projecting pointwise convolution (linear).
    pub project: ConvBn,
    #[module(skip)]
    residual: bool,
}

impl InvertedResidual {
    fn forward(&self, x: Tensor<4>) -> Tensor<4> {
        let mut y = x.clone();
        if let Some(e) = &self.expand {
            y = e.forward(y);
        }
        y = self.project.forward(self.depthwise.forward(y));
        if self.residual { y + x } else { y }
    }
}

/// The backbone: stem, 17 inverted residual blocks, last 1 x 1 convolution.
/// Input `[batch, 3, h, w]`, output `[batch, last_channels, h/32, w/32]`;
/// cut after fewer blocks (`ModelConfig::depth`), it ends at the last kept
/// block's projection, without the last convolution.
#[derive(Module, Debug)]
pub struct MobileNetV2 {
    /// `Conv1` + `bn_Conv1` + ReLU6, stride 2.
    pub stem: ConvBn,
    /// `block_0` to `block_16`.
    pub blocks: Vec<InvertedResidual>,
    /// `Conv_1` + `Conv_1_bn` + ReLU6; absent in a cut backbone.
    pub head: Option<ConvBn>,
}

impl MobileNetV2 {
    /// A randomly initialised backbone of width `alpha` with its first
    /// `depth` blocks (all 17 and the last convolution at 17).
    pub fn new(alpha: f64, depth: usize, bn: &BnSettings, device: &Device) -> Self {
        let mut cin = first_channels(alpha);
        let stem = ConvBn::new([3, cin], 3, 2, 1, true, bn, device);
        let mut blocks = Vec::with_capacity(BLOCKS.len());
        for (id, spec) in BLOCKS.iter().enumerate().take(depth) {
            let cout = block_channels(alpha, spec);
            let hidden = cin * spec.expansion;
            let expand = (id > 0).then(|| ConvBn::new([cin, hidden], 1, 1, 1, true, bn, device));
            let depthwise = ConvBn::new([hidden, hidden], 3, spec.stride, hidden, true, bn, device);
            let project = ConvBn::new([hidden, cout], 1, 1, 1, false, bn, device);
            blocks.push(InvertedResidual {
                expand,
                depthwise,
                project,
                residual: cin == cout && spec.stride == 1,
            });
            cin = cout;
        }
        let head = (depth >= BLOCKS.len())
            .then(|| ConvBn::new([cin, last_channels(alpha)], 1, 1, 1, true, bn, device));
        Self { stem, blocks, head }
    }

    /// The feature map of a batch of 3-channel inputs.
    pub fn forward(&self, x: Tensor<4>) -> Tensor<4> {
        let mut y = self.stem.forward(x);
        for block in &self.blocks {
            y = block.forward(y);
        }
        match &self.head {
            Some(head) => head.forward(y),
            None => y,
        }
    }
}
