//! Evaluation: localize many cases (a local map, its true position and a
//! drifted prior) with each matcher and one search, and summarize the
//! errors per method; what `marsloc evaluate` and `marsloc demo` run, and
//! what a Rust user or a binding calls.
//!
//! [`evaluate`] takes the matchers and the search as values and returns an
//! [`Evaluation`] (per-method [`MethodSummary`] and per-fix [`FixRecord`]);
//! [`write_report`] writes it as `report.md`, `report.json` (with the
//! [`ReportSetup`]: models and their fingerprints, simulation, seed,
//! version) and pictures. [`simulate_cases`] makes cases on a DEM.

use crate::error::{Error, Result};
use crate::io::rover_log::RoverLog;
use crate::localize::{Acceptance, Fix, Rejection, localize};
use crate::matching::{Matcher, ScoreMap};
use crate::model::ModelInfo;
use crate::raster::Raster;
use crate::search::Search;
use serde::{Deserialize, Serialize};
use std::path::Path;

/// One test case: a local map, where it truly is and where the rover
/// thinks it is.
#[derive(Debug, Clone)]
pub struct Case {
    /// The local map, placed at its true position.
    pub local: Raster,
    /// True world position of the local map's centre.
    pub truth: (f64, f64),
    /// The prior (drifted) position the search is centred on.
    pub prior: (f64, f64),
}

/// The poses of a rover log that pass the thesis's filters
/// ([`RoverLog::thesis_filtered`]) and have a true position, as cases (at
/// most `count`, in pose order): the recorded local map, its truth and its
/// recorded position as the prior, on the log's orbital map. Empty when no
/// pose qualifies.
pub fn log_cases(log: &RoverLog, count: usize) -> Result<Vec<Case>> {
    let mut cases = Vec::new();
    for i in log.thesis_filtered()? {
        if cases.len() == count {
            break;
        }
        let pose = &log.poses[i];
        if let Some(truth) = log.truth_position(pose) {
            cases.push(Case {
                local: log.local_maps[i].clone(),
                truth,
                prior: log.map_position(pose),
            });
        }
    }
    Ok(cases)
}

/// The simulation fields an evaluation uses: the local maps' size, cell
/// size and distortions, and the orbital map's cell size. The others shape
/// training pairs (shifts, global patch size, slope filter, retries) and
/// are refused by [`sim_config_from_toml`].
pub const SIM_FIELDS: &[&str] = &[
    "map_length_m",
    "resolution_m",
    "global_resolution_m",
    "max_nan",
    "noise_m",
    "noise_feature_m",
    "perspective_scale",
    "occlusion",
    "mast_height_m",
    "max_range_m",
];

#[cfg(feature = "sim")]
/// An evaluation's simulation settings from TOML (the fields at the top
/// level or under `[sim]`); a field it does not use ([`SIM_FIELDS`]) is
/// an error naming it.
pub fn sim_config_from_toml(text: &str) -> Result<crate::sim::pairs::SimConfig> {
    crate::sim::pairs::SimConfig::from_toml_using(text, SIM_FIELDS, "evaluate")
}

#[cfg(feature = "sim")]
/// The orbital map an evaluation localizes on: `dem` itself, or `dem`
/// resampled once to `sim.global_resolution_m` when that differs (a
/// coarser orbital map than the DEM at hand, simulated). Make the cases
/// on the DEM first: local maps take its finer detail.
pub fn orbital_map(dem: Raster, sim: &crate::sim::pairs::SimConfig) -> Result<Raster> {
    match sim.global_resolution_m {
        Some(g) => {
            let resampled = match crate::resample::at_resolution(&dem, g)? {
                std::borrow::Cow::Owned(r) => Some(r),
                std::borrow::Cow::Borrowed(_) => None,
            };
            Ok(resampled.unwrap_or(dem))
        }
        None => Ok(dem),
    }
}

#[cfg(feature = "sim")]
/// `count` simulated local maps on `dem` (noise, warp and occlusion as
/// `sim` says), each with a prior anywhere in a `window_m` square around
/// the truth that still holds the whole local map; reproducible from `seed`.
pub fn simulate_cases(
    dem: &Raster,
    sim: &crate::sim::pairs::SimConfig,
    count: usize,
    window_m: f64,
    seed: u64,
) -> Result<Vec<Case>> {
    use rand::{RngExt, SeedableRng};
    crate::localize::check_window(window_m)?;
    let generator = crate::sim::pairs::PairGenerator::new(dem, sim.clone())?;
    let n = sim.local_size().cells;
    let res = sim.local_size().resolution_m;
    let half_l = n as f64 * res / 2.0;
    let (x0, y0, x1, y1) = dem.extent();
    let margin = window_m / 2.0 + half_l + 2.0;
    if x1 - x0 <= 2.0 * margin || y1 - y0 <= 2.0 * margin {
        return Err(Error::invalid(format!(
            "the DEM ({:.0} x {:.0} m) is too small for a {window_m:.0} m window and {:.0} m local maps",
            x1 - x0,
            y1 - y0,
            2.0 * half_l
        )));
    }
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
    let mut cases = Vec::with_capacity(count);
    let mut tries = 0;
    while cases.len() < count {
        tries += 1;
        if tries > 50 * count + 100 {
            return Err(Error::invalid(format!(
                "could not place {count} local maps with valid data on this DEM"
            )));
        }
        let truth = (
            rng.random_range(x0 + margin..x1 - margin),
            rng.random_range(y0 + margin..y1 - margin),
        );
        let Some(data) = generator.local_map_at(&mut rng, truth.0, truth.1)? else {
            continue;
        };
        let off = window_m / 2.0 - half_l.min(window_m / 4.0);
        let prior = (
            truth.0 + rng.random_range(-off..=off),
            truth.1 + rng.random_range(-off..=off),
        );
        let gt = crate::raster::GeoTransform::new(truth.0 - half_l, truth.1 + half_l, res, res)?;
        cases.push(Case {
            local: Raster::new(n, n, data, gt)?,
            truth,
            prior,
        });
    }
    Ok(cases)
}

/// An accepted fix farther off than this many metres is wrong ("confident
/// and wrong")...
pub const WRONG_M: f64 = 5.0;
/// ...or than this many orbital cells, whichever is more, so that a 1-cell
/// error on a 30 m DEM is not called wrong.
pub const WRONG_CELLS: f64 = 3.0;

/// The distance beyond which an accepted fix counts as wrong, metres, for
/// orbital cells of `resolution_m`: [`WRONG_M`] or [`WRONG_CELLS`] cells.
pub fn wrong_threshold_m(resolution_m: f64) -> f64 {
    WRONG_M.max(WRONG_CELLS * resolution_m)
}

/// Per-method summary of an evaluation.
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
    /// Accepted fixes more than `wrong_m` off (confident and wrong).
    pub accepted_wrong: usize,
    /// The distance that makes an accepted fix wrong ([`wrong_threshold_m`]).
    pub wrong_m: f64,
    /// Median fraction of the local maps' cells observed.
    pub median_observed: f64,
    /// Median time per fix, milliseconds.
    pub median_ms: f64,
    /// Median candidates scored per fix.
    pub evaluations: usize,
    /// Median of fix minus truth, east, metres, over accepted fixes no
    /// more than `wrong_m` off: a matcher's systematic offset (a datum or
    /// convention error, or a learned lean), which the error's size hides.
    /// NaN without such fixes.
    pub offset_east_m: f64,
    /// The same, north, metres.
    pub offset_north_m: f64,
}

/// One fix of an evaluation, for `report.json`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct FixRecord {
    /// Index of the case.
    pub case: usize,
    /// Method name.
    pub method: String,
    /// True position, world x.
    pub true_x: f64,
    /// True position, world y.
    pub true_y: f64,
    /// Prior, world x.
    pub prior_x: f64,
    /// Prior, world y.
    pub prior_y: f64,
    /// Fix, world x.
    pub x: f64,
    /// Fix, world y.
    pub y: f64,
    /// Distance from the fix to the truth, metres.
    pub error_m: f64,
    /// Best score.
    pub score: f32,
    /// How much the best peak stands out.
    pub distinctiveness: f32,
    /// The matcher's own confidence, when it gives one.
    pub confidence: Option<f32>,
    /// Whether the fix was accepted.
    pub accepted: bool,
    /// Fraction of the local map's cells observed.
    pub observed: f64,
    /// Why it was rejected.
    pub reason: Option<String>,
    /// The rejection's short name for scripts ([`Rejection::kind`]).
    pub reject: Option<String>,
    /// Candidates scored.
    pub evaluations: usize,
    /// Wall time, milliseconds.
    pub ms: f64,
}

/// A fix kept with its score map, for a heatmap.
#[derive(Debug, Clone)]
pub struct KeptMap {
    /// Index of the case.
    pub case: usize,
    /// The fix.
    pub fix: Fix,
    /// The full score map.
    pub map: ScoreMap,
    /// The case's true position.
    pub truth: (f64, f64),
}

/// What [`evaluate`] returns.
#[derive(Debug, Clone)]
pub struct Evaluation {
    /// One per matcher, in the order given.
    pub summaries: Vec<MethodSummary>,
    /// Every fix, matcher by matcher.
    pub fixes: Vec<FixRecord>,
    /// The score maps of the first cases per matcher (full search only).
    pub maps: Vec<KeptMap>,
    /// Errors per matcher, metres, for charts.
    pub errors: Vec<(String, Vec<f64>)>,
}

/// The `q` quantile of the finite values (linear interpolation; NaN when
/// none is finite).
pub fn quantile(v: &[f64], q: f64) -> f64 {
    let mut s: Vec<f64> = v.iter().copied().filter(|x| x.is_finite()).collect();
    if s.is_empty() {
        return f64::NAN;
    }
    s.sort_by(f64::total_cmp);
    let t = q * (s.len() - 1) as f64;
    let (i, f) = (t.floor() as usize, t.fract());
    s[i] + f * (s[(i + 1).min(s.len() - 1)] - s[i])
}

/// Localizes every case with every matcher: `search` (reseeded per case
/// from `seed`, so that a particle filter draws differently per fix but
/// reproducibly) in a `window_m` square around each prior, judged by
/// `acceptance`. The score maps of the first `keep_maps` cases per matcher
/// are kept. `progress` is called after each fix with the matcher's name.
/// A search a matcher cannot judge its fixes with is refused before any fix
/// ([`Search::check_for`]).
#[allow(clippy::too_many_arguments)]
pub fn evaluate(
    dem: &Raster,
    cases: &[Case],
    matchers: &[&dyn Matcher],
    search: &Search,
    window_m: f64,
    seed: u64,
    acceptance: &Acceptance,
    keep_maps: usize,
    mut progress: impl FnMut(&str) -> Result<()>,
) -> Result<Evaluation> {
    if cases.is_empty() {
        return Err(Error::invalid("no case to evaluate"));
    }
    for m in matchers {
        search.check_for(*m)?;
    }
    let res = dem.resolution_m();
    let mut out = Evaluation {
        summaries: Vec::new(),
        fixes: Vec::new(),
        maps: Vec::new(),
        errors: Vec::new(),
    };
    for m in matchers {
        for (k, c) in cases.iter().enumerate() {
            let (fix, map) = localize(
                *m,
                &c.local,
                dem,
                c.prior,
                window_m,
                &search.reseeded(seed + k as u64),
                acceptance,
            )?;
            out.fixes.push(FixRecord {
                case: k,
                method: m.name().to_string(),
                true_x: c.truth.0,
                true_y: c.truth.1,
                prior_x: c.prior.0,
                prior_y: c.prior.1,
                x: fix.x,
                y: fix.y,
                error_m: (fix.x - c.truth.0).hypot(fix.y - c.truth.1),
                score: fix.score,
                distinctiveness: fix.distinctiveness,
                confidence: fix.confidence,
                accepted: fix.accepted,
                observed: c.local.stats().valid_fraction,
                reason: fix.reason.as_ref().map(|r| r.to_string()),
                reject: fix.reason.as_ref().map(|r| Rejection::kind(r).to_string()),
                evaluations: fix.evaluations,
                ms: fix.search_ms,
            });
            if k < keep_maps
                && let Some(map) = map
            {
                out.maps.push(KeptMap {
                    case: k,
                    fix,
                    map,
                    truth: c.truth,
                });
            }
            progress(m.name())?;
        }
    }
    out.summarize(res);
    Ok(out)
}

/// What a report records besides the results, so that a run can be
/// compared with another months later.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ReportSetup {
    /// The orbital map's name.
    pub dem: String,
    /// What the cases are, in a sentence.
    pub described: String,
    /// The search.
    pub search: Search,
    /// The acceptance rules.
    pub acceptance: Acceptance,
    /// Side of the search window, metres.
    pub window_m: f64,
    /// The seed of the cases and the searches.
    pub seed: u64,
    /// The simulation settings of the cases, when simulated (as JSON).
    pub sim: Option<serde_json::Value>,
    /// The trained model behind each learned method, by method.
    pub models: Vec<(String, ModelInfo)>,
    /// marsloc's version.
    pub version: String,
}

impl ReportSetup {
    /// The setup of a run with the default acceptance rules and this
    /// build's version; `sim` is the cases' simulation settings (a
    /// `SimConfig`), `models` from [`crate::matching::Models::infos`].
    pub fn new<S: Serialize>(
        dem: &str,
        described: &str,
        search: Search,
        window_m: f64,
        seed: u64,
        sim: Option<&S>,
        models: Vec<(String, ModelInfo)>,
    ) -> Result<Self> {
        Ok(Self {
            dem: dem.to_string(),
            described: described.to_string(),
            search,
            acceptance: Acceptance::default(),
            window_m,
            seed,
            sim: sim
                .map(serde_json::to_value)
                .transpose()
                .map_err(|e| Error::invalid(e.to_string()))?,
            models,
            version: env!("CARGO_PKG_VERSION").to_string(),
        })
    }
}

#[cfg(feature = "sim")]
/// What simulated cases are, in a sentence for a report.
pub fn simulated_description(sim: &crate::sim::pairs::SimConfig, count: usize) -> String {
    let orbital = sim
        .global_resolution_m
        .filter(|g| (g - sim.resolution_m).abs() > 1e-9 * g)
        .map(|g| format!(" on a {g} m orbital map"))
        .unwrap_or_default();
    format!(
        "{count} simulated local maps ({} m at {} m per cell{orbital}, noise {} m, occlusion {}), \
         true position within the window around the prior",
        sim.map_length_m, sim.resolution_m, sim.noise_m, sim.occlusion
    )
}

impl Evaluation {
    /// Fills `summaries` and `errors` from `fixes`, per method in the order
    /// the methods first appear, for orbital cells of `resolution_m`: the
    /// one place an evaluation's figures are computed, for a run and for
    /// merged shards alike.
    pub fn summarize(&mut self, resolution_m: f64) {
        let wrong_m = wrong_threshold_m(resolution_m);
        let mut methods: Vec<&str> = Vec::new();
        for f in &self.fixes {
            if !methods.contains(&f.method.as_str()) {
                methods.push(&f.method);
            }
        }
        let mut summaries = Vec::new();
        let mut all_errors = Vec::new();
        for m in methods {
            let fixes: Vec<&FixRecord> = self.fixes.iter().filter(|f| f.method == m).collect();
            let of = |g: &dyn Fn(&FixRecord) -> f64| fixes.iter().map(|f| g(f)).collect::<Vec<_>>();
            let errors = of(&|f| f.error_m);
            let near = |g: &dyn Fn(&FixRecord) -> f64| {
                fixes
                    .iter()
                    .filter(|f| f.accepted && f.error_m <= wrong_m)
                    .map(|f| g(f))
                    .filter(|v| v.is_finite())
                    .collect::<Vec<_>>()
            };
            let n = errors.len() as f64;
            let within = |d: f64| errors.iter().filter(|&&e| e <= d).count() as f64 / n;
            summaries.push(MethodSummary {
                method: m.to_string(),
                fixes: fixes.len(),
                median_m: quantile(&errors, 0.5),
                p90_m: quantile(&errors, 0.9),
                within_2m: within(2.0),
                within_5m: within(5.0),
                median_cells: quantile(&errors, 0.5) / resolution_m,
                within_2_cells: within(2.0 * resolution_m),
                rejects: fixes.iter().filter(|f| !f.accepted).count(),
                accepted_wrong: fixes
                    .iter()
                    .filter(|f| f.accepted && f.error_m > wrong_m)
                    .count(),
                wrong_m,
                median_observed: quantile(&of(&|f| f.observed), 0.5),
                median_ms: quantile(&of(&|f| f.ms), 0.5),
                evaluations: quantile(&of(&|f| f.evaluations as f64), 0.5) as usize,
                offset_east_m: quantile(&near(&|f| f.x - f.true_x), 0.5),
                offset_north_m: quantile(&near(&|f| f.y - f.true_y), 0.5),
            });
            all_errors.push((m.to_string(), errors));
        }
        self.summaries = summaries;
        self.errors = all_errors;
    }

    /// The Markdown report: a sentence on the setup and a table per method.
    pub fn markdown(&self, setup: &ReportSetup) -> String {
        let changed = setup.acceptance.differences();
        let acceptance = if changed.is_empty() {
            String::new()
        } else {
            format!(
                "Acceptance differs from the defaults: {}.\n\n",
                changed.join("; ")
            )
        };
        let mut md = format!(
            "# marsloc evaluation on {}\n\n{}; {} m window, {} search, seed {}; the local maps are a \
             median {:.0} % observed.\n\n{acceptance}\
             | method | median error (m) | p90 (m) | within 2 m | within 5 m | median (cells) | within 2 cells | rejected | accepted but > {} m off | ms per fix | candidates |\n\
             |---|---|---|---|---|---|---|---|---|---|---|\n",
            setup.dem,
            setup.described,
            setup.window_m,
            setup.search.describe(),
            setup.seed,
            100.0
                * self
                    .summaries
                    .first()
                    .map_or(f64::NAN, |s| s.median_observed),
            self.summaries.first().map_or(WRONG_M, |s| s.wrong_m)
        );
        for s in &self.summaries {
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
        let offsets: Vec<String> = self
            .summaries
            .iter()
            .filter(|s| s.offset_east_m.is_finite())
            .map(|s| {
                // Rounded first, so that -0.001 reads +0.00, not -0.00.
                let cm = |v: f64| (v * 100.0).round() / 100.0 + 0.0;
                format!(
                    "{} {:+.2} m east, {:+.2} m north",
                    s.method,
                    cm(s.offset_east_m),
                    cm(s.offset_north_m)
                )
            })
            .collect();
        if !offsets.is_empty() {
            md += &format!(
                "\nSystematic offset (median of fix minus truth over accepted fixes within {} m): {}.\n",
                self.summaries.first().map_or(WRONG_M, |s| s.wrong_m),
                offsets.join("; ")
            );
        }
        md
    }

    /// `report.json`: the setup, the summaries and every fix.
    pub fn json(&self, setup: &ReportSetup) -> serde_json::Value {
        let count = self.summaries.first().map_or(0, |s| s.fixes);
        serde_json::json!({
            "dem": setup.dem, "described": setup.described, "count": count, "window_m": setup.window_m,
            "search": setup.search.describe(), "search_config": setup.search,
            "acceptance": setup.acceptance, "seed": setup.seed, "sim": setup.sim,
            "models": setup.models.iter().map(|(m, i)| serde_json::json!({"method": m, "model": i})).collect::<Vec<_>>(),
            "version": setup.version, "summary": self.summaries, "fixes": self.fixes,
        })
    }
}

/// Writes `report.md` and `report.json` into `out` (created if needed),
/// and, with the `pictures` feature, `errors_cdf.png`, `errors_box.png`
/// and a heatmap per kept score map; returns the Markdown.
pub fn write_report(out: &Path, eval: &Evaluation, setup: &ReportSetup) -> Result<String> {
    std::fs::create_dir_all(out).map_err(|e| Error::io(out, e))?;
    #[cfg(feature = "pictures")]
    pictures(out, eval, &setup.dem)?;
    let md = eval.markdown(setup);
    crate::io::write_atomic(out.join("report.md"), md.as_bytes())?;
    let json = serde_json::to_vec_pretty(&eval.json(setup))
        .map_err(|e| Error::invalid(format!("report.json: {e}")))?;
    crate::io::write_atomic(out.join("report.json"), &json)?;
    Ok(md)
}

/// The format of an evaluation shard's part file.
pub const PART_FORMAT: &str = "marsloc-evaluation-part/1";
/// The stem of part files: `evaluation-part-I-of-N.json`.
pub const PART_STEM: &str = "evaluation-part";

/// What one shard of an evaluation writes ([`write_part`]) and
/// [`merge_parts`] assembles.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EvaluationPart {
    /// [`PART_FORMAT`].
    pub format: String,
    /// This shard's index, from 0.
    pub shard: usize,
    /// How many shards the evaluation was split into.
    pub shards: usize,
    /// Cases of the whole evaluation.
    pub cases: usize,
    /// The orbital map's cell size, metres (for the summaries in cells).
    pub resolution_m: f64,
    /// The run's setup, identical in every part of one evaluation.
    pub setup: ReportSetup,
    /// This shard's fixes, with their cases numbered in the whole evaluation.
    pub fixes: Vec<FixRecord>,
}

/// Writes one shard's share of an evaluation into `out`: its kept
/// heatmaps (the whole run's first cases fall in the first shards) and
/// `evaluation-part-I-of-N.json`. `eval` holds the shard's fixes with
/// their cases already numbered in the whole evaluation of `cases` cases.
pub fn write_part(
    out: &Path,
    shard: crate::shard::Shard,
    cases: usize,
    resolution_m: f64,
    eval: &Evaluation,
    setup: &ReportSetup,
) -> Result<std::path::PathBuf> {
    crate::io::create_output_dir(out)?;
    #[cfg(feature = "pictures")]
    heatmaps(out, eval, &setup.dem)?;
    let part = EvaluationPart {
        format: PART_FORMAT.into(),
        shard: shard.index,
        shards: shard.count,
        cases,
        resolution_m,
        setup: setup.clone(),
        fixes: eval.fixes.clone(),
    };
    let path = out.join(shard.part_name(PART_STEM));
    let json = serde_json::to_vec_pretty(&part)
        .map_err(|e| Error::invalid(format!("{}: {e}", path.display())))?;
    crate::io::write_atomic(&path, &json)?;
    Ok(path)
}

/// Assembles the part files in `out` into the report one unsharded run
/// writes (`report.md`, `report.json`, the error plots; the heatmaps are
/// already there) and returns its Markdown. Refused, naming the file,
/// when a part is unreadable, of another evaluation (setup, shard count
/// or case count), missing or doubled, or when a case lacks a fix.
pub fn merge_parts(out: &Path) -> Result<String> {
    let entries = std::fs::read_dir(out).map_err(|e| Error::io(out, e))?;
    let mut paths: Vec<std::path::PathBuf> = entries
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| {
            p.file_name()
                .and_then(|n| n.to_str())
                .is_some_and(|n| n.starts_with(PART_STEM) && n.ends_with(".json"))
        })
        .collect();
    paths.sort();
    if paths.is_empty() {
        return Err(Error::invalid(format!(
            "{}: no {PART_STEM}-I-of-N.json to merge (run evaluate with --shard I/N first)",
            out.display()
        )));
    }
    let mut parts: Vec<EvaluationPart> = Vec::new();
    for p in &paths {
        let bytes = std::fs::read(p).map_err(|e| Error::io(p, e))?;
        let part: EvaluationPart = serde_json::from_slice(&bytes)
            .map_err(|e| Error::invalid(format!("{}: not an evaluation part: {e}", p.display())))?;
        if part.format != PART_FORMAT {
            return Err(Error::invalid(format!(
                "{}: format {:?}, this marsloc reads {PART_FORMAT:?}",
                p.display(),
                part.format
            )));
        }
        if let Some(first) = parts.first()
            && (part.setup != first.setup
                || part.shards != first.shards
                || part.cases != first.cases
                || part.resolution_m != first.resolution_m)
        {
            return Err(Error::invalid(format!(
                "{}: from another evaluation than {} (setup, shard count or case count differ)",
                p.display(),
                paths[0].display()
            )));
        }
        if parts.iter().any(|q| q.shard == part.shard) {
            return Err(Error::invalid(format!(
                "{}: shard {} appears twice",
                p.display(),
                part.shard
            )));
        }
        parts.push(part);
    }
    let first = &parts[0];
    let missing: Vec<usize> = (0..first.shards)
        .filter(|i| !parts.iter().any(|p| p.shard == *i))
        .collect();
    if !missing.is_empty() {
        return Err(Error::invalid(format!(
            "{}: shards {missing:?} of {} have not written their part yet",
            out.display(),
            first.shards
        )));
    }
    let (setup, cases, res) = (first.setup.clone(), first.cases, first.resolution_m);
    parts.sort_by_key(|p| p.shard);
    let mut methods: Vec<String> = Vec::new();
    for f in parts.iter().flat_map(|p| &p.fixes) {
        if !methods.contains(&f.method) {
            methods.push(f.method.clone());
        }
    }
    let mut fixes: Vec<FixRecord> = parts.into_iter().flat_map(|p| p.fixes).collect();
    fixes.sort_by_key(|f| (methods.iter().position(|m| *m == f.method), f.case));
    for m in &methods {
        let got: Vec<usize> = fixes
            .iter()
            .filter(|f| f.method == *m)
            .map(|f| f.case)
            .collect();
        if got != (0..cases).collect::<Vec<_>>() {
            return Err(Error::invalid(format!(
                "{}: the parts do not hold exactly one {m} fix for each of the {cases} cases",
                out.display()
            )));
        }
    }
    let mut eval = Evaluation {
        summaries: Vec::new(),
        fixes,
        maps: Vec::new(),
        errors: Vec::new(),
    };
    eval.summarize(res);
    write_report(out, &eval, &setup)
}

/// The kept heatmaps of an evaluation.
#[cfg(feature = "pictures")]
fn heatmaps(out: &Path, eval: &Evaluation, dem: &str) -> Result<()> {
    for k in &eval.maps {
        let title = format!("{} on {dem}, case {}", k.fix.method, k.case + 1);
        crate::plot::fix_heatmap(&k.map, &k.fix, Some(k.truth), &title)?
            .save_png(out.join(format!("heatmap_{}_{}.png", k.fix.method, k.case + 1)))?;
    }
    Ok(())
}

/// The error CDF, the box plot and the kept heatmaps.
#[cfg(feature = "pictures")]
fn pictures(out: &Path, eval: &Evaluation, dem: &str) -> Result<()> {
    use crate::plot::{self, ChartStyle, Series, cdf_points};
    heatmaps(out, eval, dem)?;
    let cdf: Vec<Series> = eval
        .errors
        .iter()
        .map(|(n, e)| Series {
            name: n.clone(),
            points: cdf_points(e),
        })
        .collect();
    let title = format!("localization error on {dem}");
    plot::save(
        &plot::lines(
            &ChartStyle::new(title.clone(), "error (m)", "fraction of fixes"),
            &cdf,
        )?,
        out.join("errors_cdf.png"),
    )?;
    plot::save(
        &plot::boxplot(&ChartStyle::new(title, "method", "error (m)"), &eval.errors)?,
        out.join("errors_box.png"),
    )?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn wrong_fixes_are_counted_in_metres_or_cells() {
        // 5 m on HiRISE-like cells, 3 cells on coarse ones.
        assert_eq!(wrong_threshold_m(1.0), 5.0);
        assert_eq!(wrong_threshold_m(0.1), 5.0);
        assert_eq!(wrong_threshold_m(30.0), 90.0);
    }

    fn record(method: &str, case: usize, dx: f64, dy: f64, accepted: bool) -> FixRecord {
        FixRecord {
            case,
            method: method.into(),
            true_x: 100.0,
            true_y: 200.0,
            prior_x: 90.0,
            prior_y: 210.0,
            x: 100.0 + dx,
            y: 200.0 + dy,
            error_m: dx.hypot(dy),
            score: 0.9,
            distinctiveness: 0.1,
            confidence: None,
            accepted,
            observed: 1.0,
            reason: None,
            reject: None,
            evaluations: 1,
            ms: 1.0,
        }
    }

    #[test]
    fn a_systematic_offset_is_the_median_over_accepted_fixes_that_are_not_wrong() {
        let fixes = vec![
            record("a", 0, 0.3, -0.1, true),
            record("a", 1, 0.2, -0.2, true),
            record("a", 2, 0.4, -0.3, true),
            // Rejected, or wrong (beyond 5 m): neither leans the median.
            record("a", 3, -3.0, 3.0, false),
            record("a", 4, -40.0, 40.0, true),
            record("b", 0, 0.0, 0.1, true),
            record("c", 0, 9.0, 0.0, true),
        ];
        let mut eval = Evaluation {
            summaries: Vec::new(),
            fixes,
            maps: Vec::new(),
            errors: Vec::new(),
        };
        eval.summarize(1.0);
        let a = &eval.summaries[0];
        assert!((a.offset_east_m - 0.3).abs() < 1e-12, "{}", a.offset_east_m);
        assert!(
            (a.offset_north_m + 0.2).abs() < 1e-12,
            "{}",
            a.offset_north_m
        );
        assert!((eval.summaries[1].offset_north_m - 0.1).abs() < 1e-12);
        // Only a wrong fix: no offset to speak of.
        assert!(eval.summaries[2].offset_east_m.is_nan());
    }
}
