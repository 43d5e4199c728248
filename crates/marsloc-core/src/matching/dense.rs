//! The learned dense matcher (`--method dense`): census made learnable.
//!
//! Both maps go through the fully convolutional branches of a
//! [`DenseModel`]; the local descriptor
//! map (less its mean where the model says `centre_local`) is correlated
//! over the window's by FFT (all channels, one inverse transform), and each
//! score is divided by the local map's observed cells, so scores lie in
//! -1..1. One pass gives the whole score map. The
//! prior is snapped (by at most half a cell) so that the window lies on
//! whole orbital cells, as the training windows do.
//!
//! With a descriptor cache ([`DenseMatcher::with_cache`], `marsloc embed`)
//! the window's descriptors are cut from the precomputed map of the whole
//! orbital DEM instead of being computed per fix.
//!
//! Acceptance is the network's own: the peak's margin over its strongest
//! rival, at the softmax temperature the network was trained with, gives a
//! confidence ([`confidence`]), and a fix is accepted when it reaches the
//! threshold the training calibrated on validation maps (`model.toml`,
//! `[calibration]`). GA SLAM's fixed feature criterion is not applied to
//! this matcher: the network judges from the map itself whether the place
//! is recognisable.

use super::correlate::MapShape;
use super::ncc::CcorrPlan;
use super::{Confidence, Matcher, ScoreMap};
use crate::engine::dense::{DenseModel, centre_descriptors, dense_input};
use crate::engine::descriptors::DescriptorMap;
use crate::error::{Error, Result};
use crate::raster::Raster;
use std::path::Path;

/// A trained dense model as a [`Matcher`].
pub struct DenseMatcher {
    model: DenseModel,
    /// The orbital map's descriptors, precomputed (`marsloc embed`).
    cache: Option<DescriptorMap>,
}

impl DenseMatcher {
    /// Wraps a loaded model.
    pub fn new(model: DenseModel) -> Self {
        Self { model, cache: None }
    }

    /// Takes the orbital map's descriptors from `cache` (made by
    /// [`DescriptorMap::build`] for `global` with this model; refused
    /// otherwise, naming `path`) instead of running the global branch per
    /// fix. The matcher then localizes on `global` only.
    pub fn with_cache(
        mut self,
        cache: DescriptorMap,
        global: &Raster,
        path: &Path,
    ) -> Result<Self> {
        cache.check(&self.model, global, path)?;
        self.cache = Some(cache);
        Ok(self)
    }

    /// The model.
    pub fn model(&self) -> &DenseModel {
        &self.model
    }

    /// The local map's descriptors and its observed cell count.
    fn local_descriptors(&self, local: &Raster) -> Result<(Vec<f32>, usize)> {
        let cfg = &self.model.file.dense;
        let (w, h) = (local.width(), local.height());
        let input = dense_input(local.data(), w, h, local.resolution_m(), cfg.slope_scale);
        let observed = input[2 * w * h..].iter().filter(|&&m| m > 0.0).count();
        if observed == 0 {
            return Err(Error::invalid(
                "the local map has no observed cell with all eight neighbours observed",
            ));
        }
        let mut ld = self.model.local().descriptors(&input, w, h);
        if cfg.centre_local {
            centre_descriptors(&mut ld, &input[2 * w * h..]);
        }
        Ok((ld, observed))
    }
}

impl Matcher for DenseMatcher {
    fn name(&self) -> &str {
        "dense"
    }
    fn score_range(&self) -> (f32, f32) {
        (-1.0, 1.0)
    }

    fn score_map(
        &self,
        local: &Raster,
        global: &Raster,
        prior: (f64, f64),
        window_m: f64,
    ) -> Result<ScoreMap> {
        let m = self.model.file.dense.margin();
        // Snap the prior so that the region lies on whole orbital cells: the
        // descriptors are then those of the orbital map itself (as in
        // training), never of a resampled copy.
        let res = global.resolution_m();
        let size = ((window_m / res).round() as usize).max(1);
        let (half_w, half_h) = (
            (size + local.width() - 1 + 2 * m) as f64 / 2.0,
            (size + local.height() - 1 + 2 * m) as f64 / 2.0,
        );
        let (c, r) = global.world_to_pixel(prior.0, prior.1);
        let prior =
            global.pixel_to_world((c - half_w).round() + half_w, (r - half_h).round() + half_h);
        let (size, region) = super::search_region(local, global, prior, window_m, m)?;
        let (ld, observed) = self.local_descriptors(local)?;
        let cfg = &self.model.file.dense;
        let (fw, fh) = (region.width(), region.height());
        let (rw, rh) = (fw - 2 * m, fh - 2 * m);
        let d = cfg.descriptor;
        let gd = match &self.cache {
            Some(cache) => {
                if (cache.header.width, cache.header.height) != (global.width(), global.height()) {
                    return Err(Error::invalid(format!(
                        "the descriptor cache is for a {} x {} map, not this {} x {} one",
                        cache.header.width,
                        cache.header.height,
                        global.width(),
                        global.height()
                    )));
                }
                // The region proper starts `m` cells inside the cut one,
                // whose corner lies on a whole cell (the snapped prior).
                let (c, r) = global.world_to_pixel(prior.0, prior.1);
                let (c0, r0) = ((c - half_w).round() as i64, (r - half_h).round() as i64);
                cache.crop(c0 + m as i64, r0 + m as i64, rw, rh)
            }
            None => {
                let input = dense_input(
                    region.data(),
                    fw,
                    fh,
                    region.resolution_m(),
                    cfg.slope_scale,
                );
                let full = self.model.global().descriptors(&input, fw, fh);
                // Crop the margin: the descriptors of the region proper.
                let mut gd = Vec::with_capacity(d * rw * rh);
                for k in 0..d {
                    for r in m..m + rh {
                        gd.extend_from_slice(&full[k * fw * fh + r * fw + m..][..rw]);
                    }
                }
                gd
            }
        };
        let shape = MapShape {
            channels: d,
            height: local.height(),
            width: local.width(),
        };
        let mut scores = CcorrPlan::shared(rw, rh).ccorr_channels(&gd, &ld, shape)?;
        let inv = 1.0 / observed as f32;
        scores.iter_mut().for_each(|s| *s *= inv);
        Ok(ScoreMap {
            size,
            step_m: global.resolution_m(),
            prior,
            scores,
        })
    }

    fn has_own_acceptance(&self) -> bool {
        self.model.file.calibration.is_some()
    }

    fn confidence(&self, map: &ScoreMap) -> Option<Confidence> {
        let c = self.model.file.calibration?;
        Some(Confidence {
            value: confidence(map, self.model.file.temperature, c.radius_cells),
            min: c.min_confidence,
        })
    }
}

/// The dense matcher's confidence in the best candidate of a score map:
/// `1 - exp(-T * gap)`, with `gap` the best score minus the best score
/// farther than `radius_cells` from it and `T` the temperature the model
/// learned with its softmax. `T * gap` is the log-odds of the peak against
/// its strongest rival under that softmax, so the confidence does not
/// depend on the window's size; 0 means another place matches as well.
pub fn confidence(map: &ScoreMap, temperature: f32, radius_cells: f64) -> f32 {
    let gap = map.distinctiveness(radius_cells * map.step_m);
    if gap.is_finite() {
        1.0 - (-temperature * gap.max(0.0)).exp()
    } else {
        0.0
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::engine::dense::tests::random_model;
    use crate::sim::terrain::{TerrainConfig, synthesize};
    use crate::window::window_at_world;

    #[test]
    fn a_centred_template_scores_otherwise_and_still_finds_an_exact_crop() {
        let dem = synthesize(&TerrainConfig {
            width: 160,
            height: 160,
            seed: 4,
            ..TerrainConfig::default()
        })
        .unwrap();
        let (prior, truth) = ((80.0, 80.0), (86.0, 75.0));
        let local = window_at_world(&dem, truth.0, truth.1, 32, 32).unwrap();
        // One set of weights, so the crop's descriptors are the window's.
        let plain = DenseMatcher::new(random_model(true));
        let mut model = random_model(true);
        model.file.dense.centre_local = true;
        let centred = DenseMatcher::new(model);
        let a = plain.score_map(&local, &dem, prior, 41.0).unwrap();
        let b = centred.score_map(&local, &dem, prior, 41.0).unwrap();
        for map in [&a, &b] {
            let (i, j, _) = map.best();
            assert_eq!(map.position(i, j), truth);
        }
        // The mean descriptor no longer counts, so every score moved.
        let moved = a
            .scores
            .iter()
            .zip(&b.scores)
            .filter(|(x, y)| (*x - *y).abs() > 1e-4);
        assert!(moved.count() > a.scores.len() * 9 / 10);
    }
}
