//! `marsloc train` and `marsloc predict`: train the Siamese network, and ask
//! a trained one for the distance between a local map and a global patch.

use anyhow::{Context, Result, bail};
use clap::Args;
use marsloc_core::Raster;
use marsloc_core::inpaint::inpaint;
use marsloc_core::io::{ReadOptions, read_dem};
use marsloc_nn::config::ModelConfig;
use marsloc_nn::loss::LossKind;
use marsloc_nn::store;
use marsloc_nn::train::{OptimizerKind, TrainConfig, TrainOptions, train};
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};

/// Every option of a training config with the thesis's default; printed by
/// `marsloc train --help` and `--print-config`, and parsed by a test so it
/// cannot drift from the code.
pub const DEFAULT_CONFIG: &str = include_str!("train_default.toml");

/// Arguments of `marsloc train`.
#[derive(Debug, Args)]
#[command(after_long_help = concat!(
    "A run directory holds train.toml, metrics.csv, loss.png, scatter.png, plots/, best/, \
     checkpoints/ and, at the end, model/ (model.safetensors + model.toml).\n\n\
     Every config option, with the thesis's default:\n\n",
    include_str!("train_default.toml")
))]
pub struct TrainArgs {
    /// Training config (TOML); without it, the thesis's defaults.
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// Run directory (created).
    #[arg(long, required_unless_present = "print_config")]
    pub out: Option<PathBuf>,
    /// Continue the run in --out from its last checkpoint (its train.toml is used).
    #[arg(long)]
    pub resume: bool,
    /// Print the default config and exit.
    #[arg(long)]
    pub print_config: bool,
    /// Override seed.
    #[arg(long)]
    pub seed: Option<u64>,
    /// Override model.alpha.
    #[arg(long)]
    pub alpha: Option<f64>,
    /// Override train.epochs.
    #[arg(long)]
    pub epochs: Option<usize>,
    /// Override train.steps_per_epoch.
    #[arg(long)]
    pub steps_per_epoch: Option<usize>,
    /// Override train.batch_size.
    #[arg(long)]
    pub batch_size: Option<usize>,
    /// Override train.learning_rate.
    #[arg(long)]
    pub learning_rate: Option<f64>,
    /// Override train.optimizer (sgd | adam).
    #[arg(long, value_parser = ["sgd", "adam"])]
    pub optimizer: Option<String>,
    /// Override train.loss (mae | mse | wmse | pcl | msle).
    #[arg(long, value_parser = ["mae", "mse", "wmse", "pcl", "msle"])]
    pub loss: Option<String>,
    /// Override train.device (flex | cuda | wgpu).
    #[arg(long)]
    pub device: Option<String>,
    /// Threads for the network and pair generation (default: all cores).
    #[arg(long)]
    pub threads: Option<usize>,
    /// No progress bar (one line per epoch still goes to stderr).
    #[arg(long)]
    pub quiet: bool,
}

fn read_config(args: &TrainArgs) -> Result<TrainConfig> {
    let mut cfg = match &args.config {
        Some(p) => {
            let text = std::fs::read_to_string(p).with_context(|| format!("{}", p.display()))?;
            TrainConfig::from_toml(&text, p.parent()).with_context(|| format!("{}", p.display()))?
        }
        None => TrainConfig::default(),
    };
    if let Some(v) = args.seed {
        cfg.seed = v;
    }
    if let Some(v) = args.alpha {
        cfg.model.alpha = v;
    }
    if let Some(v) = args.epochs {
        cfg.train.epochs = v;
    }
    if let Some(v) = args.steps_per_epoch {
        cfg.train.steps_per_epoch = v;
    }
    if let Some(v) = args.batch_size {
        cfg.train.batch_size = v;
    }
    if let Some(v) = args.learning_rate {
        cfg.train.learning_rate = v;
    }
    if let Some(v) = &args.optimizer {
        cfg.train.optimizer = if v == "adam" {
            OptimizerKind::Adam
        } else {
            OptimizerKind::Sgd
        };
    }
    if let Some(v) = &args.loss {
        cfg.train.loss = toml::Value::String(v.clone())
            .try_into::<LossKind>()
            .context("--loss")?;
    }
    if let Some(v) = &args.device {
        cfg.train.device = v.clone();
    }
    cfg.validate()?;
    Ok(cfg)
}

/// Sets the worker thread count for rayon (pairs and burn-flex).
pub fn set_threads(threads: Option<usize>) -> Result<()> {
    if let Some(n) = threads {
        if n == 0 {
            bail!("--threads must be at least 1");
        }
        rayon::ThreadPoolBuilder::new()
            .num_threads(n)
            .build_global()
            .context("cannot set the thread count")?;
    }
    Ok(())
}

/// `marsloc train`.
pub fn run_train(args: TrainArgs) -> Result<()> {
    if args.print_config {
        print!("{DEFAULT_CONFIG}");
        return Ok(());
    }
    let out = args.out.clone().expect("clap requires --out");
    set_threads(args.threads)?;
    let cfg = if args.resume {
        if args.config.is_some() {
            bail!(
                "--resume continues with {}/train.toml; drop --config",
                out.display()
            );
        }
        TrainConfig::default()
    } else {
        read_config(&args)?
    };
    let flag = Arc::new(AtomicBool::new(false));
    {
        let flag = flag.clone();
        let _ = ctrlc::set_handler(move || {
            if flag.swap(true, Ordering::SeqCst) {
                // A second Ctrl-C: the user wants out now.
                std::process::exit(130);
            }
            eprintln!(
                "\ninterrupt: finishing the step and saving a checkpoint (Ctrl-C again to quit now)"
            );
        });
    }
    let opts = TrainOptions {
        resume: args.resume,
        quiet: args.quiet,
        interrupt: Some(flag),
        command: std::env::args().collect::<Vec<_>>().join(" "),
    };
    let outcome = train(&cfg, &out, &opts)?;
    if outcome.interrupted {
        eprintln!(
            "stopped after {} finished epochs; continue with: marsloc train --out {} --resume",
            outcome.history.len(),
            out.display()
        );
        std::process::exit(130);
    }
    let how = if outcome.early_stopped {
        "early stop"
    } else {
        "last epoch"
    };
    println!(
        "trained {} epochs ({how}); best validation loss {:.4} at epoch {}; model in {}",
        outcome.history.len(),
        outcome.best_val,
        outcome.best_epoch,
        outcome
            .model_dir
            .as_deref()
            .unwrap_or(Path::new("?"))
            .display()
    );
    Ok(())
}

/// Arguments of `marsloc predict`.
#[derive(Debug, Args)]
pub struct PredictArgs {
    /// Model directory (model.toml + model.safetensors).
    #[arg(long)]
    pub model: PathBuf,
    /// The rover's local map (any DEM format; NaN or no-data where unseen).
    #[arg(long)]
    pub local: PathBuf,
    /// The orbital patch to compare it with.
    #[arg(long)]
    pub global: PathBuf,
    /// Print JSON instead of a sentence.
    #[arg(long)]
    pub json: bool,
    /// Device: flex (CPU), cuda or wgpu.
    #[arg(long, default_value = "flex")]
    pub device: String,
}

/// The centre `cells` x `cells` of a map, mean removed (and inpainted for
/// the global patch), as the network saw patches in training.
fn prepare(raster: &Raster, path: &Path, cells: usize, fill: bool) -> Result<Vec<f32>> {
    let (w, h) = (raster.width(), raster.height());
    if w < cells || h < cells {
        bail!(
            "{}: the map is {w} x {h} cells; the model takes {cells} x {cells}",
            path.display()
        );
    }
    let (x0, y0) = ((w - cells) / 2, (h - cells) / 2);
    let mut data = Vec::with_capacity(cells * cells);
    for r in 0..cells {
        for c in 0..cells {
            data.push(raster.get(x0 + c, y0 + r));
        }
    }
    let mut patch = Raster::new(cells, cells, data, *raster.transform())
        .with_context(|| format!("{}", path.display()))?;
    if patch.stats().valid == 0 {
        bail!("{}: the map holds no valid cell", path.display());
    }
    if fill {
        patch = inpaint(&patch).with_context(|| format!("{}", path.display()))?;
    }
    patch.subtract_mean();
    Ok(patch.data().to_vec())
}

/// `marsloc predict`.
pub fn run_predict(args: PredictArgs) -> Result<()> {
    let device = marsloc_nn::device::select(&args.device)?;
    let dir = store::model_dir(&args.model);
    let (net, file) = store::load(&dir, &device)?;
    let m: &ModelConfig = &file.model;
    let read = |p: &Path| -> Result<Raster> {
        Ok(read_dem(p, &ReadOptions::default())
            .with_context(|| format!("{}", p.display()))?
            .raster)
    };
    let local = prepare(&read(&args.local)?, &args.local, m.local_cells, false)?;
    let global = prepare(&read(&args.global)?, &args.global, m.global_cells, true)?;
    use burn::tensor::{Tensor, TensorData};
    let l = Tensor::<4>::from_data(
        TensorData::new(local, [1, 1, m.local_cells, m.local_cells]),
        &device,
    );
    let g = Tensor::<4>::from_data(
        TensorData::new(global, [1, 1, m.global_cells, m.global_cells]),
        &device,
    );
    let d = net
        .forward(l, g)
        .into_data()
        .try_to_vec::<f32>()
        .map_err(|e| anyhow::anyhow!("{e:?}"))?[0];
    let score = 1.0 - (d as f64 / file.scale_m).tanh();
    if args.json {
        println!(
            "{}",
            serde_json::json!({
                "distance_m": d,
                "score": score,
                "model": dir,
                "local": args.local,
                "global": args.global,
            })
        );
    } else {
        println!("predicted distance {d:.2} m (score {score:.3})");
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_documented_defaults_are_the_code_defaults() {
        let parsed = TrainConfig::from_toml(DEFAULT_CONFIG, None).unwrap();
        assert_eq!(parsed, TrainConfig::default());
    }
}
