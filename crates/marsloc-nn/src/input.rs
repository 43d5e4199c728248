//! Input processing: a raw elevation map with NaN where the rover saw
//! nothing becomes the three finite channels the backbone takes (thesis
//! section 3.2.1).
//!
//! Design decisions:
//! - NaN never reaches the backbone. Every mode replaces NaN by 0 first; the
//!   partial modes also zero their output wherever the 3 x 3 window touches
//!   a NaN. Outside the map counts as unseen (NaN), so the border cells of the
//!   partial modes are 0 too, which keeps them blind to the absolute
//!   elevation everywhere, not only inside.
//! - The skew-centrosymmetric kernel `[[a,b,c],[d,0,-d],[-c,-b,-a]]` is
//!   applied as `a(tl-br) + b(t-b) + c(tr-bl) + d(l-r)`: four neighbour
//!   differences, then a 1 x 1 convolution with the learned `[3, 4]`
//!   coefficients. Adding a constant to the map leaves the differences, and
//!   so the output, exactly unchanged whenever the shifted elevations are
//!   themselves exact floats, which a full 3 x 3 convolution cannot promise.

use burn::module::{Module, Param};
use burn::nn::PaddingConfig2d;
use burn::nn::conv::{Conv2d, Conv2dConfig};
use burn::tensor::module::{conv2d, max_pool2d};
use burn::tensor::ops::{ConvOptions, MaxPoolOptions, PadMode};
use burn::tensor::{Device, Tensor, TensorData};
use marsloc_core::netconfig::InputMode;

pub use marsloc_core::netconfig::SOBEL_ABCD;

/// The input layer of one branch.
#[derive(Module, Debug)]
pub struct InputLayer {
    /// The learned 3 x 3 convolution of `conv` and `pconv` (weight
    /// `[3, 1, 3, 3]`, bias `[3]`).
    pub conv: Option<Conv2d>,
    /// The learned coefficients of `symconv`, `[3, 4]`: row = output
    /// channel, columns = a, b, c, d.
    pub sym: Option<Param<Tensor<2>>>,
    #[module(skip)]
    mode: InputMode,
}

impl InputLayer {
    /// A fresh input layer for `mode`.
    pub fn new(mode: InputMode, device: &Device) -> Self {
        let conv = matches!(mode, InputMode::Conv | InputMode::Pconv).then(|| {
            Conv2dConfig::new([1, 3], [3, 3])
                .with_padding(if mode == InputMode::Conv {
                    PaddingConfig2d::Same
                } else {
                    PaddingConfig2d::Valid
                })
                .with_initializer(crate::mobilenet::glorot())
                .init(device)
        });
        let sym = (mode == InputMode::Symconv).then(|| {
            let flat: Vec<f32> = SOBEL_ABCD.iter().flatten().copied().collect();
            Param::from_tensor(Tensor::from_data(TensorData::new(flat, [3, 4]), device))
        });
        Self { conv, sym, mode }
    }

    /// The mode this layer implements.
    pub fn mode(&self) -> InputMode {
        self.mode
    }

    /// `[batch, 1, h, w]` with NaN where unseen to `[batch, 3, h, w]`, finite.
    pub fn forward(&self, x: Tensor<4>) -> Tensor<4> {
        let nan = x.clone().is_nan();
        let x0 = x.mask_fill(nan.clone(), 0.0);
        match self.mode {
            InputMode::Raw => Tensor::cat(vec![x0.clone(), x0.clone(), x0], 1),
            InputMode::Rawmask => Tensor::cat(vec![x0.clone(), x0, nan.float()], 1),
            InputMode::Conv => self.conv.as_ref().expect("conv layer").forward(x0),
            InputMode::Pconv => {
                let keep = window_valid(nan.float());
                let padded = x0.pad([(0, 0), (0, 0), (1, 1), (1, 1)], PadMode::Constant(0.0));
                let y = self.conv.as_ref().expect("conv layer").forward(padded);
                y * keep
            }
            InputMode::Sobel => {
                let device = x0.device();
                let flat: Vec<f32> = SOBEL_ABCD.iter().flatten().copied().collect();
                let coef = Tensor::from_data(TensorData::new(flat, [3, 4]), &device);
                skew_centrosymmetric(x0, nan.float(), coef)
            }
            InputMode::Symconv => {
                let coef = self.sym.as_ref().expect("symconv coefficients").val();
                skew_centrosymmetric(x0, nan.float(), coef)
            }
        }
    }
}

/// 1 where the 3 x 3 window around a cell holds no NaN (outside the map
/// counts as NaN), else 0; `[b, 1, h, w]` from the NaN indicator.
pub fn window_valid(nan: Tensor<4>) -> Tensor<4> {
    let padded = nan.pad([(0, 0), (0, 0), (1, 1), (1, 1)], PadMode::Constant(1.0));
    let any_nan = max_pool2d(
        padded,
        MaxPoolOptions {
            stride: [1, 1],
            ..MaxPoolOptions::new([3, 3])
        },
    );
    any_nan.neg().add_scalar(1.0)
}

/// The skew-centrosymmetric partial convolution of `x0` (NaN already 0) with
/// coefficients `coef` (`[out, 4]`: a, b, c, d), zero where the window
/// touches a NaN.
pub fn skew_centrosymmetric(x0: Tensor<4>, nan: Tensor<4>, coef: Tensor<2>) -> Tensor<4> {
    let [_, _, h, w] = x0.dims();
    let keep = window_valid(nan);
    let p = x0.pad([(0, 0), (0, 0), (1, 1), (1, 1)], PadMode::Constant(0.0));
    let at = |r: usize, c: usize| p.clone().slice([0..p.dims()[0], 0..1, r..r + h, c..c + w]);
    let diffs = Tensor::cat(
        vec![
            at(0, 0) - at(2, 2),
            at(0, 1) - at(2, 1),
            at(0, 2) - at(2, 0),
            at(1, 0) - at(1, 2),
        ],
        1,
    );
    let [out, four] = coef.dims();
    let weight = coef.reshape([out, four, 1, 1]);
    // The 1 x 1 layer on this crate's own operation where it runs (burn's
    // generic convolution computes its weight gradient on the calling
    // thread alone); burn's elsewhere, the same function.
    #[cfg(feature = "flex")]
    if crate::ops::own_ops().pointwise && crate::ops::runs_here(&diffs.device()) {
        return crate::ops::pointwise(diffs, weight) * keep;
    }
    let y = conv2d(
        diffs,
        weight,
        None,
        ConvOptions::new([1, 1], [0, 0], [1, 1], 1),
    );
    y * keep
}
