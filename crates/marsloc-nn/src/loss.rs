//! The losses of thesis section 3.2.6, on predicted and true distances in
//! metres. Each returns the batch mean as a one-element tensor.

use serde::{Deserialize, Serialize};

use burn::tensor::Tensor;
use burn::tensor::activation::relu;

/// Which loss to train with (the `loss` field of a training config).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum LossKind {
    /// Mean absolute error.
    Mae,
    /// Mean squared error.
    Mse,
    /// Weighted MSE, weight `(W(pred) + W(true)) / 2`, `W(d) = 1 - tanh(d / scale)`.
    Wmse,
    /// Pairwise contrastive loss with a margin.
    Pcl,
    /// Mean squared logarithmic error (Keras's: predictions clipped at 0).
    Msle,
}

impl std::str::FromStr for LossKind {
    type Err = String;
    /// The config spelling, `mae`, `mse`, `wmse`, `pcl` or `msle` (for `--loss`).
    fn from_str(s: &str) -> Result<Self, String> {
        marsloc_core::config::variant_from_str(s)
    }
}

/// A loss with its constant.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Loss {
    /// Mean absolute error.
    Mae,
    /// Mean squared error.
    Mse,
    /// Weighted MSE with the weight function's scale, metres.
    Wmse {
        /// `W(d) = 1 - tanh(d / scale_m)`.
        scale_m: f64,
    },
    /// Pairwise contrastive loss: `pred^2` when `true < margin`, else
    /// `max(margin - pred, 0)^2`.
    Pcl {
        /// The margin, metres.
        margin_m: f64,
    },
    /// Mean squared logarithmic error.
    Msle,
}

impl Loss {
    /// The loss of a kind with its constants.
    pub fn new(kind: LossKind, scale_m: f64, margin_m: f64) -> Self {
        match kind {
            LossKind::Mae => Loss::Mae,
            LossKind::Mse => Loss::Mse,
            LossKind::Wmse => Loss::Wmse { scale_m },
            LossKind::Pcl => Loss::Pcl { margin_m },
            LossKind::Msle => Loss::Msle,
        }
    }

    /// Mean loss of a batch of predictions against true distances.
    pub fn forward(&self, pred: Tensor<1>, truth: Tensor<1>) -> Tensor<1> {
        match *self {
            Loss::Mae => (pred - truth).abs().mean(),
            Loss::Mse => (pred - truth).powi_scalar(2).mean(),
            Loss::Wmse { scale_m } => {
                let w = |d: Tensor<1>| d.div_scalar(scale_m).tanh().neg().add_scalar(1.0);
                let weight = (w(pred.clone()) + w(truth.clone())).div_scalar(2.0);
                (weight * (pred - truth).powi_scalar(2)).mean()
            }
            Loss::Pcl { margin_m } => {
                let near = truth.lower_elem(margin_m).float();
                let pull = pred.clone().powi_scalar(2);
                let push = relu(pred.neg().add_scalar(margin_m)).powi_scalar(2);
                (near.clone() * pull + near.neg().add_scalar(1.0) * push).mean()
            }
            Loss::Msle => {
                let lp = pred.clamp_min(0.0).log1p();
                let lt = truth.clamp_min(0.0).log1p();
                (lp - lt).powi_scalar(2).mean()
            }
        }
    }

    /// The same loss on plain numbers (for metrics and tests).
    pub fn value(&self, pred: &[f32], truth: &[f32]) -> f64 {
        let n = pred.len().max(1) as f64;
        let sum: f64 = pred
            .iter()
            .zip(truth)
            .map(|(&p, &t)| {
                let (p, t) = (p as f64, t as f64);
                match *self {
                    Loss::Mae => (p - t).abs(),
                    Loss::Mse => (p - t).powi(2),
                    Loss::Wmse { scale_m } => {
                        let w = |d: f64| 1.0 - (d / scale_m).tanh();
                        0.5 * (w(p) + w(t)) * (p - t).powi(2)
                    }
                    Loss::Pcl { margin_m } => {
                        if t < margin_m {
                            p * p
                        } else {
                            (margin_m - p).max(0.0).powi(2)
                        }
                    }
                    Loss::Msle => ((p.max(0.0)).ln_1p() - t.max(0.0).ln_1p()).powi(2),
                }
            })
            .sum();
        sum / n
    }
}
