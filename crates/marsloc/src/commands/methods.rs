//! What the localizing verbs (`localize`, `evaluate`, `demo`) share: the
//! methods by name, the trained models they load, and the search options.

use anyhow::{Context, Result, bail};
use clap::{Args, ValueEnum};
use marsloc_core::Raster;
use marsloc_core::engine::Engine;
use marsloc_core::engine::dense::DenseModel;
use marsloc_core::engine::descriptors::DescriptorMap;
use marsloc_core::engine::embed::EmbeddingMap;
use marsloc_core::io::{ReadOptions, read_dem};
use marsloc_core::matching::dense::DenseMatcher;
use marsloc_core::matching::net::NetMatcher;
use marsloc_core::matching::{CensusMatcher, Matcher, NccMatcher};
use marsloc_core::model::ModelInfo;
use marsloc_core::search::{Search, Strategy, YawSearch};
use std::path::Path;

/// A localization method.
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum Method {
    /// The learned dense matcher (needs a dense model).
    Dense,
    /// The thesis's Siamese network (needs a Siamese model).
    Nn,
    /// GA SLAM's NCC of gradient magnitudes.
    Ncc,
    /// Census codes of the gradient images.
    Census,
}

impl Method {
    /// The name reports use.
    pub fn name(self) -> &'static str {
        match self {
            Method::Dense => "dense",
            Method::Nn => "nn",
            Method::Ncc => "ncc",
            Method::Census => "census",
        }
    }
}

/// The trained models a run may use, by method.
#[derive(Debug, Clone, Copy, Default)]
pub struct Models<'a> {
    /// The thesis's network (`nn`).
    pub nn: Option<&'a Path>,
    /// The dense matcher (`dense`).
    pub dense: Option<&'a Path>,
    /// The nn method's global-embedding cache (`marsloc embed` with a
    /// Siamese model).
    pub embeddings: Option<&'a Path>,
    /// The dense method's descriptor cache (`marsloc embed` with a dense
    /// model).
    pub descriptors: Option<&'a Path>,
}

impl<'a> Models<'a> {
    /// From a verb's flags: `--model` serves whichever learned method is
    /// asked for, `--dense-model` the dense one when both are; the cache
    /// given with `--embeddings` goes to the method whose file it is (told
    /// by its first bytes).
    pub fn of(
        model: Option<&'a Path>,
        dense: Option<&'a Path>,
        embeddings: Option<&'a Path>,
    ) -> Self {
        let is_dense = embeddings.is_some_and(DescriptorMap::sniff);
        Self {
            nn: model,
            dense: dense.or(model),
            embeddings: embeddings.filter(|_| !is_dense),
            descriptors: embeddings.filter(|_| is_dense),
        }
    }

    /// The model directory `method` uses, if it uses one.
    pub fn dir(&self, method: Method) -> Option<&'a Path> {
        match method {
            Method::Nn => self.nn,
            Method::Dense => self.dense,
            Method::Ncc | Method::Census => None,
        }
    }

    /// The fingerprinted models of `methods`, for reports.
    pub fn infos(&self, methods: &[Method]) -> Result<Vec<(String, ModelInfo)>> {
        methods
            .iter()
            .filter_map(|&m| self.dir(m).map(|d| (m, d)))
            .map(|(m, d)| Ok((m.name().to_string(), ModelInfo::of(d)?)))
            .collect()
    }
}

/// Loads the matcher of `method` for localizing on `global` (a cache is
/// checked against it).
pub fn matcher(method: Method, models: &Models, global: &Raster) -> Result<Box<dyn Matcher>> {
    Ok(match method {
        Method::Ncc => Box::new(NccMatcher),
        Method::Census => Box::new(CensusMatcher),
        Method::Nn => {
            let Some(m) = models.nn else {
                bail!("--method nn needs --model DIR (a directory written by marsloc train)");
            };
            let mut m = NetMatcher::new(Engine::load(m)?);
            if let Some(e) = models.embeddings {
                m = m.with_cache(EmbeddingMap::load(e)?, global, e)?;
            }
            Box::new(m)
        }
        Method::Dense => {
            let Some(m) = models.dense else {
                bail!(
                    "--method dense needs --model DIR (or --dense-model DIR): a dense model written by marsloc train"
                );
            };
            let mut m = DenseMatcher::new(DenseModel::load(m)?);
            if let Some(d) = models.descriptors {
                m = m.with_cache(DescriptorMap::load(d)?, global, d)?;
            }
            Box::new(m)
        }
    })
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
    #[arg(long, default_value_t = 4, value_parser = clap::value_parser!(u64).range(1..=64))]
    pub coarse_step: u64,
    /// Particle search: candidates per round.
    #[arg(long, default_value_t = 200, value_parser = clap::value_parser!(u64).range(4..=100_000))]
    pub particles: u64,
    /// Particle search: rounds.
    #[arg(long, default_value_t = 6, value_parser = clap::value_parser!(u64).range(1..=100))]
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

/// Reads a DEM, the error naming the file.
pub fn read(p: &Path) -> Result<Raster> {
    Ok(read_dem(p, &ReadOptions::default())
        .with_context(|| format!("{}", p.display()))?
        .raster)
}
