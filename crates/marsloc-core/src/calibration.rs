//! Calibrated acceptance for the learned matchers, in one place: localize
//! simulated fixes on terrain the model never saw, then accept from then
//! on only what scores above every wrong one.
//!
//! [`calibration_cases`] makes the fixes (a third with the base sensor, a
//! third with the roughest one, a third from a simulated rover traverse),
//! [`localize_cases`] runs them and [`worst_wrong`] finds the bar. The
//! dense matcher's training calibrates its confidence so
//! (`marsloc_nn::dense::calibrate`); [`calibrate_net`] does it for the
//! thesis's network, whose bars are a predicted distance and, where it lets
//! more through, a distinctiveness ([`choose_net_bars`],
//! [`crate::model::NetCalibration`]).

use crate::engine::Engine;
use crate::engine::descriptors::Precision;
use crate::engine::embed::EmbeddingMap;
use crate::error::{Error, Result};
use crate::eval::{Case, log_cases, orbital_map, simulate_cases, wrong_threshold_m};
use crate::localize::{Acceptance, Fix, localize};
use crate::matching::net::{MAX_PREDICTED_DISTANCE_M, NetMatcher, score_distance};
use crate::matching::{Matcher, ScoreMap};
use crate::model::NetCalibration;
use crate::raster::Raster;
use crate::search::Search;
use crate::sim::pairs::SimConfig;
use crate::sim::traverse::{TraverseConfig, simulate as simulate_traverse};
use std::path::Path;

/// `count` calibration fixes on `dem`, reproducible from `seed`: a third
/// of simulated local maps with the base sensor `sim`, a third with the
/// roughest sensor `hard` (the threshold must hold there too), and a third
/// from a simulated rover traverse, the one-sided, fused maps of a mast
/// camera with a limited field of view that no pair generator's map
/// resembles (`sim traverse`, the rover logs). Priors lie anywhere in a
/// `window_m` square around the truth.
pub fn calibration_cases(
    dem: &Raster,
    sim: &SimConfig,
    hard: &SimConfig,
    count: usize,
    window_m: f64,
    seed: u64,
) -> Result<Vec<Case>> {
    let third = count / 3;
    let mut cases = simulate_cases(dem, sim, count - 2 * third, window_m, seed)?;
    if third > 0 {
        cases.extend(simulate_cases(dem, hard, third, window_m, seed ^ 1)?);
        let traverse = TraverseConfig {
            traverses: third.div_ceil(TraverseConfig::default().poses_per_traverse) as u32,
            map_length_m: sim.map_length_m,
            resolution_m: sim.resolution_m,
            seed: seed ^ 2,
            ..TraverseConfig::default()
        };
        let log = simulate_traverse(dem, &traverse)?;
        cases.extend(log_cases(&log, third)?);
    }
    Ok(cases)
}

/// The seed of the calibration fixes on the `k`-th DEM of a calibration
/// seeded with `seed`, so that each DEM draws its own fixes.
pub fn case_seed(seed: u64, k: usize) -> u64 {
    seed ^ 0xca11 ^ (k as u64).wrapping_mul(0x9e37_79b9)
}

/// One calibration fix: the fix, how sure the matcher is of it (higher
/// meaning surer) and how far off it is, orbital cells.
#[derive(Debug, Clone)]
pub struct Seen {
    /// The fix, judged by [`Acceptance::default`].
    pub fix: Fix,
    /// The value the threshold is chosen on.
    pub value: f32,
    /// Distance from the truth, orbital cells.
    pub error_cells: f64,
}

/// Localizes every case on `orbital` with a full search of a `window_m`
/// square; `value(fix, map)` says how sure each fix is. A local map refused
/// before the search (too little of it observed, too flat) is left out: it
/// is never accepted, whatever the threshold, so it does not bear on where
/// the threshold lies. `progress` is called after each case.
pub fn localize_cases(
    matcher: &dyn Matcher,
    cases: &[Case],
    orbital: &Raster,
    window_m: f64,
    value: impl Fn(&Fix, &ScoreMap) -> f32,
    mut progress: impl FnMut(),
) -> Result<Vec<Seen>> {
    let res = orbital.resolution_m();
    let mut seen = Vec::new();
    for c in cases {
        let (fix, map) = localize(
            matcher,
            &c.local,
            orbital,
            c.prior,
            window_m,
            &Search::FULL,
            &Acceptance::default(),
        )?;
        progress();
        if let Some(map) = map {
            seen.push(Seen {
                value: value(&fix, &map),
                error_cells: (fix.x - c.truth.0).hypot(fix.y - c.truth.1) / res,
                fix,
            });
        }
    }
    Ok(seen)
}

/// The highest value of a fix more than `wrong_cells` off (None when no
/// fix is wrong): the bar an accepted fix must clear.
pub fn worst_wrong<'a>(seen: impl IntoIterator<Item = &'a Seen>, wrong_cells: f64) -> Option<f32> {
    seen.into_iter()
        .filter(|s| s.error_cells > wrong_cells)
        .map(|s| s.value)
        .reduce(f32::max)
}

/// Subtracted from the predicted distance of the closest wrong calibration
/// fix to give the network's bar, metres.
pub const NET_CALIBRATION_MARGIN_M: f64 = 0.25;

/// Added to the distinctiveness of a wrong calibration fix to give a
/// distinctiveness bar above it (a score gap; 0.005 is about 0.2 m of
/// predicted distance near the thesis's 15 m scale).
pub const NET_CALIBRATION_GAP_MARGIN: f32 = 0.005;

/// One calibration fix as the thesis's network's bars see it.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct NetSeen {
    /// The predicted distance of its best candidate, metres.
    pub distance_m: f64,
    /// Its distinctiveness: the best score minus the best beyond the peak
    /// radius (NaN when no rival was scored, which no bar can pass).
    pub distinctiveness: f32,
    /// Farther off than the evaluation's wrong distance.
    pub wrong: bool,
}

/// The network's bars as [`choose_net_bars`] chose them.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct NetBars {
    /// The largest accepted predicted distance, metres.
    pub max_distance_m: f64,
    /// The lowest accepted distinctiveness, when one is needed.
    pub min_distinctiveness: Option<f32>,
    /// The fixes both bars accept (none of them wrong).
    pub accepted: usize,
}

/// The bars that accept the most of `seen` with no wrong fix among them.
/// Without a distinctiveness bar, the distance bar lies
/// [`NET_CALIBRATION_MARGIN_M`] below the closest wrong fix's predicted
/// distance. With one just above a wrong fix's distinctiveness (plus
/// [`NET_CALIBRATION_GAP_MARGIN`]), only the wrong fixes at least as
/// distinctive bound the distance. Every wrong fix's distinctiveness is
/// tried; the distance bar never exceeds `ceiling_m`. Of bars accepting
/// as many, the one with the lowest distinctiveness (none first) wins.
pub fn choose_net_bars(seen: &[NetSeen], ceiling_m: f64) -> NetBars {
    let bars = |gap: Option<f32>| {
        let passes = |s: &&NetSeen| gap.is_none_or(|g| s.distinctiveness >= g);
        let closest_wrong = seen
            .iter()
            .filter(|s| s.wrong)
            .filter(passes)
            .map(|s| s.distance_m)
            .reduce(f64::min);
        let max_distance_m = closest_wrong.map_or(ceiling_m, |d| {
            (d - NET_CALIBRATION_MARGIN_M).clamp(0.0, ceiling_m)
        });
        let accepted = seen
            .iter()
            .filter(|s| !s.wrong && s.distance_m <= max_distance_m)
            .filter(passes)
            .count();
        NetBars {
            max_distance_m,
            min_distinctiveness: gap,
            accepted,
        }
    };
    let mut gaps: Vec<f32> = seen
        .iter()
        .filter(|s| s.wrong && s.distinctiveness.is_finite())
        .map(|s| s.distinctiveness + NET_CALIBRATION_GAP_MARGIN)
        .collect();
    gaps.sort_by(f32::total_cmp);
    let mut best = bars(None);
    for g in gaps {
        let b = bars(Some(g.min(1.0)));
        if b.accepted > best.accepted {
            best = b;
        }
    }
    best
}

/// The thesis's network's default calibration DEMs: eight synthesized
/// tiles of four styles (the names `marsloc train` and `marsloc calibrate`
/// read), on seeds no shipped config trains on.
pub const DEFAULT_NET_CALIBRATION_DEMS: [&str; 8] = [
    "synthvar:3000",
    "synthvar:3001",
    "synthmix:3100",
    "synthmix:3101",
    "synthpatch:3200",
    "synthpatch:3201",
    "synth:3300",
    "synth:3301",
];

/// The side of each default calibration tile, cells: the global branch
/// embeds every cell of each once.
pub const DEFAULT_NET_CALIBRATION_TILE_CELLS: usize = 320;

/// How [`calibrate_net`] makes its fixes.
#[derive(Debug, Clone)]
pub struct NetCalibrationPlan {
    /// The base sensor: local maps as the model was trained on
    /// (`map_length_m` and `resolution_m` the model's local map).
    pub sim: SimConfig,
    /// The roughest sensor the threshold must hold for.
    pub hard: SimConfig,
    /// Fixes in all, shared evenly among the DEMs.
    pub fixes: usize,
    /// Search window, orbital cells a side.
    pub window_cells: usize,
    /// Seed of the fixes.
    pub seed: u64,
}

impl NetCalibrationPlan {
    /// The plan for a network trained with the sensor `sim`: its roughest
    /// sensor has twice that noise.
    pub fn for_sensor(sim: &SimConfig, fixes: usize, window_cells: usize, seed: u64) -> Self {
        Self {
            sim: sim.clone(),
            hard: SimConfig {
                noise_m: 2.0 * sim.noise_m,
                ..sim.clone()
            },
            fixes,
            window_cells,
            seed,
        }
    }
}

/// Chooses the thesis's network's acceptance on `dems` (name, DEM; terrain
/// it never trained on, at the model's orbital cell size): on each, the
/// global branch embeds every cell once (as `marsloc embed` does, stored
/// as f16), the plan's fixes are localized with the cache, and the bars
/// are those of [`choose_net_bars`]: the most fixes accepted with none
/// wrong, the distance never above [`MAX_PREDICTED_DISTANCE_M`]. A fix is
/// wrong as the evaluation counts it ([`wrong_threshold_m`]).
/// Only fixes that pass every other rule of [`Acceptance::default`] (the
/// feature criterion, distinctiveness, the window's edge, coverage) count:
/// a wrong fix those rules reject is never confident.
/// `progress(what, done, total)` reports the embedding of each DEM
/// (`what` its name) and the fixes (`what` empty).
pub fn calibrate_net(
    engine: Engine,
    dems: &[(String, Raster)],
    plan: &NetCalibrationPlan,
    mut progress: impl FnMut(&str, usize, usize),
) -> Result<NetCalibration> {
    if dems.is_empty() {
        return Err(Error::invalid("calibration needs at least one DEM"));
    }
    if plan.fixes == 0 || plan.window_cells < 3 {
        return Err(Error::invalid(
            "calibration needs at least one fix and a window of at least 3 cells",
        ));
    }
    let scale = engine.scale_m();
    // Every orbital map is at the model's orbital cell size (the cache
    // refuses another), so one distance makes a fix wrong on all of them:
    // the first map's cell size, checked on the others.
    let mut first_res: Option<(f64, &str)> = None;
    let mut engine = engine;
    let mut seen = Vec::new();
    let mut done = 0;
    for (k, (name, dem)) in dems.iter().enumerate() {
        let share = plan.fixes / dems.len() + usize::from(k < plan.fixes % dems.len());
        if share == 0 {
            continue;
        }
        let named = |e: Error| Error::invalid(format!("calibration DEM {name}: {e}"));
        let orbital = orbital_map(dem.clone(), &plan.sim).map_err(named)?;
        let (res, first) = *first_res.get_or_insert((orbital.resolution_m(), name));
        if (orbital.resolution_m() - res).abs() > 1e-9 * res {
            return Err(named(Error::invalid(format!(
                "its cells are {} m, those of {first} are {res} m: calibrate on DEMs of one cell size",
                orbital.resolution_m(),
            ))));
        }
        let window = plan.window_cells as f64 * res;
        let cases = calibration_cases(
            dem,
            &plan.sim,
            &plan.hard,
            share,
            window,
            case_seed(plan.seed, k),
        )
        .map_err(named)?;
        let cache = EmbeddingMap::compute(&mut engine, &orbital, name, 1, |r, rows| {
            progress(name, r, rows)
        })
        .and_then(|c| c.compacted(Precision::F16, None, engine.config()))
        .map_err(named)?;
        // No calibrated bar while calibrating, so that each fix is judged
        // by every other rule; the bars are what this chooses.
        let matcher = NetMatcher::new(engine).for_calibration().with_cache(
            cache,
            &orbital,
            Path::new(name),
        )?;
        let total = plan.fixes;
        seen.extend(localize_cases(
            &matcher,
            &cases,
            &orbital,
            window,
            |fix, _| fix.score,
            || {
                done += 1;
                progress("", done, total)
            },
        )?);
        engine = matcher.into_engine();
    }
    let res = first_res.map_or(1.0, |(r, _)| r);
    let wrong_m = wrong_threshold_m(res);
    // Accepted but for the calibrated bars.
    let judged: Vec<NetSeen> = seen
        .iter()
        .filter(|s| s.fix.accepted)
        .map(|s| NetSeen {
            distance_m: score_distance(s.value, scale),
            distinctiveness: s.fix.distinctiveness,
            wrong: s.error_cells > wrong_m / res,
        })
        .collect();
    let bars = choose_net_bars(&judged, MAX_PREDICTED_DISTANCE_M);
    Ok(NetCalibration {
        max_distance_m: bars.max_distance_m,
        min_distinctiveness: bars.min_distinctiveness,
        accepted: bars.accepted,
        window_cells: plan.window_cells,
        wrong_m,
        fixes: seen.len(),
        dems: dems.iter().map(|(n, _)| n.clone()).collect(),
    })
}
