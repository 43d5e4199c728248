//! Classical matchers of a local map against the orbital map.
//!
//! A score map holds, for every candidate position of the local map's centre
//! on a grid around a prior position, how well the local map matches the
//! orbital map there (higher is better). [`ncc_score_map`] is GA SLAM's
//! matcher: Sobel gradient magnitudes of both maps, NaN as 0, normalized
//! cross-correlation. [`census_score_map`] compares census codes of the same
//! gradient images, which only keep the order of neighbouring values.

pub mod census;
pub mod correlate;
pub mod dense;
pub mod ncc;

use crate::error::{Error, Result};
use crate::gradient::sobel_magnitude;
use crate::raster::Raster;
use crate::window::window_at_world;
use ncc::{Grid, ccorr_normed};

/// Scores over a square grid of candidate centres around a prior position.
#[derive(Debug, Clone, PartialEq)]
pub struct ScoreMap {
    /// Candidates per side.
    pub size: usize,
    /// Distance between candidates, metres.
    pub step_m: f64,
    /// World position of the candidate at the grid centre (the prior).
    pub prior: (f64, f64),
    /// Scores, row-major from the north-west candidate.
    pub scores: Vec<f32>,
}

impl ScoreMap {
    /// World position of candidate (`i`, `j`).
    pub fn position(&self, i: usize, j: usize) -> (f64, f64) {
        let half = (self.size as f64 - 1.0) / 2.0;
        (
            self.prior.0 + (i as f64 - half) * self.step_m,
            self.prior.1 - (j as f64 - half) * self.step_m,
        )
    }

    /// How much the best peak stands out: its score minus the best score
    /// farther than `radius_m` from it (the whole best score when nothing is
    /// that far). Near 0 means another place matches as well.
    pub fn distinctiveness(&self, radius_m: f64) -> f32 {
        let (bi, bj, best) = self.best();
        let r = radius_m / self.step_m;
        let other = (0..self.scores.len())
            .filter(|k| {
                let (di, dj) = (
                    (k % self.size) as f64 - bi as f64,
                    (k / self.size) as f64 - bj as f64,
                );
                di.hypot(dj) > r
            })
            .map(|k| self.scores[k])
            .fold(f32::NEG_INFINITY, f32::max);
        if other.is_finite() {
            best - other
        } else {
            best
        }
    }

    /// The best candidate: (i, j, score).
    pub fn best(&self) -> (usize, usize, f32) {
        let (k, s) = self
            .scores
            .iter()
            .enumerate()
            .max_by(|a, b| a.1.total_cmp(b.1))
            .map(|(k, s)| (k, *s))
            .unwrap_or((0, f32::NAN));
        (k % self.size, k / self.size, s)
    }
}

fn gradient_zero_nan(r: &Raster) -> Result<Vec<f32>> {
    Ok(sobel_magnitude(r)?
        .into_data()
        .into_iter()
        .map(|v| if v.is_nan() { 0.0 } else { v })
        .collect())
}

/// GA SLAM's score map: the local map (at the global map's resolution)
/// correlated against the global map at every cell of a `window_m` square
/// around `prior`, one candidate per global cell.
pub fn ncc_score_map(
    local: &Raster,
    global: &Raster,
    prior: (f64, f64),
    window_m: f64,
) -> Result<ScoreMap> {
    let (size, region) = search_region(local, global, prior, window_m, 0)?;
    let (lw, lh) = (local.width(), local.height());
    let image = gradient_zero_nan(&region)?;
    let templ = gradient_zero_nan(local)?;
    let scores = ccorr_normed(
        &Grid {
            data: &image,
            width: region.width(),
            height: region.height(),
        },
        &Grid {
            data: &templ,
            width: lw,
            height: lh,
        },
    )?;
    Ok(ScoreMap {
        size,
        step_m: global.resolution_m(),
        prior,
        scores,
    })
}

/// Checks a search and cuts the global region holding every placement (the
/// window plus the local map, plus `margin` cells on every side); returns
/// the candidates per side and the region.
pub(crate) fn search_region(
    local: &Raster,
    global: &Raster,
    prior: (f64, f64),
    window_m: f64,
    margin: usize,
) -> Result<(usize, Raster)> {
    let res = global.resolution_m();
    if (local.resolution_m() - res).abs() > 1e-6 * res {
        return Err(Error::invalid(format!(
            "local map at {} m and global map at {res} m: resample the local map first",
            local.resolution_m()
        )));
    }
    if local.stats().valid == 0 {
        return Err(Error::invalid("the local map holds no valid cell"));
    }
    if !global.contains_world(prior.0, prior.1) {
        return Err(Error::invalid(format!(
            "prior ({}, {}) lies outside the global map",
            prior.0, prior.1
        )));
    }
    if !(window_m.is_finite() && window_m > 0.0) {
        return Err(Error::invalid(format!(
            "search window must be positive, got {window_m} m"
        )));
    }
    let size = ((window_m / res).round() as usize).max(1);
    let (rw, rh) = (
        size + local.width() - 1 + 2 * margin,
        size + local.height() - 1 + 2 * margin,
    );
    Ok((size, window_at_world(global, prior.0, prior.1, rw, rh)?))
}

/// Census-transform score map over the same candidates as [`ncc_score_map`]:
/// census codes of both gradient-magnitude images (NaN kept as no data),
/// scored by the fraction of agreeing bits.
pub fn census_score_map(
    local: &Raster,
    global: &Raster,
    prior: (f64, f64),
    window_m: f64,
) -> Result<ScoreMap> {
    let (size, region) = search_region(local, global, prior, window_m, 0)?;
    let (lw, lh) = (local.width(), local.height());
    let image = sobel_magnitude(&region)?;
    let templ = sobel_magnitude(local)?;
    let ci = census::census_transform(&Grid {
        data: image.data(),
        width: region.width(),
        height: region.height(),
    });
    let ct = census::census_transform(&Grid {
        data: templ.data(),
        width: lw,
        height: lh,
    });
    let scores = census::census_scores(&ci, region.width(), region.height(), &ct, lw, lh)?;
    Ok(ScoreMap {
        size,
        step_m: global.resolution_m(),
        prior,
        scores,
    })
}

/// Yaw hypotheses tried by [`score_map_with_yaw`]: every `step_deg` within
/// plus or minus `range_deg`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct YawSearch {
    /// Largest rotation tried either way, degrees.
    pub range_deg: f64,
    /// Rotation step, degrees.
    pub step_deg: f64,
}

impl YawSearch {
    /// The rotations tried, degrees, from `-range_deg` to `+range_deg`.
    pub fn angles(&self) -> Result<Vec<f64>> {
        if !(self.range_deg >= 0.0
            && self.step_deg > 0.0
            && self.range_deg / self.step_deg <= 3600.0)
        {
            return Err(Error::invalid(format!(
                "yaw search needs range >= 0 and a positive step (got {} and {})",
                self.range_deg, self.step_deg
            )));
        }
        let n = (self.range_deg / self.step_deg).floor() as i64;
        Ok((-n..=n).map(|k| k as f64 * self.step_deg).collect())
    }
}

/// `raster` rotated by `yaw_deg` (counter-clockwise seen from above) about
/// its centre, bilinear, NaN where the rotation reaches outside.
pub fn rotated(raster: &Raster, yaw_deg: f64) -> Result<Raster> {
    if yaw_deg == 0.0 {
        return Ok(raster.clone());
    }
    let (w, h) = (raster.width(), raster.height());
    let (cx, cy) = ((w as f64 - 1.0) / 2.0, (h as f64 - 1.0) / 2.0);
    let (s, c) = yaw_deg.to_radians().sin_cos();
    let data = (0..h)
        .flat_map(|j| (0..w).map(move |i| (i, j)))
        .map(|(i, j)| {
            // Output (i, j) reads the input at the inverse rotation; rows grow southward.
            let (dx, dy) = (i as f64 - cx, cy - j as f64);
            let (sx, sy) = (c * dx + s * dy, -s * dx + c * dy);
            crate::window::sample_bilinear(raster, cx + sx, cy - sy)
        })
        .collect();
    raster.with_data(data)
}

/// A score map with a yaw search: `score` run on the local map rotated by
/// each angle of `yaw`, keeping per candidate the best score; also returns
/// the angle that gave it.
pub fn score_map_with_yaw(
    local: &Raster,
    yaw: &YawSearch,
    mut score: impl FnMut(&Raster) -> Result<ScoreMap>,
) -> Result<(ScoreMap, Vec<f64>)> {
    let mut best: Option<(ScoreMap, Vec<f64>)> = None;
    for angle in yaw.angles()? {
        let map = score(&rotated(local, angle)?)?;
        match best.as_mut() {
            None => best = Some((map.clone(), vec![angle; map.scores.len()])),
            Some((b, angles)) => {
                for ((bs, ba), &s) in b.scores.iter_mut().zip(angles.iter_mut()).zip(&map.scores) {
                    if s > *bs {
                        *bs = s;
                        *ba = angle;
                    }
                }
            }
        }
    }
    best.ok_or_else(|| Error::invalid("no yaw to try"))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::sim::terrain::{TerrainConfig, synthesize};

    #[test]
    fn ncc_finds_an_exact_crop_at_its_offset() {
        let dem = synthesize(&TerrainConfig {
            width: 300,
            height: 300,
            seed: 11,
            ..Default::default()
        })
        .unwrap();
        // The local map: an exact 60 x 60 crop centred 7 m east and 4 m south of the prior.
        let prior = (150.0, 150.0);
        let truth = (157.0, 146.0);
        let local = window_at_world(&dem, truth.0, truth.1, 60, 60).unwrap();
        let map = ncc_score_map(&local, &dem, prior, 41.0).unwrap();
        let (i, j, s) = map.best();
        assert_eq!(map.position(i, j), truth);
        // Not exactly 1: the crop's own border gradients (reflect-101) differ from the region's.
        assert!(s > 0.98, "{s}");
        let second = map
            .scores
            .iter()
            .filter(|&&v| v < s)
            .fold(0.0f32, |a, &b| a.max(b));
        assert!(second < s, "the peak is unique");
        assert!(ncc_score_map(&local, &dem, (1e6, 0.0), 41.0).is_err());
        // Census finds it too, with every comparable bit agreeing.
        let census = census_score_map(&local, &dem, prior, 41.0).unwrap();
        let (ci, cj, cs) = census.best();
        assert_eq!(census.position(ci, cj), truth);
        assert!(cs > 0.95, "{cs}");
        assert!(map.distinctiveness(5.0) > 0.05);
    }

    #[test]
    fn yaw_search_recovers_a_rotated_local_map() {
        let dem = synthesize(&TerrainConfig {
            width: 300,
            height: 300,
            seed: 12,
            ..Default::default()
        })
        .unwrap();
        let truth = (148.0, 153.0);
        let crop = window_at_world(&dem, truth.0, truth.1, 60, 60).unwrap();
        // The rover's map is turned 10 degrees; the search must turn it back.
        let local = rotated(&crop, 10.0).unwrap();
        let prior = (150.0, 150.0);
        let plain = ncc_score_map(&local, &dem, prior, 31.0).unwrap();
        let yaw = YawSearch {
            range_deg: 20.0,
            step_deg: 5.0,
        };
        let (map, angles) =
            score_map_with_yaw(&local, &yaw, |l| ncc_score_map(l, &dem, prior, 31.0)).unwrap();
        let (i, j, s) = map.best();
        assert_eq!(map.position(i, j), truth);
        assert_eq!(angles[j * map.size + i], -10.0);
        assert!(
            s > plain.best().2 + 0.05,
            "yaw search {s} vs none {}",
            plain.best().2
        );
        assert!(
            YawSearch {
                range_deg: 5.0,
                step_deg: 0.0
            }
            .angles()
            .is_err()
        );
        assert_eq!(yaw.angles().unwrap().len(), 9);
    }
}
