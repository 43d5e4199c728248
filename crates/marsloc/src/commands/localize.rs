//! `marsloc localize`, `marsloc evaluate` and `marsloc demo`: find a rover on
//! the orbital map, measure how well each method does, and show it all on
//! synthesized terrain with no files.

use anyhow::{Context, Result, bail};
use clap::Args;
use indicatif::{ProgressBar, ProgressStyle};
use marsloc_core::Raster;
use marsloc_core::engine::Engine;
use marsloc_core::engine::dense::DenseModel;
use marsloc_core::eval::{Case, simulate_cases};
use marsloc_core::io::{ReadOptions, read_dem, write_atomic};
use marsloc_core::localize::{
    Acceptance, CensusMatcher, Fix, Mark, Matcher, NccMatcher, Search, localize, render_heatmap,
};
use marsloc_core::matching::dense::DenseMatcher;
use marsloc_core::matching::{ScoreMap, YawSearch, score_map_with_yaw};
use marsloc_core::plot::{self, ChartStyle, Series, cdf_points};
use marsloc_core::sim::pairs::SimConfig;
use marsloc_core::sim::terrain::{TerrainConfig, synthesize};
use marsloc_nn::matcher::NetMatcher;
use serde::Serialize;
use std::path::{Path, PathBuf};

/// The trained models a run may use, by method.
#[derive(Debug, Clone, Copy, Default)]
struct Models<'a> {
    /// The thesis's network (`nn`).
    nn: Option<&'a Path>,
    /// The dense matcher (`dense`).
    dense: Option<&'a Path>,
    /// The nn method's global-embedding cache.
    embeddings: Option<&'a Path>,
}

impl<'a> Models<'a> {
    /// From a verb's flags: `--model` serves whichever learned method is
    /// asked for, `--dense-model` the dense one when both are.
    fn of(model: Option<&'a Path>, dense: Option<&'a Path>, embeddings: Option<&'a Path>) -> Self {
        Self {
            nn: model,
            dense: dense.or(model),
            embeddings,
        }
    }
}

/// Which matcher.
fn matcher(method: &str, models: &Models) -> Result<Box<dyn Matcher>> {
    Ok(match method {
        "ncc" => Box::new(NccMatcher),
        "census" => Box::new(CensusMatcher),
        "nn" => {
            let Some(m) = models.nn else {
                bail!("--method nn needs --model DIR (a directory written by marsloc train)");
            };
            let mut m = NetMatcher::new(Engine::load(m)?);
            if let Some(e) = models.embeddings {
                m = m.with_cache(marsloc_nn::embed::EmbeddingMap::load(e)?, e)?;
            }
            Box::new(m)
        }
        "dense" => {
            let Some(m) = models.dense else {
                bail!(
                    "--method dense needs --model DIR (or --dense-model DIR): a dense model written by marsloc train"
                );
            };
            Box::new(DenseMatcher::new(DenseModel::load(m)?))
        }
        other => bail!("unknown method \"{other}\"; use dense, nn, ncc or census"),
    })
}

fn parse_xy(s: &str) -> Result<(f64, f64)> {
    let (a, b) = s.split_once(',').context("expected X,Y")?;
    Ok((
        a.trim().parse().context("X")?,
        b.trim().parse().context("Y")?,
    ))
}

fn search_of(name: &str, seed: u64) -> Result<Search> {
    Ok(match name {
        "full" => Search::Full,
        "coarse" => Search::CoarseToFine { step_cells: 4 },
        "particles" => Search::Particles {
            particles: 200,
            iterations: 6,
            seed,
        },
        other => bail!("unknown search \"{other}\"; use full, coarse or particles"),
    })
}

/// Arguments of `marsloc localize`.
#[derive(Debug, Args)]
pub struct LocalizeArgs {
    /// The orbital DEM.
    #[arg(long)]
    pub global: PathBuf,
    /// The rover's local map (any DEM format; NaN or no-data where unseen), at the orbital resolution.
    #[arg(long)]
    pub local: PathBuf,
    /// Prior position X,Y in the orbital map's world coordinates (metres).
    #[arg(long, allow_hyphen_values = true)]
    pub prior: String,
    /// Side of the square search window around the prior, metres.
    #[arg(long, default_value_t = 100.0)]
    pub window: f64,
    /// Matcher: dense (the learned dense matcher, needs --model), nn (the
    /// thesis's network, needs --model), ncc (GA SLAM) or census.
    #[arg(long, default_value = "ncc")]
    pub method: String,
    /// Model directory for --method nn or dense.
    #[arg(long)]
    pub model: Option<PathBuf>,
    /// Global embeddings made by `marsloc embed` with the same model (nn only).
    #[arg(long)]
    pub embeddings: Option<PathBuf>,
    /// Search: full (every cell), coarse (coarse-to-fine) or particles (particle filter).
    #[arg(long, default_value = "full")]
    pub search: String,
    /// Yaw search: largest rotation tried either way, degrees (full search only; 0: none).
    #[arg(long, default_value_t = 0.0)]
    pub yaw_range: f64,
    /// Yaw search step, degrees.
    #[arg(long, default_value_t = 2.0)]
    pub yaw_step: f64,
    /// Lowest best score to accept.
    #[arg(long, default_value_t = Acceptance::default().min_score)]
    pub min_score: f32,
    /// The true position X,Y, when known: marked on the heatmap, error reported.
    #[arg(long, allow_hyphen_values = true)]
    pub truth: Option<String>,
    /// Write the score map as a heatmap PNG (full search).
    #[arg(long)]
    pub heatmap: Option<PathBuf>,
    /// Print the fix as JSON.
    #[arg(long)]
    pub json: bool,
}

fn read(p: &Path) -> Result<Raster> {
    Ok(read_dem(p, &ReadOptions::default())
        .with_context(|| format!("{}", p.display()))?
        .raster)
}

/// Runs one fix with an optional yaw search; returns the fix and the score map.
#[allow(clippy::too_many_arguments)]
fn run_fix(
    m: &dyn Matcher,
    local: &Raster,
    global: &Raster,
    prior: (f64, f64),
    window: f64,
    search: Search,
    yaw: Option<YawSearch>,
    acceptance: &Acceptance,
) -> Result<(Fix, Option<ScoreMap>)> {
    match (yaw, search) {
        (Some(y), Search::Full) => {
            // Score every rotation, keep the best per candidate, then accept as usual.
            let started = std::time::Instant::now();
            let (fix0, _) = localize(m, local, global, prior, window, search, acceptance)?;
            if fix0
                .reason
                .as_deref()
                .is_some_and(|r| r.starts_with("too little relief"))
            {
                return Ok((fix0, None));
            }
            let (map, _angles) =
                score_map_with_yaw(local, &y, |l| m.score_map(l, global, prior, window))?;
            let (i, j, s) = map.best();
            let (x, yy) = map.position(i, j);
            let d = map.distinctiveness(acceptance.peak_radius_m);
            let (col, row) = global.world_to_pixel(x, yy);
            let reason = if s.is_nan() || s < acceptance.min_score {
                Some(format!(
                    "best score {s:.3} is under the acceptance threshold {}",
                    acceptance.min_score
                ))
            } else if d < acceptance.min_distinctiveness {
                Some(format!("the best peak stands out by only {d:.3}"))
            } else {
                None
            };
            let n = map.scores.len() * y.angles()?.len();
            Ok((
                Fix {
                    method: m.name().to_string(),
                    x,
                    y: yy,
                    col,
                    row,
                    score: s,
                    distinctiveness: d,
                    confidence: None,
                    accepted: reason.is_none(),
                    reason,
                    evaluations: n,
                    search_ms: started.elapsed().as_secs_f64() * 1e3,
                },
                Some(map),
            ))
        }
        _ => Ok(localize(
            m, local, global, prior, window, search, acceptance,
        )?),
    }
}

fn heatmap(
    map: &ScoreMap,
    fix: &Fix,
    truth: Option<(f64, f64)>,
    title: &str,
    path: &Path,
) -> Result<()> {
    let mut marks = vec![Mark {
        label: format!("found ({})", fix.method),
        at: (fix.x, fix.y),
        color: [230, 30, 30],
    }];
    if let Some(t) = truth {
        marks.push(Mark {
            label: "true".into(),
            at: t,
            color: [255, 255, 255],
        });
    }
    marks.push(Mark {
        label: "prior".into(),
        at: map.prior,
        color: [255, 160, 0],
    });
    render_heatmap(map, &marks, title)?.save_png(path)?;
    Ok(())
}

/// `marsloc localize`.
pub fn run_localize(args: LocalizeArgs) -> Result<()> {
    let global = read(&args.global)?;
    let local = read(&args.local)?;
    let prior = parse_xy(&args.prior).context("--prior")?;
    let truth = args
        .truth
        .as_deref()
        .map(parse_xy)
        .transpose()
        .context("--truth")?;
    let m = matcher(
        &args.method,
        &Models::of(args.model.as_deref(), None, args.embeddings.as_deref()),
    )?;
    let acceptance = Acceptance {
        min_score: args.min_score,
        ..Acceptance::default()
    };
    let yaw = (args.yaw_range > 0.0).then_some(YawSearch {
        range_deg: args.yaw_range,
        step_deg: args.yaw_step,
    });
    let search = search_of(&args.search, 0)?;
    let (fix, map) = run_fix(
        m.as_ref(),
        &local,
        &global,
        prior,
        args.window,
        search,
        yaw,
        &acceptance,
    )
    .with_context(|| format!("{}", args.local.display()))?;
    if let (Some(p), Some(map)) = (&args.heatmap, &map) {
        heatmap(map, &fix, truth, &format!("{} score map", fix.method), p)?;
    }
    let error = truth.map(|t| (fix.x - t.0).hypot(fix.y - t.1));
    if args.json {
        let mut v = serde_json::to_value(&fix)?;
        if let Some(e) = error {
            v["error_m"] = serde_json::json!(e);
        }
        println!("{}", serde_json::to_string_pretty(&v)?);
    } else {
        println!(
            "{}: ({:.2}, {:.2}), score {:.3}, distinctiveness {:.3}{}, {} ({} candidates, {:.1} ms){}",
            fix.method,
            fix.x,
            fix.y,
            fix.score,
            fix.distinctiveness,
            fix.confidence
                .map(|c| format!(", confidence {c:.3}"))
                .unwrap_or_default(),
            if fix.accepted {
                "accepted".to_string()
            } else {
                format!("rejected: {}", fix.reason.clone().unwrap_or_default())
            },
            fix.evaluations,
            fix.search_ms,
            error
                .map(|e| format!(", error {e:.2} m"))
                .unwrap_or_default()
        );
    }
    Ok(())
}

/// Arguments of `marsloc embed`.
#[derive(Debug, Args)]
pub struct EmbedArgs {
    /// The orbital DEM.
    #[arg(long)]
    pub dem: PathBuf,
    /// Model directory.
    #[arg(long)]
    pub model: PathBuf,
    /// Candidates every this many cells.
    #[arg(long, default_value_t = 1)]
    pub stride: usize,
    /// Output file (.emb).
    #[arg(short, long)]
    pub output: PathBuf,
}

/// `marsloc embed`.
pub fn run_embed(args: EmbedArgs) -> Result<()> {
    let dem = read(&args.dem)?;
    let mut engine = Engine::load(&args.model)?;
    let bar = ProgressBar::new(1);
    bar.set_style(
        ProgressStyle::with_template("embedding rows [{bar:30}] {pos}/{len} ETA {eta}")
            .expect("template"),
    );
    let started = std::time::Instant::now();
    let name = args
        .dem
        .file_name()
        .map(|s| s.to_string_lossy().into_owned())
        .unwrap_or_default();
    let map =
        marsloc_nn::embed::EmbeddingMap::compute(&mut engine, &dem, &name, args.stride, |d, t| {
            bar.set_length(t as u64);
            bar.set_position(d as u64);
        })?;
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

/// Arguments of `marsloc evaluate`.
#[derive(Debug, Args)]
pub struct EvaluateArgs {
    /// The orbital DEM to simulate rover local maps on.
    #[arg(long, required_unless_present = "log", conflicts_with = "log")]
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
    /// Global embeddings made by `marsloc embed` on this DEM with --model (nn only).
    #[arg(long)]
    pub embeddings: Option<PathBuf>,
    /// Simulated local maps (with --log: at most this many poses).
    #[arg(long, default_value_t = 100)]
    pub count: usize,
    /// Methods, comma-separated: nn, ncc, census.
    #[arg(long, value_delimiter = ',', default_value = "ncc,census")]
    pub methods: Vec<String>,
    /// Search: full, coarse or particles.
    #[arg(long, default_value = "full")]
    pub search: String,
    /// Side of the search window, metres (default: 100 cells of the DEM).
    #[arg(long)]
    pub window: Option<f64>,
    /// Seed of poses and local maps.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Simulation settings (SimConfig TOML) for the local maps (default: the
    /// thesis's, 80 x 80 cells at the DEM's own resolution).
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// Report directory (report.md, report.json, plots).
    #[arg(short, long)]
    pub output: PathBuf,
}

/// Per-method summary.
#[derive(Debug, Clone, Serialize)]
pub struct MethodSummary {
    /// Method name.
    pub method: String,
    /// Fixes.
    pub fixes: usize,
    /// Median error, metres.
    pub median_m: f64,
    /// 90th percentile error, metres.
    pub p90_m: f64,
    /// Fraction within 2 m.
    pub within_2m: f64,
    /// Fraction within 5 m.
    pub within_5m: f64,
    /// Median error in orbital cells.
    pub median_cells: f64,
    /// Fraction within 2 orbital cells.
    pub within_2_cells: f64,
    /// Rejected fixes.
    pub rejects: usize,
    /// Accepted fixes more than 5 m off (confident and wrong).
    pub accepted_wrong: usize,
    /// Median time per fix, milliseconds.
    pub median_ms: f64,
    /// Median candidates scored per fix.
    pub evaluations: usize,
}

fn quantile(v: &[f64], q: f64) -> f64 {
    let mut s: Vec<f64> = v.iter().copied().filter(|x| x.is_finite()).collect();
    if s.is_empty() {
        return f64::NAN;
    }
    s.sort_by(f64::total_cmp);
    let t = q * (s.len() - 1) as f64;
    let (i, f) = (t.floor() as usize, t.fract());
    s[i] + f * (s[(i + 1).min(s.len() - 1)] - s[i])
}

/// `marsloc evaluate`.
pub fn run_evaluate(args: EvaluateArgs) -> Result<()> {
    // The orbital map, its name in the report, the cases and what they are.
    let (dem, name, cases, described, window) = if let Some(dir) = &args.log {
        let log = marsloc_core::sim::traverse::RoverLog::load(dir)?;
        let cases = log_cases(&log, dir, args.count)?;
        let window = args.window.unwrap_or(100.0 * log.global.resolution_m());
        let described = format!(
            "{} recorded local maps of the rover log (their own noise and occlusion), each \
             localized around its recorded position and scored against its true position",
            cases.len()
        );
        let name = format!("{} (rover log)", dir.display());
        (log.global, name, cases, described, window)
    } else {
        let dem_path = args.dem.as_deref().context("--dem or --log is needed")?;
        let dem = read(dem_path)?;
        let sim: SimConfig = match &args.config {
            Some(p) => SimConfig::from_toml(
                &std::fs::read_to_string(p).with_context(|| format!("{}", p.display()))?,
            )
            .with_context(|| format!("{}", p.display()))?,
            None => {
                let res = dem.resolution_m();
                SimConfig {
                    resolution_m: res,
                    map_length_m: 80.0 * res,
                    ..SimConfig::default()
                }
            }
        };
        let window = args.window.unwrap_or(100.0 * sim.resolution_m);
        if args.count == 0 {
            bail!("--count must be at least 1");
        }
        let cases = simulate_cases(&dem, &sim, args.count, window, args.seed)?;
        let name = dem_path
            .file_name()
            .map(|s| s.to_string_lossy().into_owned())
            .unwrap_or_default();
        (
            dem,
            name,
            cases,
            simulated_description(&sim, args.count),
            window,
        )
    };
    let report = evaluate(
        &dem,
        &name,
        cases,
        &described,
        &args.methods,
        &Models::of(
            args.model.as_deref(),
            args.dense_model.as_deref(),
            args.embeddings.as_deref(),
        ),
        &args.search,
        window,
        args.seed,
        &args.output,
        true,
    )?;
    print!("{report}");
    Ok(())
}

fn simulated_description(sim: &SimConfig, count: usize) -> String {
    format!(
        "{count} simulated local maps ({} m, noise {} m, occlusion {}), true position within \
         the window around the prior",
        sim.map_length_m, sim.noise_m, sim.occlusion
    )
}

/// The poses of a rover log that pass the thesis's filters and have a true
/// position, as cases: recorded local map, truth and prior in map frame.
fn log_cases(
    log: &marsloc_core::sim::traverse::RoverLog,
    dir: &Path,
    count: usize,
) -> Result<Vec<Case>> {
    let res = log.global.resolution_m();
    if (res - log.manifest.local_resolution_m).abs() > 1e-9 {
        bail!(
            "{}: the local maps are {} m per cell and global.tif {res} m; evaluate needs one resolution \
             (resample global.tif with marsloc dem convert --resolution)",
            dir.display(),
            log.manifest.local_resolution_m
        );
    }
    let mut cases = Vec::new();
    for i in log.filtered(0.65, 0.05)? {
        let pose = &log.poses[i];
        let Some((tx, ty)) = pose.truth else {
            continue;
        };
        let (ox, oy) = (log.manifest.offset_x_m, log.manifest.offset_y_m);
        cases.push(Case {
            local: log.local_maps[i].clone(),
            truth: (tx + ox, ty + oy),
            prior: log.map_position(pose),
        });
        if cases.len() == count {
            break;
        }
    }
    if cases.is_empty() {
        bail!(
            "{}: no pose has both a true position (true_x, true_y in poses.csv) and maps that pass the \
             filters (local map at most 65 % NaN, global patch at most 5 % NaN)",
            dir.display()
        );
    }
    Ok(cases)
}

/// Localizes each case with every method, writes report.md, report.json,
/// errors_cdf.png and errors_box.png into `out`, and returns the Markdown
/// report; `described` says in a sentence what the cases are.
#[allow(clippy::too_many_arguments)]
fn evaluate(
    dem: &Raster,
    dem_name: &str,
    cases: Vec<Case>,
    described: &str,
    methods: &[String],
    models: &Models,
    search: &str,
    window: f64,
    seed: u64,
    out: &Path,
    progress: bool,
) -> Result<String> {
    let count = cases.len();
    let matchers: Vec<Box<dyn Matcher>> = methods
        .iter()
        .map(|m| matcher(m, models))
        .collect::<Result<_>>()?;
    std::fs::create_dir_all(out).with_context(|| format!("{}", out.display()))?;
    let bar = if progress {
        ProgressBar::new((cases.len() * matchers.len()) as u64)
    } else {
        ProgressBar::hidden()
    };
    bar.set_style(
        ProgressStyle::with_template("localizing [{bar:30}] {pos}/{len} {msg} ETA {eta}")
            .expect("template"),
    );
    let acceptance = Acceptance::default();
    let mut summaries = Vec::new();
    let mut all_errors = Vec::new();
    let mut per_fix = Vec::new();
    for m in &matchers {
        bar.set_message(m.name().to_string());
        let mut errors = Vec::new();
        let mut times = Vec::new();
        let mut evals = Vec::new();
        let (mut rejects, mut wrong) = (0, 0);
        for (k, c) in cases.iter().enumerate() {
            let (fix, map) = localize(
                m.as_ref(),
                &c.local,
                dem,
                c.prior,
                window,
                search_of(search, seed + k as u64)?,
                &acceptance,
            )?;
            let e = (fix.x - c.truth.0).hypot(fix.y - c.truth.1);
            if !fix.accepted {
                rejects += 1;
            } else if e > 5.0 {
                wrong += 1;
            }
            if k < 3
                && let Some(map) = &map
            {
                heatmap(
                    map,
                    &fix,
                    Some(c.truth),
                    &format!("{} on {dem_name}, case {}", m.name(), k + 1),
                    &out.join(format!("heatmap_{}_{}.png", m.name(), k + 1)),
                )?;
            }
            per_fix.push(serde_json::json!({
                "case": k, "method": m.name(), "true_x": c.truth.0, "true_y": c.truth.1,
                "prior_x": c.prior.0, "prior_y": c.prior.1, "x": fix.x, "y": fix.y,
                "error_m": e, "score": fix.score, "distinctiveness": fix.distinctiveness, "confidence": fix.confidence, "accepted": fix.accepted, "ms": fix.search_ms,
            }));
            errors.push(e);
            times.push(fix.search_ms);
            evals.push(fix.evaluations as f64);
            bar.inc(1);
        }
        let n = errors.len() as f64;
        summaries.push(MethodSummary {
            method: m.name().to_string(),
            fixes: errors.len(),
            median_m: quantile(&errors, 0.5),
            p90_m: quantile(&errors, 0.9),
            within_2m: errors.iter().filter(|&&e| e <= 2.0).count() as f64 / n,
            within_5m: errors.iter().filter(|&&e| e <= 5.0).count() as f64 / n,
            median_cells: quantile(&errors, 0.5) / dem.resolution_m(),
            within_2_cells: errors
                .iter()
                .filter(|&&e| e <= 2.0 * dem.resolution_m())
                .count() as f64
                / n,
            rejects,
            accepted_wrong: wrong,
            median_ms: quantile(&times, 0.5),
            evaluations: quantile(&evals, 0.5) as usize,
        });
        all_errors.push((m.name().to_string(), errors));
    }
    bar.finish_and_clear();
    let mut md = format!(
        "# marsloc evaluation on {dem_name}\n\n{described}; {window} m window, {search} search, seed {seed}.\n\n\
         | method | median error (m) | p90 (m) | within 2 m | within 5 m | median (cells) | within 2 cells | rejected | accepted but > 5 m off | ms per fix | candidates |\n\
         |---|---|---|---|---|---|---|---|---|---|---|\n"
    );
    for s in &summaries {
        md += &format!(
            "| {} | {:.2} | {:.2} | {:.0} % | {:.0} % | {:.2} | {:.0} % | {} | {} | {:.1} | {} |\n",
            s.method,
            s.median_m,
            s.p90_m,
            100.0 * s.within_2m,
            100.0 * s.within_5m,
            s.median_cells,
            100.0 * s.within_2_cells,
            s.rejects,
            s.accepted_wrong,
            s.median_ms,
            s.evaluations
        );
    }
    let cdf: Vec<Series> = all_errors
        .iter()
        .map(|(n, e)| Series {
            name: n.clone(),
            points: cdf_points(e),
        })
        .collect();
    plot::save(
        &plot::lines(
            &ChartStyle::new(
                format!("localization error on {dem_name}"),
                "error (m)",
                "fraction of fixes",
            ),
            &cdf,
        )?,
        out.join("errors_cdf.png"),
    )?;
    let groups: Vec<(String, Vec<f64>)> = all_errors
        .iter()
        .map(|(n, e)| (n.clone(), e.clone()))
        .collect();
    plot::save(
        &plot::boxplot(
            &ChartStyle::new(
                format!("localization error on {dem_name}"),
                "method",
                "error (m)",
            ),
            &groups,
        )?,
        out.join("errors_box.png"),
    )?;
    write_atomic(out.join("report.md"), md.as_bytes())?;
    let json = serde_json::json!({ "dem": dem_name, "count": count, "window_m": window, "search": search, "seed": seed, "summary": summaries, "fixes": per_fix });
    write_atomic(
        out.join("report.json"),
        serde_json::to_vec_pretty(&json)?.as_slice(),
    )?;
    Ok(md)
}

/// Arguments of `marsloc demo`.
#[derive(Debug, Args)]
pub struct DemoArgs {
    /// Output directory.
    #[arg(short, long, default_value = "marsloc-demo")]
    pub output: PathBuf,
    /// Seed of the terrain and the rover's pose.
    #[arg(long, default_value_t = 7)]
    pub seed: u64,
    /// Local maps to evaluate after the single fix.
    #[arg(long, default_value_t = 20)]
    pub count: usize,
    /// A trained model for the network (default: the shipped model, built
    /// into the binary and written to OUTPUT/model/).
    #[arg(long)]
    pub model: Option<PathBuf>,
    /// A dense model for the dense matcher (default: the shipped one, built
    /// into the binary and written to OUTPUT/dense-model/).
    #[arg(long)]
    pub dense_model: Option<PathBuf>,
    /// Leave the networks out (NCC and census only).
    #[arg(long, conflicts_with_all = ["model", "dense_model"])]
    pub no_network: bool,
}

/// The shipped network (`models/shipped/`, see its README section), built
/// into the binary so that `marsloc demo` runs with no files.
const SHIPPED_MODEL_TOML: &str = include_str!("../../../../models/shipped/model.toml");
/// The shipped network's weights.
const SHIPPED_MODEL_WEIGHTS: &[u8] = include_bytes!("../../../../models/shipped/model.safetensors");

/// The shipped dense matcher (`models/dense/`), built into the binary.
const SHIPPED_DENSE_TOML: &str = include_str!("../../../../models/dense/model.toml");
/// The shipped dense matcher's weights.
const SHIPPED_DENSE_WEIGHTS: &[u8] = include_bytes!("../../../../models/dense/model.safetensors");

/// Writes a built-in model into `dir` (a model directory that
/// `localize --model` and `evaluate --model` also read).
fn write_builtin_model(dir: &Path, toml: &str, weights: &[u8]) -> Result<()> {
    std::fs::create_dir_all(dir).with_context(|| format!("cannot create {}", dir.display()))?;
    write_atomic(dir.join("model.safetensors"), weights)?;
    write_atomic(dir.join("model.toml"), toml.as_bytes())?;
    Ok(())
}

/// `marsloc demo`.
pub fn run_demo(args: DemoArgs) -> Result<()> {
    let out = &args.output;
    std::fs::create_dir_all(out).with_context(|| format!("{}", out.display()))?;
    eprintln!(
        "synthesizing 600 x 600 m of Mars-like terrain (seed {})",
        args.seed
    );
    let dem = synthesize(&TerrainConfig {
        width: 600,
        height: 600,
        seed: args.seed,
        ..TerrainConfig::default()
    })?;
    marsloc_core::render::render_dem(
        &dem,
        &marsloc_core::render::RenderOptions {
            title: "synthesized terrain".into(),
            ..Default::default()
        },
    )?
    .save_png(out.join("terrain.png"))?;
    let sim = SimConfig::default();
    let case = simulate_cases(&dem, &sim, 1, 100.0, args.seed)?.remove(0);
    let mut methods = vec!["ncc".to_string(), "census".to_string()];
    let builtin = |given: &Option<PathBuf>,
                   name: &str,
                   toml: &str,
                   weights: &[u8]|
     -> Result<Option<PathBuf>> {
        Ok(match (given, args.no_network) {
            (_, true) => None,
            (Some(m), false) => Some(m.clone()),
            (None, false) => {
                let dir = out.join(name);
                write_builtin_model(&dir, toml, weights)?;
                Some(dir)
            }
        })
    };
    let model = builtin(
        &args.model,
        "model",
        SHIPPED_MODEL_TOML,
        SHIPPED_MODEL_WEIGHTS,
    )?;
    let dense = builtin(
        &args.dense_model,
        "dense-model",
        SHIPPED_DENSE_TOML,
        SHIPPED_DENSE_WEIGHTS,
    )?;
    if model.is_some() {
        methods.insert(0, "nn".into());
    }
    if dense.is_some() {
        methods.insert(0, "dense".into());
    }
    let models = Models::of(model.as_deref(), dense.as_deref(), None);
    println!(
        "rover at ({:.1}, {:.1}); prior ({:.1}, {:.1}), {:.1} m off",
        case.truth.0,
        case.truth.1,
        case.prior.0,
        case.prior.1,
        (case.truth.0 - case.prior.0).hypot(case.truth.1 - case.prior.1)
    );
    for name in &methods {
        let m = matcher(name, &models)?;
        let (fix, map) = localize(
            m.as_ref(),
            &case.local,
            &dem,
            case.prior,
            100.0,
            Search::Full,
            &Acceptance::default(),
        )?;
        let e = (fix.x - case.truth.0).hypot(fix.y - case.truth.1);
        println!(
            "{name:>6}: found ({:.1}, {:.1}), error {e:.2} m, score {:.3}, {}, {:.1} ms",
            fix.x,
            fix.y,
            fix.score,
            if fix.accepted { "accepted" } else { "rejected" },
            fix.search_ms
        );
        if let Some(map) = map {
            heatmap(
                &map,
                &fix,
                Some(case.truth),
                &format!("{name} score map"),
                &out.join(format!("heatmap_{name}.png")),
            )?;
        }
    }
    let cases = simulate_cases(&dem, &sim, args.count.max(1), 100.0, args.seed + 1)?;
    let md = evaluate(
        &dem,
        "synthesized terrain",
        cases,
        &simulated_description(&sim, args.count.max(1)),
        &methods,
        &models,
        "full",
        100.0,
        args.seed + 1,
        out,
        true,
    )?;
    println!("\n{md}");
    println!("pictures and report in {}/", out.display());
    Ok(())
}
