//! The localization methods by name, and loading the matcher of one: what
//! the CLI's `--method` and the Python package's `method=` both use.

use super::dense::DenseMatcher;
use super::net::NetMatcher;
use super::{CensusMatcher, Matcher, NccMatcher};
use crate::engine::Engine;
use crate::engine::dense::DenseModel;
use crate::engine::descriptors::DescriptorMap;
use crate::engine::embed::EmbeddingMap;
use crate::error::{Error, Result};
use crate::model::ModelInfo;
use crate::raster::Raster;
use crate::search::Search;
use std::fmt;
use std::path::Path;
use std::str::FromStr;

/// A localization method.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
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
    /// Every method, in the order help texts list them.
    pub const ALL: [Method; 4] = [Method::Dense, Method::Nn, Method::Ncc, Method::Census];

    /// The name reports, flags and Python use.
    pub fn name(self) -> &'static str {
        match self {
            Method::Dense => "dense",
            Method::Nn => "nn",
            Method::Ncc => "ncc",
            Method::Census => "census",
        }
    }

    /// Whether the method needs a trained model.
    pub fn is_learned(self) -> bool {
        matches!(self, Method::Dense | Method::Nn)
    }
}

impl fmt::Display for Method {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

impl FromStr for Method {
    type Err = Error;

    fn from_str(s: &str) -> Result<Self> {
        Method::ALL
            .into_iter()
            .find(|m| m.name() == s)
            .ok_or_else(|| {
                Error::invalid(format!(
                    "unknown method {s:?}: use dense, nn, ncc or census"
                ))
            })
    }
}

/// Loads the matcher of `method` for localizing on `global`: `model` is
/// the model directory a learned method needs, `cache` the orbital map's
/// cache made by `marsloc embed` with it (checked against `global` and the
/// model).
pub fn load_matcher(
    method: Method,
    model: Option<&Path>,
    cache: Option<&Path>,
    global: &Raster,
) -> Result<Box<dyn Matcher>> {
    let needs = |what: &str| {
        Error::invalid(format!(
            "--method {method} needs --model DIR ({what} written by marsloc train)"
        ))
    };
    Ok(match method {
        Method::Ncc => Box::new(NccMatcher),
        Method::Census => Box::new(CensusMatcher),
        Method::Nn => {
            let dir = model.ok_or_else(|| needs("a directory"))?;
            let mut m = NetMatcher::new(Engine::load(dir)?);
            if let Some(e) = cache {
                m = m.with_cache(EmbeddingMap::load(e)?, global, e)?;
            }
            Box::new(m)
        }
        Method::Dense => {
            let dir = model.ok_or_else(|| needs("a dense model"))?;
            let mut m = DenseMatcher::new(DenseModel::load(dir)?);
            if let Some(d) = cache {
                m = m.with_cache(DescriptorMap::open(d)?, global, d)?;
            }
            Box::new(m)
        }
    })
}

/// The trained models a run may use, by method: what `--model`,
/// `--dense-model` and `--embeddings` give.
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
    /// `model` serves whichever learned method is asked for, `dense` the
    /// dense one when both are; the cache `embeddings` goes to the method
    /// whose file it is (told by its first bytes).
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

    /// The cache `method` uses, if one was given.
    pub fn cache(&self, method: Method) -> Option<&'a Path> {
        match method {
            Method::Nn => self.embeddings,
            Method::Dense => self.descriptors,
            Method::Ncc | Method::Census => None,
        }
    }

    /// Refuses, before any map is read, a cache of `methods` that another
    /// model made: each learned method's model is loaded and its cache's
    /// header checked against it. What needs the orbital map (its
    /// fingerprint) is checked again when the matcher is loaded.
    pub fn check_caches(&self, methods: &[Method]) -> Result<()> {
        for &m in methods {
            let (Some(dir), Some(cache)) = (self.dir(m), self.cache(m)) else {
                continue;
            };
            match m {
                Method::Nn => {
                    EmbeddingMap::read_header(cache)?.check_model(&Engine::load(dir)?, cache)?
                }
                Method::Dense => DescriptorMap::open(cache)?
                    .header
                    .check_model(&DenseModel::load(dir)?, cache)?,
                Method::Ncc | Method::Census => {}
            }
        }
        Ok(())
    }

    /// Refuses, before any map is read or case simulated, a search that a
    /// method of `methods` cannot use ([`Search::check_for`]): a dense
    /// model with its own calibrated acceptance needs the full search's
    /// score map. [`crate::eval::evaluate`] checks it again on the loaded
    /// matchers, for callers that come to it directly.
    pub fn check_search(&self, methods: &[Method], search: &Search) -> Result<()> {
        for &m in methods {
            if let (Method::Dense, Some(dir)) = (m, self.dir(m)) {
                search.check_for(&DenseMatcher::new(DenseModel::load(dir)?))?;
            }
        }
        Ok(())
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

/// Loads the matcher of `method` with its model and cache from `models`,
/// for localizing on `global`.
pub fn matcher(method: Method, models: &Models, global: &Raster) -> Result<Box<dyn Matcher>> {
    load_matcher(method, models.dir(method), models.cache(method), global)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn methods_read_back_from_their_names_and_refuse_others() {
        for m in Method::ALL {
            assert_eq!(m.name().parse::<Method>().unwrap(), m);
        }
        let err = "sift".parse::<Method>().unwrap_err().to_string();
        assert!(err.contains("unknown method \"sift\""), "{err}");
    }
}
