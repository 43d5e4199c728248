//! `marsloc tune` and `marsloc resources`: hyperparameter search (thesis
//! section 4.2) and resource tables (section 4.4).

use anyhow::{Context, Result};
use clap::Args;
use indicatif::{ProgressBar, ProgressStyle};
use marsloc_core::io::write_atomic;
use marsloc_core::plot::{self, ChartStyle, Series};
use marsloc_core::shard::Shard;
use marsloc_nn::resources;
use marsloc_nn::train::TrainOptions;
use marsloc_nn::tune::{Grid, TuneMode, tune};
use std::path::PathBuf;

/// Arguments of `marsloc tune`.
#[derive(Debug, Args)]
#[command(
    after_long_help = "A grid file is a training config (see `marsloc train --help`) in which \
any field may be a list of values; top-level `repeats` (runs per combination, default 1), `sample` \
(0: every combination, N: a seeded random sample of N) and `budget_minutes` (no run starts after it; \
0: no limit) steer the search. Example:\n\n  repeats = 2\n  [model]\n  input = [\"symconv\", \"conv\"]\n  \
[train]\n  learning_rate = [1e-3, 1e-4]\n\nThe output directory gets runs/NNN-rR (ordinary run \
directories), results.csv, results.md and boxplot_<field>.png per varied field (thesis figure 4.5). \
Running the same command again resumes: finished runs are kept, an interrupted one resumes.\n\n\
On a cluster, `--shard I/N` (or a Slurm array task, or a Kubernetes indexed job with --shards) \
trains the I-th of N contiguous shares of the runs into the shared OUT/runs, and `tune --merge` \
with the same --grid and -o writes the results once all have finished \
(examples/slurm/tune.sbatch)."
)]
pub struct TuneArgs {
    /// The grid (TOML).
    #[arg(long)]
    pub grid: PathBuf,
    /// Output directory (`--out` is the old spelling).
    #[arg(short, long = "output", alias = "out")]
    pub out: PathBuf,
    /// Seed of the random sample (with `sample = N`).
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Train only the I-th (from 0) of N equal, contiguous shares of the
    /// grid's runs (into the same OUT/runs, which every shard must see);
    /// `--merge` then writes the results. Without it, a Slurm job array
    /// (SLURM_ARRAY_TASK_ID) or a Kubernetes indexed job
    /// (JOB_COMPLETION_INDEX with --shards) picks the shard; `--shard 0/1`
    /// runs the whole search inside such a job.
    #[arg(long)]
    pub shard: Option<String>,
    /// The number of shards, for a Kubernetes indexed job (its completions).
    #[arg(long)]
    pub shards: Option<usize>,
    /// Train nothing: once every shard's runs have finished, write
    /// results.csv, results.md and the box plots one unsharded search
    /// writes (refused, naming the unfinished runs, before that).
    #[arg(long, conflicts_with_all = ["shard", "shards"])]
    pub merge: bool,
}

/// `marsloc tune`.
pub fn run_tune(args: TuneArgs) -> Result<()> {
    let text =
        std::fs::read_to_string(&args.grid).with_context(|| format!("{}", args.grid.display()))?;
    let grid = Grid::from_toml(&text).with_context(|| format!("{}", args.grid.display()))?;
    let opts = TrainOptions {
        quiet: true,
        command: std::env::args().collect::<Vec<_>>().join(" "),
        ..TrainOptions::default()
    };
    let mode = if args.merge {
        TuneMode::Merge
    } else {
        let (shard, from) = Shard::resolve(args.shard.as_deref(), args.shards)?;
        if let Some(from) = from {
            eprintln!("{from}; --shard 0/1 runs the whole search");
        }
        TuneMode::Train(shard)
    };
    let outcome = tune(&grid, &args.out, args.seed, &opts, mode, |line| {
        eprintln!("{line}")
    })?;
    if let TuneMode::Train(shard) = mode
        && !shard.is_whole()
    {
        println!(
            "shard {}/{}: {} runs ({} read back from earlier, {} skipped by the budget) in {}; \
             when every shard has run, `marsloc tune --merge --grid {} -o {}` writes the results",
            shard.index,
            shard.count,
            outcome.runs.len(),
            outcome.reused,
            outcome.skipped,
            args.out.join("runs").display(),
            args.grid.display(),
            args.out.display()
        );
        return Ok(());
    }
    print!(
        "{}",
        std::fs::read_to_string(args.out.join("results.md")).unwrap_or_default()
    );
    println!(
        "{} runs ({} read back from earlier, {} skipped by the budget); results in {}",
        outcome.runs.len(),
        outcome.reused,
        outcome.skipped,
        args.out.display()
    );
    Ok(())
}

/// Arguments of `marsloc resources`.
#[derive(Debug, Args)]
pub struct ResourcesArgs {
    /// Width multipliers (thesis: 1.4,1.0,0.75,0.5,0.35).
    #[arg(long, value_delimiter = ',', default_values_t = [1.4, 1.0, 0.75, 0.5, 0.35])]
    pub alphas: Vec<f64>,
    /// Dense layer sizes (thesis: 1000,500,100,50,0).
    #[arg(long, value_delimiter = ',', default_values_t = [1000, 500, 100, 50, 0])]
    pub layer_sizes: Vec<usize>,
    /// Input side, cells.
    #[arg(long, default_value_t = 80)]
    pub input: usize,
    /// Timed predictions per model (the median is reported).
    #[arg(long, default_value_t = 100)]
    pub repeats: usize,
    /// Directory for resources.md, resources.csv and latency.png.
    #[arg(short, long)]
    pub output: Option<PathBuf>,
}

/// `marsloc resources`.
/// The latency is measured on `threads` threads (`--threads`; default 1, the
/// thesis's one core).
pub fn run_resources(args: ResourcesArgs, threads: Option<usize>) -> Result<()> {
    let threads = threads.unwrap_or(1);
    super::set_threads(Some(threads))?;
    let device = marsloc_nn::device::select("flex")?;
    let bar = ProgressBar::new((args.alphas.len() * args.layer_sizes.len()) as u64);
    bar.set_style(
        ProgressStyle::with_template("measuring [{bar:30}] {pos}/{len} ETA {eta}")
            .expect("template"),
    );
    let rows = resources::measure(
        &args.alphas,
        &args.layer_sizes,
        args.input,
        args.repeats,
        &device,
        |i, _| bar.set_position(i as u64),
    )?;
    bar.finish_and_clear();
    let md = format!(
        "Input {0} x {0}, latency on {1} thread(s), burn-flex, median of {2}.\n\n{3}",
        args.input,
        threads,
        args.repeats,
        resources::markdown(&rows, &args.alphas, &args.layer_sizes)
    );
    print!("{md}");
    if let Some(dir) = &args.output {
        std::fs::create_dir_all(dir).with_context(|| format!("{}", dir.display()))?;
        write_atomic(dir.join("resources.md"), md.as_bytes())?;
        write_atomic(dir.join("resources.csv"), resources::csv(&rows).as_bytes())?;
        let series: Vec<Series> = args
            .alphas
            .iter()
            .map(|&a| Series {
                name: format!("alpha {a}"),
                points: rows
                    .iter()
                    .filter(|r| r.alpha == a)
                    .map(|r| (r.params as f64 / 1e6, r.latency_ms))
                    .collect(),
            })
            .collect();
        let style = ChartStyle::new(
            "latency against parameters",
            "parameters of one branch (millions)",
            "latency (ms)",
        );
        plot::save(
            &plot::scatter(&style, &series, false)?,
            dir.join("latency.png"),
        )?;
    }
    Ok(())
}
