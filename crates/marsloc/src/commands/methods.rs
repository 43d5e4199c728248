//! What the localizing verbs (`localize`, `evaluate`, `demo`) share: the
//! methods by name, the trained models they load, and the search options.

use anyhow::{Context, Result};
use clap::builder::TypedValueParser;
use clap::{Args, ValueEnum};
use marsloc_core::Raster;
use marsloc_core::io::{ReadOptions, read_dem};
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
