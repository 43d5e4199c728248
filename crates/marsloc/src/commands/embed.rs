//! `marsloc embed`: precompute the orbital side of a learned matcher once
//! per map. With a Siamese model: the global branch's embedding of every
//! candidate (the nn method's cache, `.emb`). With a dense model: the
//! descriptor map of every cell (the dense method's cache, `.desc`).
//! `localize` and `evaluate` take either with `--embeddings`.

use super::methods::read;
use anyhow::{Result, bail};
use clap::Args;
use indicatif::{ProgressBar, ProgressStyle};
use marsloc_core::engine::Engine;
use marsloc_core::engine::dense::DenseModel;
use marsloc_core::engine::descriptors::DescriptorMap;
use marsloc_core::engine::embed::EmbeddingMap;
use marsloc_core::io::check_output;
use marsloc_core::model::{DENSE_KIND, model_kind};
use std::path::PathBuf;

/// Arguments of `marsloc embed`.
#[derive(Debug, Args)]
pub struct EmbedArgs {
    /// The orbital DEM.
    #[arg(long)]
    pub dem: PathBuf,
    /// Model directory (a Siamese or a dense model).
    #[arg(long)]
    pub model: PathBuf,
    /// Candidates every this many cells (Siamese models only).
    #[arg(long, default_value_t = 1)]
    pub stride: usize,
    /// Output file (.emb for a Siamese model, .desc for a dense one).
    #[arg(short, long)]
    pub output: PathBuf,
}

/// `marsloc embed`.
pub fn run_embed(args: EmbedArgs) -> Result<()> {
    check_output(&args.output, &[args.dem.as_path()])?;
    let dense = model_kind(&args.model)? == DENSE_KIND;
    if dense && args.stride != 1 {
        bail!("--stride: a dense model's descriptors are per cell (stride 1)");
    }
    let dem = read(&args.dem)?;
    let bar = ProgressBar::new(1);
    bar.set_style(
        ProgressStyle::with_template("embedding rows [{bar:30}] {pos}/{len} ETA {eta}")
            .expect("template"),
    );
    let progress = |d: usize, t: usize| {
        bar.set_length(t as u64);
        bar.set_position(d as u64);
    };
    let started = std::time::Instant::now();
    let name = args
        .dem
        .file_name()
        .map(|s| s.to_string_lossy().into_owned())
        .unwrap_or_default();
    if dense {
        let model = DenseModel::load(&args.model)?;
        let map = DescriptorMap::compute(&model, &dem, &name, progress)?;
        bar.finish_and_clear();
        map.save(&args.output)?;
        let h = &map.header;
        println!(
            "wrote {} ({} x {} cells, {} descriptor channels each as f16, {:.1} MB, {:.1} s)",
            args.output.display(),
            h.width,
            h.height,
            h.descriptor,
            (2 * h.width * h.height * h.descriptor) as f64 / 1e6,
            started.elapsed().as_secs_f64()
        );
        return Ok(());
    }
    let mut engine = Engine::load(&args.model)?;
    let map = EmbeddingMap::compute(&mut engine, &dem, &name, args.stride, progress)?;
    bar.finish_and_clear();
    map.save(&args.output)?;
    let h = &map.header;
    println!(
        "wrote {} ({} x {} candidates every {} m, {} values each, {:.1} s)",
        args.output.display(),
        h.cols,
        h.rows,
        h.stride_m,
        h.dim,
        started.elapsed().as_secs_f64()
    );
    Ok(())
}
