//! The network as a [`Matcher`]: the score of a candidate is
//! `1 - tanh(d / scale)` for the predicted distance `d` between the local
//! map and the orbital patch centred there.
//!
//! The local branch runs once per fix; the orbital patches of the
//! candidates run through the global branch in batches, and only the
//! comparison is per candidate. (The thesis ran the whole network per
//! candidate.) It runs on the onboard [`Engine`], so a flight-software
//! build localizes with the network without burn.
//!
//! A fix is accepted when the best candidate is predicted close enough
//! and stands out enough from its rivals: within the bars `marsloc
//! calibrate` chose on terrain the model never saw (`[calibration]` in
//! `model.toml`: a distance, and a distinctiveness where one helped), or
//! within [`MAX_PREDICTED_DISTANCE_M`] for a model not calibrated.

use super::{Matcher, ScoreMap};
use crate::Raster;
use crate::engine::embed::{EmbeddingMap, Projection, global_patch};
use crate::engine::input::local_input;
use crate::engine::{Engine, Side};
use crate::{Error, Result};
use std::sync::Mutex;

/// A trained network ready to score candidates.
pub struct NetMatcher {
    engine: Mutex<Engine>,
    cache: Option<EmbeddingMap>,
    /// True while calibrating: no calibrated bar applies.
    calibrating: bool,
    /// Orbital patches per engine call.
    pub batch: usize,
}

impl NetMatcher {
    /// Wraps a loaded engine; its `scale_m` is the score scale.
    pub fn new(engine: Engine) -> Self {
        Self {
            engine: Mutex::new(engine),
            cache: None,
            calibrating: false,
            batch: 256,
        }
    }

    /// Uses precomputed global embeddings (`marsloc embed`) of the orbital
    /// map `global`; refuses a cache made by another model or of another
    /// map ([`EmbeddingMap::check`]).
    pub fn with_cache(
        mut self,
        cache: EmbeddingMap,
        global: &Raster,
        path: &std::path::Path,
    ) -> Result<Self> {
        cache.check(&self.lock(), global, path)?;
        self.cache = Some(cache);
        Ok(self)
    }

    /// The engine back, without its cache (to embed another map with it).
    pub fn into_engine(self) -> Engine {
        self.engine.into_inner().unwrap_or_else(|e| e.into_inner())
    }

    /// Judges fixes with neither a distance bar nor a calibrated
    /// distinctiveness, only the acceptance's own rules: what calibration
    /// does to choose those bars.
    pub fn for_calibration(mut self) -> Self {
        self.calibrating = true;
        self
    }

    /// The largest predicted distance of a best candidate that is accepted,
    /// metres: the calibrated one (`model.toml`'s `[calibration]`), else
    /// [`MAX_PREDICTED_DISTANCE_M`]; infinite while calibrating.
    pub fn max_distance_m(&self) -> f64 {
        if self.calibrating {
            return f64::INFINITY;
        }
        self.lock()
            .calibration()
            .map_or(MAX_PREDICTED_DISTANCE_M, |c| c.max_distance_m)
    }

    fn lock(&self) -> std::sync::MutexGuard<'_, Engine> {
        // A panic while holding the lock leaves the arenas in an unknown
        // state, but every call overwrites them before reading.
        self.engine.lock().unwrap_or_else(|e| e.into_inner())
    }

    fn prepared_local(&self, local: &Raster, n: usize) -> Result<Vec<f32>> {
        if local.width() != n || local.height() != n {
            return Err(Error::invalid(format!(
                "the local map is {} x {} cells; the network takes {n} x {n}",
                local.width(),
                local.height()
            )));
        }
        local_input(local)
    }
}

/// The network must predict its best candidate within this distance of
/// the local map for a fix to be accepted, metres, until calibration
/// (`marsloc calibrate`, recorded in `model.toml`) sets a lower bar.
pub const MAX_PREDICTED_DISTANCE_M: f64 = 5.0;

/// The score of a predicted distance `d` at the score scale `scale_m`:
/// `1 - tanh(d / scale)`, 1 for "here", falling to 0 far away.
pub fn distance_score(d_m: f64, scale_m: f64) -> f32 {
    1.0 - (d_m.max(0.0) / scale_m).tanh() as f32
}

/// The predicted distance, metres, of a score made by [`distance_score`].
pub fn score_distance(score: f32, scale_m: f64) -> f64 {
    let t = (1.0 - f64::from(score)).clamp(0.0, 1.0);
    if t >= 1.0 {
        f64::INFINITY
    } else {
        t.atanh() * scale_m
    }
}

impl Matcher for NetMatcher {
    fn name(&self) -> &str {
        "nn"
    }
    fn score_range(&self) -> (f32, f32) {
        (0.0, 1.0)
    }

    /// The local cell size the model was trained at (`model.toml`'s
    /// `[resolution]`), on an orbital map at the trained orbital cell size
    /// (an error otherwise); a model that records none takes the orbital
    /// map's.
    fn local_resolution_m(&self, global_resolution_m: f64) -> Result<f64> {
        match self.lock().resolution() {
            Some(r) => r.local_on(global_resolution_m),
            None => Ok(global_resolution_m),
        }
    }

    /// The score of [`NetMatcher::max_distance_m`]: a network that puts no
    /// candidate that close to the local map has not recognised the place,
    /// however its scores rank (0.68 for 5 m at the thesis's 15 m scale).
    fn min_score_floor(&self) -> f32 {
        distance_score(self.max_distance_m(), self.lock().scale_m())
    }

    /// The calibrated distinctiveness, when the model has one and this
    /// matcher is not calibrating.
    fn min_distinctiveness_floor(&self) -> f32 {
        let calibrated = self
            .lock()
            .calibration()
            .and_then(|c| c.min_distinctiveness);
        match calibrated {
            Some(g) if !self.calibrating => g,
            _ => f32::NEG_INFINITY,
        }
    }

    /// `scale * atanh(1 - score)` ([`score_distance`]).
    fn predicted_distance_m(&self, score: f32) -> Option<f64> {
        Some(score_distance(score, self.lock().scale_m()))
    }

    fn score_map(
        &self,
        local: &Raster,
        global: &Raster,
        prior: (f64, f64),
        window_m: f64,
    ) -> Result<ScoreMap> {
        let step = global.resolution_m();
        let size = ((window_m / step).round() as usize).max(1);
        // Candidates on cell centres, like the correlation matchers' (and the cache's).
        let (c, r) = global.world_to_pixel(prior.0, prior.1);
        let off = if size.is_multiple_of(2) { 0.0 } else { 0.5 };
        let snapped = global.pixel_to_world((c - off).round() + off, (r - off).round() + off);
        let mut map = ScoreMap {
            size,
            step_m: step,
            prior: snapped,
            scores: Vec::new(),
        };
        let pts: Vec<(f64, f64)> = (0..size * size)
            .map(|k| map.position(k % size, k / size))
            .collect();
        map.scores = self.score_points(local, global, &pts)?;
        Ok(map)
    }

    fn score_points(
        &self,
        local: &Raster,
        global: &Raster,
        points: &[(f64, f64)],
    ) -> Result<Vec<f32>> {
        let mut engine = self.lock();
        let (l, g) = (engine.cells(Side::Local), engine.cells(Side::Global));
        let mut el = vec![0.0; engine.embedding_len(Side::Local)];
        engine.embed(Side::Local, &self.prepared_local(local, l)?, &mut el)?;
        let dim = engine.embedding_len(Side::Global);
        let scale = engine.scale_m();
        // A projected cache scores every candidate, cached or not, by the
        // projection's distance estimate, so that one map holds one kind of score.
        let projection = self.cache.as_ref().and_then(|c| c.projection.as_ref());
        let local_z = projection.map(|p| {
            let mut z = vec![0.0; p.dims];
            let r = p.project(&el, &mut z);
            z.push(r);
            z
        });
        let width = self.cache.as_ref().map_or(dim, |c| c.width());
        let prepared = engine.prepare_local(&el);
        let to_score = |d: f32| distance_score(f64::from(d), scale);
        // A learned head can predict a distance under 0; it means "here",
        // so scores stay in 0..1. `stored` is a cache entry (projected or not).
        let stored = |engine: &Engine, e: &[f32]| match &local_z {
            Some(z) => {
                let d = z.len() - 1;
                to_score(Projection::distance(&z[..d], z[d], &e[..d], e[d]))
            }
            None => to_score(engine.compare_prepared(&prepared, e)),
        };
        let computed = |engine: &Engine, eg: &[f32]| match projection {
            Some(p) => {
                let mut z = vec![0.0; p.dims + 1];
                z[p.dims] = p.project(eg, &mut z[..p.dims]);
                stored(engine, &z)
            }
            None => to_score(engine.compare_prepared(&prepared, eg)),
        };
        // Candidates on the cache's grid are scored straight from it; the
        // rest go through the global branch in batches.
        let mut scores = vec![0f32; points.len()];
        let mut missing = Vec::new();
        for (k, &(x, y)) in points.iter().enumerate() {
            match self.cache.as_ref().and_then(|c| c.at(x, y)) {
                Some(e) if e.len() == width => scores[k] = stored(&engine, e),
                _ => missing.push(k),
            }
        }
        let mut data = Vec::with_capacity(self.batch.max(1) * g * g);
        let mut out = vec![0.0; self.batch.max(1) * dim];
        for chunk in missing.chunks(self.batch.max(1)) {
            data.clear();
            for &k in chunk {
                data.extend(global_patch(global, points[k], g)?);
            }
            let out = &mut out[..chunk.len() * dim];
            engine.embed(Side::Global, &data, out)?;
            for (eg, &k) in out.chunks_exact(dim).zip(chunk) {
                scores[k] = computed(&engine, eg);
            }
        }
        Ok(scores)
    }
}
