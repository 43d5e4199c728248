//! What a training run reports as it goes: per-epoch metrics, `metrics.csv`,
//! the loss and scatter plots, and the progress bar.

use crate::error::{Error, Result};
use indicatif::{ProgressBar, ProgressDrawTarget, ProgressStyle};
use marsloc_core::io::write_atomic;
use marsloc_core::plot::{self, ChartStyle, Series};
use serde::{Deserialize, Serialize};
use std::path::Path;

/// One finished epoch.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EpochMetrics {
    /// 1-based epoch.
    pub epoch: usize,
    /// Mean training loss over the epoch's steps.
    pub train_loss: f64,
    /// Validation loss.
    pub val_loss: f64,
    /// Validation mean absolute error, metres.
    pub val_mae_m: f64,
    /// Pearson correlation of predicted and true validation distances (NaN
    /// when the predictions are constant).
    #[serde(deserialize_with = "nan_if_null")]
    pub val_corr: f64,
    /// Training throughput, pairs per second (data waits included).
    pub pairs_per_s: f64,
    /// Wall time of the epoch, seconds.
    pub seconds: f64,
    /// Pearson correlation of the training-mode predictions and the true
    /// distances over the epoch's batches: whether the network learns at
    /// all, apart from how well it carries over to the validation DEM.
    #[serde(default, deserialize_with = "nan_if_null")]
    pub train_corr: f64,
}

/// JSON has no NaN: serde_json writes it as `null`, which reads back as NaN.
fn nan_if_null<'de, D: serde::Deserializer<'de>>(d: D) -> std::result::Result<f64, D::Error> {
    Ok(Option::<f64>::deserialize(d)?.unwrap_or(f64::NAN))
}

/// Pearson correlation of two equally long series.
pub fn correlation(a: &[f32], b: &[f32]) -> f64 {
    let n = a.len().min(b.len()) as f64;
    if n < 2.0 {
        return f64::NAN;
    }
    let ma = a.iter().map(|&v| v as f64).sum::<f64>() / n;
    let mb = b.iter().map(|&v| v as f64).sum::<f64>() / n;
    let (mut sab, mut saa, mut sbb) = (0.0, 0.0, 0.0);
    for (&x, &y) in a.iter().zip(b) {
        let (dx, dy) = (x as f64 - ma, y as f64 - mb);
        sab += dx * dy;
        saa += dx * dx;
        sbb += dy * dy;
    }
    sab / (saa * sbb).sqrt()
}

pub(crate) fn write_metrics(out: &Path, history: &[EpochMetrics]) -> Result<()> {
    let mut s = String::from(
        "epoch,train_loss,val_loss,val_mae_m,val_corr,pairs_per_s,seconds,train_corr\n",
    );
    for m in history {
        s += &format!(
            "{},{:.6},{:.6},{:.4},{:.4},{:.1},{:.1},{:.4}\n",
            m.epoch,
            m.train_loss,
            m.val_loss,
            m.val_mae_m,
            m.val_corr,
            m.pairs_per_s,
            m.seconds,
            m.train_corr
        );
    }
    Ok(write_atomic(out.join("metrics.csv"), s.as_bytes())?)
}

pub(crate) fn write_loss_plot(out: &Path, history: &[EpochMetrics], loss_name: &str) -> Result<()> {
    let series = vec![
        Series {
            name: "training".into(),
            points: history
                .iter()
                .map(|m| (m.epoch as f64, m.train_loss))
                .collect(),
        },
        Series {
            name: "validation".into(),
            points: history
                .iter()
                .map(|m| (m.epoch as f64, m.val_loss))
                .collect(),
        },
    ];
    let style = ChartStyle::new(
        format!("{loss_name} loss"),
        "epoch",
        loss_name.to_uppercase(),
    );
    Ok(plot::save(
        &plot::lines(&style, &series)?,
        out.join("loss.png"),
    )?)
}

pub(crate) fn write_scatter(
    out: &Path,
    epoch: usize,
    truth: &[f32],
    pred: &[f32],
    corr: f64,
) -> Result<()> {
    let s = Series {
        name: "validation pairs".into(),
        points: truth
            .iter()
            .zip(pred)
            .map(|(&t, &p)| (t as f64, p as f64))
            .collect(),
    };
    let style = ChartStyle::new(
        format!("validation, epoch {epoch} (r = {corr:.3})"),
        "true distance (m)",
        "predicted distance (m)",
    );
    let img = plot::scatter(&style, &[s], true)?;
    std::fs::create_dir_all(out.join("plots")).map_err(|e| Error::io(out.join("plots"), e))?;
    plot::save(
        &img,
        out.join("plots")
            .join(format!("scatter_epoch_{epoch:03}.png")),
    )?;
    Ok(plot::save(&img, out.join("scatter.png"))?)
}

/// The progress bar of one epoch of `steps` steps (hidden when `quiet`).
pub(crate) fn epoch_bar(steps: usize, quiet: bool) -> ProgressBar {
    if quiet {
        return ProgressBar::hidden();
    }
    let b = ProgressBar::with_draw_target(Some(steps as u64), ProgressDrawTarget::stderr());
    b.set_style(
        ProgressStyle::with_template("{prefix} [{bar:30}] {pos}/{len} {msg} ETA {eta}")
            .expect("valid template")
            .progress_chars("=> "),
    );
    b
}
