//! `marsloc evaluate`: localize many simulated local maps (or a rover log's
//! recorded ones) with each method and report errors, rejects and timings
//! ([`marsloc_core::eval`] does the work; this verb reads the flags, makes
//! the cases and shows progress).

use super::methods::{AcceptanceArgs, Method, Models, SearchArgs, matcher, method_parser, read};
use anyhow::{Context, Result, bail};
use clap::Args;
use indicatif::{ProgressBar, ProgressStyle};
use marsloc_core::Raster;
use marsloc_core::eval::{
    Case, ReportSetup, evaluate, log_cases, merge_parts, orbital_map, sim_config_from_toml,
    simulate_cases, write_part, write_report,
};
use marsloc_core::io::rover_log::{MAX_GLOBAL_NAN, MAX_LOCAL_NAN};
use marsloc_core::localize::Acceptance;
use marsloc_core::matching::Matcher;
use marsloc_core::search::Search;
use marsloc_core::shard::Shard;
use marsloc_core::sim::pairs::SimConfig;
use std::path::{Path, PathBuf};

/// Arguments of `marsloc evaluate`.
#[derive(Debug, Args)]
pub struct EvaluateArgs {
    /// The orbital DEM to simulate rover local maps on.
    #[arg(long, required_unless_present_any = ["log", "merge"], conflicts_with = "log")]
    pub dem: Option<PathBuf>,
    /// A rover-log directory (`marsloc sim traverse`, format
    /// marsloc-rover-log/1) instead: each pose's recorded local map is
    /// localized around its recorded (drifted) position and scored against
    /// its true position; the log's global.tif is the orbital map.
    #[arg(long)]
    pub log: Option<PathBuf>,
    /// Model directory for the nn method (or for dense, when nn is not evaluated).
    #[arg(long)]
    pub model: Option<PathBuf>,
    /// Model directory for the dense method, when nn is evaluated beside it.
    #[arg(long)]
    pub dense_model: Option<PathBuf>,
    /// The cache made by `marsloc embed` on this DEM with the model of nn
    /// or dense (used by the method whose cache it is).
    #[arg(long)]
    pub embeddings: Option<PathBuf>,
    /// Simulated local maps (with --log: at most this many poses).
    #[arg(long, default_value_t = 100)]
    pub count: usize,
    /// Methods, comma-separated (dense and nn need --model).
    #[arg(long, value_parser = method_parser(), value_delimiter = ',', default_value = "ncc,census")]
    pub methods: Vec<Method>,
    #[command(flatten)]
    pub search: SearchArgs,
    #[command(flatten)]
    pub acceptance: AcceptanceArgs,
    /// Side of the search window, metres (default: 100 cells of the DEM).
    #[arg(long)]
    pub window: Option<f64>,
    /// Seed of poses and local maps.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Simulation settings for the local maps: a TOML of the fields at the
    /// top level or under [sim] (map_length_m, resolution_m,
    /// global_resolution_m, max_nan, noise_m, noise_feature_m,
    /// perspective_scale, occlusion, mast_height_m, max_range_m; any other
    /// is an error). Local maps are simulated at resolution_m and the DEM
    /// is resampled once to global_resolution_m when that differs; each
    /// method resamples the local map to the cells it needs. Default: the
    /// thesis's, 80 x 80 cells at the DEM's own resolution.
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// Do the I-th (from 0) of N equal parts of the cases and write
    /// OUTPUT/evaluation-part-I-of-N.json (and the heatmaps of the cases
    /// it holds); `--merge` then writes the report. Without it, a Slurm
    /// array task (SLURM_ARRAY_TASK_ID, _MIN, _COUNT) or a Kubernetes
    /// indexed job (JOB_COMPLETION_INDEX with --shards) picks the shard;
    /// `--shard 0/1` runs the whole evaluation inside such a job.
    #[arg(long, value_name = "I/N")]
    pub shard: Option<String>,
    /// The number of shards, for a Kubernetes indexed job (its completions).
    #[arg(long, value_name = "N")]
    pub shards: Option<usize>,
    /// Assemble the part files in OUTPUT, written by every shard of one
    /// evaluation, into the report one unsharded run writes.
    #[arg(long, conflicts_with_all = ["dem", "log", "shard", "shards", "model", "dense_model", "embeddings", "config", "min_score", "accept_window_edge", "min_feature_fraction"])]
    pub merge: bool,
    /// Report directory (report.md, report.json, plots).
    #[arg(short, long)]
    pub output: PathBuf,
}

/// `marsloc evaluate`.
pub fn run_evaluate(args: EvaluateArgs) -> Result<()> {
    if args.merge {
        let md = merge_parts(&args.output)?;
        print!("{md}");
        return Ok(());
    }
    if args.count == 0 {
        bail!("--count must be at least 1");
    }
    let (shard, from) = Shard::resolve(args.shard.as_deref(), args.shards)?;
    if let Some(from) = from {
        eprintln!("{from}; --shard 0/1 runs the whole evaluation");
    }
    let search = args.search.search(args.seed)?;
    let acceptance = args.acceptance.acceptance()?;
    let models = Models::of(
        args.model.as_deref(),
        args.dense_model.as_deref(),
        args.embeddings.as_deref(),
    );
    models.check_caches(&args.methods)?;
    models.check_search(&args.methods, &search)?;
    // The orbital map, its name in the report, the cases, what they are and
    // the simulation that made them.
    let (dem, name, cases, described, window, sim) = if let Some(dir) = &args.log {
        let log = marsloc_core::io::rover_log::RoverLog::load(dir)?;
        let cases = log_cases(&log, args.count)?;
        if cases.is_empty() {
            bail!(
                "{}: no pose has both a true position (true_x, true_y in poses.csv) and maps that \
                 pass the filters (local map at most {} % NaN, global patch at most {} % NaN)",
                dir.display(),
                MAX_LOCAL_NAN * 100.0,
                MAX_GLOBAL_NAN * 100.0
            );
        }
        let window = args.window.unwrap_or(100.0 * log.global.resolution_m());
        let described = format!(
            "{} recorded local maps of the rover log (their own noise and occlusion), each \
             localized around its recorded position and scored against its true position",
            cases.len()
        );
        let name = format!("{} (rover log)", dir.display());
        (log.global, name, cases, described, window, None)
    } else {
        let dem_path = args.dem.as_deref().context("--dem or --log is needed")?;
        let dem = read(dem_path)?;
        let sim: SimConfig = match &args.config {
            Some(p) => sim_config_from_toml(
                &std::fs::read_to_string(p).with_context(|| format!("{}", p.display()))?,
            )
            .with_context(|| format!("{}", p.display()))?,
            None => SimConfig::for_dem(&dem),
        };
        let orbital_res = sim.global_resolution_m.unwrap_or(dem.resolution_m());
        let window = args.window.unwrap_or(100.0 * orbital_res);
        let cases = simulate_cases(&dem, &sim, args.count, window, args.seed)?;
        let dem = orbital_map(dem, &sim)?;
        let name = dem_path
            .file_name()
            .map(|s| s.to_string_lossy().into_owned())
            .unwrap_or_default();
        (
            dem,
            name,
            cases,
            marsloc_core::eval::simulated_description(&sim, args.count),
            window,
            Some(sim),
        )
    };
    let report = evaluate_methods(
        &dem,
        &name,
        &cases,
        &described,
        sim.as_ref(),
        &args.methods,
        &models,
        &search,
        &acceptance,
        window,
        args.seed,
        shard,
        &args.output,
    )?;
    print!("{report}");
    Ok(())
}

/// How many cases per method keep their score map for a heatmap.
const HEATMAPS_PER_METHOD: usize = 3;

/// Localizes every case of `shard` with every method (a progress bar on
/// stderr), writes the report into `out` (a part file when `shard` is not
/// the whole) and returns its Markdown (a line for a part); `described`
/// says in a sentence what the cases are, `sim` what simulated them,
/// `acceptance` which fixes are trusted.
#[allow(clippy::too_many_arguments)]
pub fn evaluate_methods(
    dem: &Raster,
    dem_name: &str,
    cases: &[Case],
    described: &str,
    sim: Option<&SimConfig>,
    methods: &[Method],
    models: &Models,
    search: &Search,
    acceptance: &Acceptance,
    window: f64,
    seed: u64,
    shard: Shard,
    out: &Path,
) -> Result<String> {
    let range = shard.range(cases.len());
    let mine = &cases[range.clone()];
    if mine.is_empty() {
        bail!(
            "shard {}/{} holds none of the {} cases: use at most {} shards",
            shard.index,
            shard.count,
            cases.len(),
            cases.len()
        );
    }
    let matchers: Vec<Box<dyn Matcher>> = methods
        .iter()
        .map(|&m| matcher(m, models, dem))
        .collect::<marsloc_core::Result<_>>()?;
    let setup = ReportSetup {
        acceptance: *acceptance,
        ..ReportSetup::new(
            dem_name,
            described,
            *search,
            window,
            seed,
            sim,
            models.infos(methods)?,
        )?
    };
    // The directory is made when the report is written, so a failure
    // on the way leaves nothing.
    marsloc_core::io::check_output_dir(out)?;
    let bar = ProgressBar::new((mine.len() * matchers.len()) as u64);
    bar.set_style(
        ProgressStyle::with_template("localizing [{bar:30}] {pos}/{len} {msg} ETA {eta}")
            .expect("template"),
    );
    let refs: Vec<&dyn Matcher> = matchers.iter().map(|m| m.as_ref()).collect();
    // Each case's search is seeded by its number in the whole evaluation,
    // so a shard's fixes are the unsharded run's.
    let mut result = evaluate(
        dem,
        mine,
        &refs,
        search,
        window,
        seed + range.start as u64,
        &setup.acceptance,
        HEATMAPS_PER_METHOD.saturating_sub(range.start),
        |name| {
            bar.set_message(name.to_string());
            bar.inc(1);
            Ok(())
        },
    )?;
    bar.finish_and_clear();
    if shard.is_whole() {
        return Ok(write_report(out, &result, &setup)?);
    }
    for f in &mut result.fixes {
        f.case += range.start;
    }
    for k in &mut result.maps {
        k.case += range.start;
    }
    let part = write_part(out, shard, cases.len(), dem.resolution_m(), &result, &setup)?;
    Ok(format!(
        "shard {}/{}: cases {}..{} of {}, {} fixes in {}; when every shard has run, \
         `marsloc evaluate --merge -o {}` writes the report\n",
        shard.index,
        shard.count,
        range.start,
        range.end,
        cases.len(),
        result.fixes.len(),
        part.display(),
        out.display()
    ))
}
