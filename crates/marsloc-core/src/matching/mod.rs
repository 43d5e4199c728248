//! Matchers: how well a local map matches the orbital map at each candidate
//! centre. One trait, [`Matcher`], and its implementations, one per module:
//! [`ncc::NccMatcher`] (GA SLAM: NCC of Sobel gradient magnitudes),
//! [`census::CensusMatcher`] (census codes of the same gradient images),
//! [`dense::DenseMatcher`] (learned descriptor maps, correlated) and
//! [`net::NetMatcher`] (the thesis's Siamese network). Every search
//! strategy ([`crate::search`]) and the evaluation ([`crate::eval`]) take
//! any of them. To add a matcher: a module here implementing [`Matcher`].
//!
//! A [`ScoreMap`] holds, for every candidate position of the local map's
//! centre on a grid around a prior position, how well the local map matches
//! the orbital map there (higher is better).

pub mod census;
pub mod correlate;
pub mod dense;
pub mod method;
pub mod ncc;
pub mod net;
#[cfg(test)]
mod properties;

use crate::error::{Error, Result};
use crate::gradient::sobel_magnitude;
use crate::raster::Raster;
use crate::window::window_at_world;
pub use census::{CensusMatcher, census_score_map};
pub use method::{Method, Models, load_matcher, matcher};
pub use ncc::{NccMatcher, ncc_score_map};

/// Scores a local map against the orbital map at candidate centres
/// (higher is better).
pub trait Matcher {
    /// Short name for reports (`ncc`, `census`, `nn`, `dense`).
    fn name(&self) -> &str;

    /// Scores of every candidate of a `window_m` square around `prior`, one
    /// per orbital cell.
    fn score_map(
        &self,
        local: &Raster,
        global: &Raster,
        prior: (f64, f64),
        window_m: f64,
    ) -> Result<ScoreMap>;

    /// Scores at arbitrary world positions (for searches that do not score
    /// the whole grid). The default scores a one-cell window at each.
    fn score_points(
        &self,
        local: &Raster,
        global: &Raster,
        points: &[(f64, f64)],
    ) -> Result<Vec<f32>> {
        let res = global.resolution_m();
        points
            .iter()
            .map(|&p| Ok(self.score_map(local, global, p, res)?.scores[0]))
            .collect()
    }

    /// The cell size, metres, this matcher needs the local map at when it
    /// localizes on an orbital map of `global_resolution_m`:
    /// [`crate::localize::localize`] resamples a local map of any other
    /// cell size to it (NaN-aware area averaging) and says so in the fix.
    /// An error means the matcher cannot use an orbital map of that
    /// resolution at all. The default is the orbital map's own cell size,
    /// as correlation compares cell with cell.
    fn local_resolution_m(&self, global_resolution_m: f64) -> Result<f64> {
        Ok(global_resolution_m)
    }

    /// The closed range every finite score of this matcher lies in, as
    /// documented (a score off the map or on no-data is the low end or NaN,
    /// never above the range). The default claims none.
    fn score_range(&self) -> (f32, f32) {
        (f32::NEG_INFINITY, f32::INFINITY)
    }

    /// The lowest best score that can mean a fix with this matcher, whatever
    /// [`crate::localize::Acceptance::min_score`] says: matchers score on
    /// different scales. The default sets no floor.
    fn min_score_floor(&self) -> f32 {
        f32::NEG_INFINITY
    }

    /// The lowest distinctiveness that can mean a fix with this matcher,
    /// whatever [`crate::localize::Acceptance::min_distinctiveness`] says
    /// (a bar calibrated for a model). The default sets no floor.
    fn min_distinctiveness_floor(&self) -> f32 {
        f32::NEG_INFINITY
    }

    /// For a matcher whose score stands for a predicted distance (the
    /// thesis's network), that distance in metres, so that a rejection can
    /// say it so. The default is None.
    fn predicted_distance_m(&self, _score: f32) -> Option<f64> {
        None
    }

    /// True for a matcher that judges its own fixes ([`Matcher::confidence`]):
    /// GA SLAM's feature criterion, score threshold and distinctiveness rule
    /// are then not applied. The default is false.
    fn has_own_acceptance(&self) -> bool {
        false
    }

    /// The matcher's confidence in the best candidate of a full score map,
    /// with the lowest confidence it accepts (for matchers with their own
    /// acceptance).
    fn confidence(&self, _map: &ScoreMap) -> Option<Confidence> {
        None
    }
}

/// A matcher's own confidence in a fix and the lowest one it accepts.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Confidence {
    /// The confidence, 0..1.
    pub value: f32,
    /// The lowest accepted confidence.
    pub min: f32,
}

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
        let r2 = r * r;
        let other = (0..self.scores.len())
            .filter(|k| {
                let (di, dj) = (
                    (k % self.size) as f64 - bi as f64,
                    (k / self.size) as f64 - bj as f64,
                );
                // The squared distance is an exact integer, so comparing
                // it with r^2 is `hypot > r` but where r^2's rounding could
                // matter, which asks hypot itself (a libm call per
                // candidate was 1.4 % of a census evaluation).
                let d2 = di * di + dj * dj;
                if (d2 - r2).abs() > 1e-9 * r2 {
                    d2 > r2
                } else {
                    di.hypot(dj) > r
                }
            })
            .map(|k| self.scores[k])
            .fold(f32::NEG_INFINITY, f32::max);
        if other.is_finite() {
            best - other
        } else {
            best
        }
    }

    /// World position of the peak, between candidates: the best candidate
    /// moved by [`peak_offset`] (at most half a step along each axis). A
    /// true position is anywhere between two candidates, so the best
    /// candidate alone is a median of about 0.38 steps off even from a
    /// perfect score map.
    pub fn peak_position(&self) -> (f64, f64) {
        let (i, j, _) = self.best();
        let (di, dj) = peak_offset(self.size, self.size, i, j, |i, j| {
            f64::from(self.scores[j * self.size + i])
        });
        let (x, y) = self.position(i, j);
        (x + di * self.step_m, y - dj * self.step_m)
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

/// How far the peak of a score map lies from its best cell `(i, j)`, in
/// cells along each axis (each within +-0.5). Where the cell's eight
/// neighbours are all on the map (`width x height`) and finite, it is the
/// vertex of the quadratic surface fitted to those nine scores by least
/// squares, which follows a peak that is elongated along a diagonal. Where
/// they are not, or that surface has no maximum, each axis on its own: the
/// vertex of the parabola through the best score and its two neighbours on
/// that axis, 0 where one is missing or the three do not bend down. The one
/// rule every search and the dense matcher's training validation use.
pub fn peak_offset(
    width: usize,
    height: usize,
    i: usize,
    j: usize,
    score: impl Fn(usize, usize) -> f64,
) -> (f64, f64) {
    if let Some(d) = quadratic_vertex(width, height, i, j, &score) {
        return d;
    }
    let best = score(i, j);
    // Vertex of the parabola through (-1, a), (0, best), (1, c).
    let vertex = |a: Option<f64>, c: Option<f64>| -> f64 {
        let (Some(a), Some(c)) = (a, c) else {
            return 0.0;
        };
        let bend = a - 2.0 * best + c;
        if !(a.is_finite() && c.is_finite() && bend < 0.0) {
            return 0.0;
        }
        (0.5 * (a - c) / bend).clamp(-0.5, 0.5)
    };
    (
        vertex(
            (i > 0).then(|| score(i - 1, j)),
            (i + 1 < width).then(|| score(i + 1, j)),
        ),
        vertex(
            (j > 0).then(|| score(i, j - 1)),
            (j + 1 < height).then(|| score(i, j + 1)),
        ),
    )
}

/// The maximum of `f = a + b x + c y + d x^2 + e x y + g y^2` fitted to the
/// 3 x 3 scores around `(i, j)` (least squares; on this grid each
/// coefficient is one weighted sum), or `None` where a neighbour is missing
/// or not finite, the surface has no maximum, or its maximum lies outside
/// the best cell (then the best cell is not the peak's).
fn quadratic_vertex(
    width: usize,
    height: usize,
    i: usize,
    j: usize,
    score: &impl Fn(usize, usize) -> f64,
) -> Option<(f64, f64)> {
    if i == 0 || j == 0 || i + 1 >= width || j + 1 >= height {
        return None;
    }
    let (mut b, mut c, mut d, mut e, mut g) = (0.0, 0.0, 0.0, 0.0, 0.0);
    for dy in -1i32..=1 {
        for dx in -1i32..=1 {
            let f = score((i as i32 + dx) as usize, (j as i32 + dy) as usize);
            if !f.is_finite() {
                return None;
            }
            let (x, y) = (f64::from(dx), f64::from(dy));
            b += x * f / 6.0;
            c += y * f / 6.0;
            d += (3.0 * x * x - 2.0) * f / 6.0;
            g += (3.0 * y * y - 2.0) * f / 6.0;
            e += x * y * f / 4.0;
        }
    }
    // The gradient is zero where [2d e; e 2g] (x, y) = -(b, c); a maximum
    // needs that matrix negative definite.
    let det = 4.0 * d * g - e * e;
    if !(d < 0.0 && det > 0.0) {
        return None;
    }
    let x = (-2.0 * g * b + e * c) / det;
    let y = (-2.0 * d * c + e * b) / det;
    (x.abs() <= 0.5 && y.abs() <= 0.5).then_some((x, y))
}

/// Sobel gradient magnitude with NaN as 0 (what GA SLAM correlates).
pub(crate) fn gradient_zero_nan(r: &Raster) -> Result<Vec<f32>> {
    Ok(sobel_magnitude(r)?
        .into_data()
        .into_iter()
        .map(|v| if v.is_nan() { 0.0 } else { v })
        .collect())
}

/// Scores each point from its one-cell search region (the local map's
/// footprint around it, as [`search_region`] cuts it for a window of one
/// orbital cell), the points in parallel: how census and NCC score a
/// search's points, with what they make once from the local map captured
/// by `score`.
pub(crate) fn score_point_regions(
    local: &Raster,
    global: &Raster,
    points: &[(f64, f64)],
    score: impl Fn(&Raster) -> Result<f32> + Sync,
) -> Result<Vec<f32>> {
    use rayon::prelude::*;
    points
        .par_iter()
        .map(|&p| score(&search_region(local, global, p, global.resolution_m(), 0)?.1))
        .collect()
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
            "local map at {} m and orbital map at {res} m: localize resamples it, a direct \
             score map needs one grid",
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

#[cfg(test)]
mod tests {
    use super::*;
    use crate::sim::terrain::{TerrainConfig, synthesize};

    #[test]
    fn the_peak_lies_between_candidates_where_the_scores_put_it() {
        // A smooth peak at candidate (10.3, 6.8) of a 21 x 21 map, 2 m steps.
        let (size, step) = (21, 2.0);
        let peak = (10.3f64, 6.8f64);
        let scores = (0..size * size)
            .map(|k| {
                let (i, j) = ((k % size) as f64, (k / size) as f64);
                (-((i - peak.0).powi(2) + (j - peak.1).powi(2)) / 8.0).exp() as f32
            })
            .collect();
        let map = ScoreMap {
            size,
            step_m: step,
            prior: (100.0, 200.0),
            scores,
        };
        let (bi, bj, _) = map.best();
        assert_eq!((bi, bj), (10, 7));
        let want = (
            100.0 + (peak.0 - 10.0) * step,
            200.0 - (peak.1 - 10.0) * step,
        );
        let (x, y) = map.peak_position();
        let grid = map.position(bi, bj);
        // Closer than the best candidate, within a tenth of a step.
        assert!((x - want.0).abs() < 0.1 * step && (y - want.1).abs() < 0.1 * step);
        assert!((x - want.0).hypot(y - want.1) < (grid.0 - want.0).hypot(grid.1 - want.1));
        // A peak elongated along a diagonal (a tilted quadratic surface, as
        // the logits of a tilted Gaussian): found exactly, where a parabola
        // per axis through the best candidate would miss it.
        let tilted = ScoreMap {
            scores: (0..size * size)
                .map(|k| {
                    let (x, y) = ((k % size) as f64 - peak.0, (k / size) as f64 - peak.1);
                    let (u, v) = (x + y, x - y);
                    (-(u * u / 4.0 + v * v / 0.5)) as f32
                })
                .collect(),
            ..map.clone()
        };
        let (tx, ty) = tilted.peak_position();
        assert!(
            (tx - want.0).abs() < 1e-3 && (ty - want.1).abs() < 1e-3,
            "{tx} {ty}"
        );
        // A peak on the map's edge, or with a non-finite neighbour, stays on its candidate.
        let mut edge = map.clone();
        edge.scores = (0..size * size).map(|k| (k % size) as f32).collect();
        let (ei, ej, _) = edge.best();
        assert_eq!(ei, size - 1);
        assert_eq!(edge.peak_position(), edge.position(ei, ej));
        let mut blocked = map.clone();
        blocked.scores[7 * size + 9] = f32::NEG_INFINITY;
        let (nx, ny) = blocked.peak_position();
        assert_eq!(nx, grid.0);
        assert!((ny - want.1).abs() < 0.1 * step);
        // A flat map does not move either.
        let flat = ScoreMap {
            scores: vec![0.5; size * size],
            ..map
        };
        let (fi, fj, _) = flat.best();
        assert_eq!(flat.peak_position(), flat.position(fi, fj));
    }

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
    fn census_and_ncc_score_points_as_one_cell_score_maps_do() {
        let dem = synthesize(&TerrainConfig {
            width: 160,
            height: 160,
            seed: 17,
            ..Default::default()
        })
        .unwrap();
        // A local map with a hole, so that both sides have invalid cells.
        let mut local = window_at_world(&dem, 80.0, 80.0, 40, 40).unwrap();
        for r in 5..12 {
            for c in 20..31 {
                local.set(c, r, f32::NAN);
            }
        }
        // Cell centres, points between cells, and one near the edge.
        let points = [(80.0, 80.0), (83.5, 77.5), (71.25, 90.75), (21.0, 140.0)];
        for m in [&CensusMatcher as &dyn Matcher, &NccMatcher] {
            let got = m.score_points(&local, &dem, &points).unwrap();
            let want: Vec<f32> = points
                .iter()
                .map(|&p| {
                    m.score_map(&local, &dem, p, dem.resolution_m())
                        .unwrap()
                        .scores[0]
                })
                .collect();
            assert_eq!(got, want, "{}", m.name());
            assert!(m.score_points(&local, &dem, &[(1e6, 0.0)]).is_err());
        }
    }

    #[test]
    fn scores_stay_in_range_and_off_map_fixes_are_never_accepted() {
        use crate::localize::{Acceptance, localize};
        use crate::search::Search;
        let dem = synthesize(&TerrainConfig {
            width: 200,
            height: 200,
            seed: 13,
            ..Default::default()
        })
        .unwrap();
        let local = window_at_world(&dem, 60.0, 140.0, 60, 60).unwrap();
        // Priors at the map's corner and edge: most placements of a large
        // window lie off the map, where the orbital gradients are all zero
        // (or the window holds only rounding noise).
        for prior in [(2.0, 198.0), (100.0, 1.0), (199.0, 100.0)] {
            for window in [100.0, 301.0] {
                for m in [&NccMatcher as &dyn Matcher, &CensusMatcher] {
                    let map = m.score_map(&local, &dem, prior, window).unwrap();
                    let worst = map
                        .scores
                        .iter()
                        .copied()
                        .filter(|v| v.is_finite())
                        .fold(0.0f32, |a, v| a.max(v.abs()));
                    assert!(
                        worst <= 1.0,
                        "{} at {prior:?}, {window} m: {worst}",
                        m.name()
                    );
                    let (fix, _) = localize(
                        m,
                        &local,
                        &dem,
                        prior,
                        window,
                        &Search::FULL,
                        &Acceptance::default(),
                    )
                    .unwrap();
                    if fix.accepted {
                        assert!(dem.contains_world(fix.x, fix.y), "{} {fix:?}", m.name());
                        let c = crate::localize::orbital_coverage(&local, &dem, (fix.x, fix.y))
                            .unwrap();
                        assert!(c >= 0.5, "{} accepted at coverage {c}", m.name());
                    }
                }
            }
        }
    }
}
