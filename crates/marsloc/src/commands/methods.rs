//! What the localizing verbs (`localize`, `evaluate`, `demo`) share: the
//! methods by name, the trained models they load, and the search options.

use anyhow::{Context, Result};
use clap::builder::TypedValueParser;
use clap::{Args, ValueEnum};
use marsloc_core::Raster;
use marsloc_core::io::{ReadOptions, read_dem};
use marsloc_core::localize::{Acceptance, check_fraction};
use marsloc_core::search::{
    DEFAULT_COARSE_STEP, DEFAULT_PARTICLES, DEFAULT_ROUNDS, Search, Strategy, YawSearch,
};
use std::path::Path;

pub use marsloc_core::matching::{Method, Models, matcher};

/// Parses `--method` and `--methods` values: core's method names, listed
/// in `--help`.
pub fn method_parser() -> impl clap::builder::TypedValueParser<Value = Method> {
    clap::builder::PossibleValuesParser::new(Method::ALL.map(Method::name))
        .map(|s| s.parse::<Method>().expect("a listed name"))
}

/// A search strategy, by name.
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum StrategyName {
    /// Every cell of the window.
    Full,
    /// A coarse grid, then every cell around its best candidate.
    Coarse,
    /// A particle filter.
    Particles,
}

/// The search options of `localize` and `evaluate`.
#[derive(Debug, Clone, Args)]
pub struct SearchArgs {
    /// Search strategy.
    #[arg(long, value_enum, default_value_t = StrategyName::Full)]
    pub search: StrategyName,
    /// Coarse search: the coarse grid's step, cells.
    #[arg(long, default_value_t = DEFAULT_COARSE_STEP as u64, value_parser = clap::value_parser!(u64).range(1..=64))]
    pub coarse_step: u64,
    /// Particle search: candidates per round.
    #[arg(long, default_value_t = DEFAULT_PARTICLES as u64, value_parser = clap::value_parser!(u64).range(4..=100_000))]
    pub particles: u64,
    /// Particle search: rounds.
    #[arg(long, default_value_t = DEFAULT_ROUNDS as u64, value_parser = clap::value_parser!(u64).range(1..=100))]
    pub rounds: u64,
    /// Yaw search: largest rotation of the local map tried either way,
    /// degrees (0: none); works with every strategy.
    #[arg(long, default_value_t = 0.0)]
    pub yaw_range: f64,
    /// Yaw search step, degrees.
    #[arg(long, default_value_t = 2.0)]
    pub yaw_step: f64,
}

impl SearchArgs {
    /// The search these options describe; `seed` seeds the particle filter.
    pub fn search(&self, seed: u64) -> Result<Search> {
        let strategy = match self.search {
            StrategyName::Full => Strategy::Full,
            StrategyName::Coarse => Strategy::CoarseToFine {
                step_cells: self.coarse_step as usize,
            },
            StrategyName::Particles => Strategy::Particles {
                particles: self.particles as usize,
                iterations: self.rounds as usize,
                seed,
            },
        };
        let yaw = if self.yaw_range == 0.0 {
            None
        } else {
            let y = YawSearch {
                range_deg: self.yaw_range,
                step_deg: self.yaw_step,
            };
            y.angles().context("--yaw-range/--yaw-step")?;
            Some(y)
        };
        Ok(Search::new(strategy).with_yaw(yaw))
    }
}

/// The acceptance options of `localize` and `evaluate`: the rules that
/// decide whether a fix is trusted. A dense model replaces the score
/// threshold and the feature criterion by its calibrated confidence.
#[derive(Debug, Clone, Args)]
pub struct AcceptanceArgs {
    /// Lowest best score to accept.
    #[arg(long, default_value_t = Acceptance::default().min_score, value_parser = finite_f32)]
    pub min_score: f32,
    /// Accept a best candidate on the window's outer ring (rejected by
    /// default: the true place may lie outside the window).
    #[arg(long)]
    pub accept_window_edge: bool,
    /// GA SLAM's feature criterion: the fewest local-map cells steeper than
    /// 0.1, as a fraction of its observed cells, to try a fix at all (0
    /// turns the criterion off, to see what a method does on flat ground).
    #[arg(long, default_value_t = Acceptance::default().min_feature_fraction, value_parser = fraction)]
    pub min_feature_fraction: f64,
}

impl AcceptanceArgs {
    /// The acceptance rules these options describe.
    pub fn acceptance(&self) -> Result<Acceptance> {
        Ok(Acceptance::with_options(
            Some(self.min_score),
            self.accept_window_edge,
            Some(self.min_feature_fraction),
        )?)
    }
}

/// A flag's number that must be finite.
fn finite_f32(s: &str) -> std::result::Result<f32, String> {
    match s.parse::<f32>() {
        Ok(v) if v.is_finite() => Ok(v),
        Ok(v) => Err(format!("must be a number, got {v}")),
        Err(e) => Err(e.to_string()),
    }
}

/// A flag's fraction, from 0 to 1.
fn fraction(s: &str) -> std::result::Result<f64, String> {
    check_fraction(s.parse::<f64>().map_err(|e| e.to_string())?)
}

/// Reads a DEM, the error naming the file once: the reader's I/O and
/// format errors carry it already, anything else gets it in front.
pub fn read(p: &Path) -> Result<Raster> {
    use marsloc_core::Error;
    match read_dem(p, &ReadOptions::default()) {
        Ok(dem) => Ok(dem.raster),
        Err(e @ (Error::Io { .. } | Error::Format { .. })) => Err(e.into()),
        Err(e) => Err(anyhow::Error::from(e).context(p.display().to_string())),
    }
}
