//! `marsloc embed`: precompute the orbital side of a learned matcher once
//! per map. With a Siamese model: the global branch's embedding of every
//! candidate (the nn method's cache, `.emb`). With a dense model: the
//! descriptor map of every cell (the dense method's cache, `.desc`: tiled,
//! memory-mapped at a fix, f16 or int8, built on every thread and, for a
//! full-size DTM, in shards of a cluster job array).
//! `localize` and `evaluate` take either with `--embeddings`.

use super::methods::read;
use anyhow::{Result, bail};
use clap::Args;
use indicatif::{ProgressBar, ProgressStyle};
use marsloc_core::engine::dense::DenseModel;
use marsloc_core::engine::descriptors::{DescriptorMap, Precision, TILE};
use marsloc_core::engine::embed::EmbeddingMap;
use marsloc_core::engine::{Engine, Side};
use marsloc_core::io::check_output;
use marsloc_core::model::{DENSE_KIND, model_kind};
use marsloc_core::netconfig::Comparison;
use marsloc_core::shard::Shard;
use std::path::PathBuf;

/// Arguments of `marsloc embed`.
#[derive(Debug, Args)]
pub struct EmbedArgs {
    /// The orbital DEM.
    #[arg(long, required_unless_present = "merge")]
    pub dem: Option<PathBuf>,
    /// Model directory (a Siamese or a dense model).
    #[arg(long, required_unless_present = "merge")]
    pub model: Option<PathBuf>,
    /// Candidates every this many cells (Siamese models only).
    #[arg(long, default_value_t = 1)]
    pub stride: usize,
    /// How values are stored: f16 (2 bytes a value), or for a dense model
    /// i8 (1 byte, with a scale per channel and 64-cell tile; a score
    /// moves by at most sqrt(channels)/254, 0.016 for 16 channels).
    #[arg(long, default_value = "f16")]
    pub precision: String,
    /// A Siamese model's embeddings projected onto the N-dimensional
    /// principal subspace of the map's own embeddings, N + 1 values a
    /// candidate instead of the branch's 1,280 or more (Euclidean models
    /// only; the distance is estimated, see the README for its cost).
    #[arg(long, value_name = "N")]
    pub dims: Option<usize>,
    /// Build only the I-th (from 0) of N shares of a dense model's cache
    /// (contiguous rows of tiles), into OUTPUT.part-I-of-N; `--merge` then
    /// joins the parts. Without it, a Slurm job array
    /// (SLURM_ARRAY_TASK_ID) or a Kubernetes indexed job
    /// (JOB_COMPLETION_INDEX with --shards) picks the shard; `--shard 0/1`
    /// builds the whole cache inside such a job.
    #[arg(long)]
    pub shard: Option<String>,
    /// The number of shards, for a Kubernetes indexed job (its completions).
    #[arg(long)]
    pub shards: Option<usize>,
    /// Join the part files OUTPUT.part-I-of-N, written by every shard of
    /// one build, into OUTPUT: the file one unsharded run writes.
    #[arg(long, conflicts_with_all = ["dem", "model", "shard", "shards", "precision", "stride", "dims"])]
    pub merge: bool,
    /// Output file (.emb for a Siamese model, .desc for a dense one).
    #[arg(short, long)]
    pub output: PathBuf,
}

fn megabytes(bytes: u64) -> String {
    if bytes >= 1 << 30 {
        format!("{:.2} GB", bytes as f64 / 1e9)
    } else {
        format!("{:.1} MB", bytes as f64 / 1e6)
    }
}

/// "1 thread" or "N threads": what the embedding runs on.
fn threads() -> String {
    match rayon::current_num_threads() {
        1 => "1 thread".to_string(),
        n => format!("{n} threads"),
    }
}

/// A bar of `{what} [...] pos/len elapsed ETA`, length set by the caller
/// (hidden when stderr is not a terminal, as indicatif does).
pub(super) fn progress_bar(what: &str) -> ProgressBar {
    let bar = ProgressBar::new(1);
    bar.set_style(
        ProgressStyle::with_template(&format!(
            "{what} [{{bar:30}}] {{pos}}/{{len}} {{elapsed}} ETA {{eta}}"
        ))
        .expect("template"),
    );
    bar
}

/// `marsloc embed`.
pub fn run_embed(args: EmbedArgs) -> Result<()> {
    let started = std::time::Instant::now();
    if args.merge {
        check_output(&args.output, &[])?;
        let (h, parts) = DescriptorMap::merge(&args.output)?;
        let bytes = std::fs::metadata(&args.output)?.len();
        println!(
            "wrote {} ({} x {} cells, {} channels as {}, {}) from {} parts in {:.1} s; \
             the parts may now be removed",
            args.output.display(),
            h.width,
            h.height,
            h.descriptor,
            h.precision,
            megabytes(bytes),
            parts.len(),
            started.elapsed().as_secs_f64()
        );
        return Ok(());
    }
    let (Some(dem_path), Some(model_dir)) = (args.dem.as_deref(), args.model.as_deref()) else {
        bail!("--dem and --model are needed unless --merge is given");
    };
    let precision: Precision = args.precision.parse()?;
    let dense = model_kind(model_dir)? == DENSE_KIND;
    let (shard, from) = Shard::resolve(args.shard.as_deref(), args.shards)?;
    if dense && args.stride != 1 {
        bail!("--stride: a dense model's descriptors are per cell (stride 1)");
    }
    if !dense && precision != Precision::F16 {
        bail!(
            "--precision: a Siamese model's embedding cache is stored as f16 (i8 is for dense models)"
        );
    }
    if dense && args.dims.is_some() {
        bail!(
            "--dims: a dense model's descriptors are already short; it projects Siamese embeddings only"
        );
    }
    if !dense && !shard.is_whole() {
        bail!(
            "--shard: only a dense model's descriptor cache is built in shards; \
             run a Siamese model's embed whole (--shard 0/1 inside a job array)"
        );
    }
    let out = if shard.is_whole() {
        args.output.clone()
    } else {
        shard.part_path(&args.output)
    };
    check_output(&out, &[dem_path])?;
    if let Some(from) = from {
        eprintln!("{from}; --shard 0/1 builds the whole cache");
    }
    // A Siamese model and its --dims are checked before the DEM is read.
    let engine = if dense {
        None
    } else {
        let engine = Engine::load(model_dir)?;
        let dim = engine.embedding_len(Side::Global);
        match args.dims {
            Some(d) if d == 0 || d >= dim => {
                bail!("--dims {d}: must be within 1..{dim} (the model's embedding length)")
            }
            Some(_) if engine.config().comparison != Comparison::Euclidean => bail!(
                "--dims: {} compares embeddings {}; a projection keeps Euclidean distances only",
                model_dir.display(),
                engine.config().comparison.how()
            ),
            _ => Some(engine),
        }
    };
    let dem = read(dem_path)?;
    let name = dem_path
        .file_name()
        .map(|s| s.to_string_lossy().into_owned())
        .unwrap_or_default();
    if dense {
        let model = DenseModel::load(model_dir)?;
        let plan = DescriptorMap::plan(&model, &dem, &name, precision, shard, &args.output)?;
        let h = &plan.header;
        let total_rows = h.tiles().1;
        eprintln!(
            "building {}: {} x {} cells, {} channels as {}, rows of {TILE}-cell tiles {}..{} \
             of {total_rows}, {} on {}",
            plan.path.display(),
            h.width,
            h.height,
            h.descriptor,
            precision,
            plan.tile_rows.start,
            plan.tile_rows.end,
            megabytes(plan.bytes),
            threads()
        );
        let bar = progress_bar("embedding rows of tiles");
        DescriptorMap::build(&model, &dem, &plan, |d, t| {
            bar.set_length(t as u64);
            bar.set_position(d as u64);
        })?;
        bar.finish_and_clear();
        println!(
            "wrote {} ({} x {} cells, {} channels as {precision}, {}, {:.1} s)",
            plan.path.display(),
            h.width,
            (plan.tile_rows.end * TILE).min(h.height) - plan.tile_rows.start * TILE,
            h.descriptor,
            megabytes(plan.bytes),
            started.elapsed().as_secs_f64()
        );
        if !shard.is_whole() {
            println!(
                "shard {}/{}: when every shard has run, `marsloc embed --merge -o {}` joins the parts",
                shard.index,
                shard.count,
                args.output.display()
            );
        }
        return Ok(());
    }
    let mut engine = engine.expect("loaded above for a Siamese model");
    let (cols, rows) = EmbeddingMap::grid(&dem, args.stride);
    let dim = engine.embedding_len(Side::Global);
    let width = args.dims.map_or(dim, |d| d + 1);
    let lead = args.dims.map_or(0, |d| 4 * dim * (d + 1));
    eprintln!(
        "building {}: {cols} x {rows} candidates, {width} f16 values each, {} on {}",
        args.output.display(),
        megabytes((cols * rows * width * 2 + lead) as u64),
        threads()
    );
    let bar = progress_bar("embedding rows");
    let map = EmbeddingMap::compute(&mut engine, &dem, &name, args.stride, |d, t| {
        bar.set_length(t as u64);
        bar.set_position(d as u64);
    })?;
    bar.finish_and_clear();
    if args.dims.is_some() {
        eprintln!("fitting the projection");
    }
    let map = map.compacted(precision, args.dims, engine.config())?;
    map.save(&args.output)?;
    let h = &map.header;
    println!(
        "wrote {} ({} x {} candidates every {} m, {} values each as f16{}, {}, {:.1} s)",
        args.output.display(),
        h.cols,
        h.rows,
        h.stride_m,
        map.width(),
        h.dims
            .map(|d| format!(", projected from {dim} to {d} + 1"))
            .unwrap_or_default(),
        megabytes(std::fs::metadata(&args.output)?.len()),
        started.elapsed().as_secs_f64()
    );
    Ok(())
}
