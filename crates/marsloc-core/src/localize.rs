//! Global localization: where on the orbital map is the rover, given its
//! local map and a prior position, and how sure is that?
//!
//! One trait, [`Matcher`], scores a local map against the orbital map at
//! candidate centres; NCC (GA SLAM), census and the network all implement
//! it, so every search strategy ([`Search`]: the full grid, coarse-to-fine,
//! a particle filter) and the evaluation work with any of them. A [`Fix`] is
//! the answer: the best position, its score, how much it stands out from the
//! next-best place, whether it is accepted, and the cost.
//!
//! Acceptance follows GA SLAM: a local map with too little relief (its
//! fraction of cells steeper than a threshold) is skipped before matching,
//! since flat terrain cannot be localized; a fix whose score is under the
//! acceptance threshold, or whose peak does not stand out, is rejected. A
//! rejected fix is reported, never silently used.

use crate::error::{Error, Result};
use crate::gradient::slope;
use crate::matching::{ScoreMap, census_score_map, ncc_score_map};
use crate::raster::Raster;
use serde::Serialize;
use std::time::Instant;

/// Scores a local map against the orbital map at candidate centres
/// (higher is better).
pub trait Matcher {
    /// Short name for reports (`ncc`, `census`, `nn`).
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

    /// The lowest best score that can mean a fix with this matcher, whatever
    /// [`Acceptance::min_score`] says: matchers score on different scales.
    /// The default sets no floor.
    fn min_score_floor(&self) -> f32 {
        f32::NEG_INFINITY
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

/// GA SLAM's matcher: NCC of Sobel gradient magnitudes, by FFT.
#[derive(Debug, Clone, Copy, Default)]
pub struct NccMatcher;

impl Matcher for NccMatcher {
    fn name(&self) -> &str {
        "ncc"
    }
    fn score_map(
        &self,
        local: &Raster,
        global: &Raster,
        prior: (f64, f64),
        window_m: f64,
    ) -> Result<ScoreMap> {
        ncc_score_map(local, global, prior, window_m)
    }
}

/// Census codes of the gradient images, scored by agreeing bits.
#[derive(Debug, Clone, Copy, Default)]
pub struct CensusMatcher;

impl Matcher for CensusMatcher {
    fn name(&self) -> &str {
        "census"
    }
    fn score_map(
        &self,
        local: &Raster,
        global: &Raster,
        prior: (f64, f64),
        window_m: f64,
    ) -> Result<ScoreMap> {
        census_score_map(local, global, prior, window_m)
    }
}

/// How candidates are chosen.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
#[serde(tag = "kind", rename_all = "snake_case")]
pub enum Search {
    /// Every cell of the window (the thesis's and GA SLAM's way).
    Full,
    /// A grid every `step_cells` cells, then every cell within
    /// `step_cells` of the best coarse candidate.
    CoarseToFine {
        /// Coarse step, cells.
        step_cells: usize,
    },
    /// A particle filter over the window: `particles` candidates, resampled
    /// by score with shrinking jitter for `iterations` rounds.
    Particles {
        /// Candidates per round.
        particles: usize,
        /// Rounds.
        iterations: usize,
        /// Seed of the draws.
        seed: u64,
    },
}

/// Acceptance rules (GA SLAM's feature criterion and threshold).
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct Acceptance {
    /// Slope (rise over run) above which a cell counts as a feature.
    pub feature_slope: f64,
    /// Fewest feature cells, as a fraction of the valid cells, to try at all.
    pub min_feature_fraction: f64,
    /// Lowest best score to accept.
    pub min_score: f32,
    /// Lowest distinctiveness (best minus best beyond `peak_radius_m`) to accept.
    pub min_distinctiveness: f32,
    /// Radius around the best peak ignored when finding the runner-up, metres.
    pub peak_radius_m: f64,
}

impl Default for Acceptance {
    fn default() -> Self {
        Self {
            feature_slope: 0.1,
            min_feature_fraction: 0.05,
            min_score: 0.3,
            min_distinctiveness: 0.02,
            peak_radius_m: 5.0,
        }
    }
}

/// The answer of one localization.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Fix {
    /// The matcher used.
    pub method: String,
    /// Best position, world x (east), metres.
    pub x: f64,
    /// Best position, world y (north), metres.
    pub y: f64,
    /// Best position, column in the orbital map.
    pub col: f64,
    /// Best position, row in the orbital map.
    pub row: f64,
    /// Score of the best candidate.
    pub score: f32,
    /// Best score minus the best score outside `peak_radius_m`, among the
    /// candidates the search scored (NaN when it scored none that far).
    pub distinctiveness: f32,
    /// The matcher's own confidence (0..1), for matchers that judge their
    /// own fixes (the dense matcher); absent for the others.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub confidence: Option<f32>,
    /// True when every acceptance rule passed.
    pub accepted: bool,
    /// Why the fix was rejected, when it was.
    pub reason: Option<String>,
    /// Candidates scored.
    pub evaluations: usize,
    /// Wall time of the search, milliseconds.
    pub search_ms: f64,
}

/// The fraction of valid cells of a map steeper than `threshold`.
pub fn feature_fraction(local: &Raster, threshold: f64) -> Result<f64> {
    let s = slope(local)?;
    let (mut n, mut steep) = (0usize, 0usize);
    for &v in s.data() {
        if v.is_finite() {
            n += 1;
            if f64::from(v) > threshold {
                steep += 1;
            }
        }
    }
    Ok(if n == 0 { 0.0 } else { steep as f64 / n as f64 })
}

fn snap(global: &Raster, p: (f64, f64)) -> (f64, f64) {
    let (c, r) = global.world_to_pixel(p.0, p.1);
    global.pixel_to_world(c.floor() + 0.5, r.floor() + 0.5)
}

/// Localizes `local` on `global` around `prior` within a `window_m` square.
/// Returns the fix and, for the full grid, the score map.
pub fn localize(
    matcher: &dyn Matcher,
    local: &Raster,
    global: &Raster,
    prior: (f64, f64),
    window_m: f64,
    search: Search,
    acceptance: &Acceptance,
) -> Result<(Fix, Option<ScoreMap>)> {
    let (lw, lh) = (
        local.width() as f64 * local.resolution_m(),
        local.height() as f64 * local.resolution_m(),
    );
    if lw > window_m + 1e-9 || lh > window_m + 1e-9 {
        // The thesis's window is larger than the local map; a map larger than
        // the window means the wrong file or the wrong --window.
        return Err(Error::invalid(format!(
            "the local map ({lw:.0} x {lh:.0} m) is larger than the {window_m:.0} m search window"
        )));
    }
    if local.stats().valid == 0 {
        return Err(Error::invalid("the local map holds no valid cell"));
    }
    if !global.contains_world(prior.0, prior.1) {
        return Err(Error::invalid(format!(
            "prior ({:.1}, {:.1}) lies outside the orbital map",
            prior.0, prior.1
        )));
    }
    let started = Instant::now();
    let features = feature_fraction(local, acceptance.feature_slope)?;
    let res = global.resolution_m();
    let rejected = |why: String| -> Result<(Fix, Option<ScoreMap>)> {
        let (c, r) = global.world_to_pixel(prior.0, prior.1);
        Ok((
            Fix {
                method: matcher.name().to_string(),
                x: prior.0,
                y: prior.1,
                col: c,
                row: r,
                score: f32::NAN,
                distinctiveness: f32::NAN,
                confidence: None,
                accepted: false,
                reason: Some(why),
                evaluations: 0,
                search_ms: started.elapsed().as_secs_f64() * 1e3,
            },
            None,
        ))
    };
    let own = matcher.has_own_acceptance();
    if !own && features < acceptance.min_feature_fraction {
        return rejected(format!(
            "too little relief: {:.1} % of the local map is steeper than {}, the feature criterion needs {:.1} %",
            100.0 * features,
            acceptance.feature_slope,
            100.0 * acceptance.min_feature_fraction
        ));
    }
    let (best, score, distinct, evaluations, map) = match search {
        Search::Full => {
            let map = matcher.score_map(local, global, prior, window_m)?;
            let (i, j, s) = map.best();
            let d = map.distinctiveness(acceptance.peak_radius_m);
            let n = map.scores.len();
            (map.position(i, j), s, d, n, Some(map))
        }
        Search::CoarseToFine { step_cells } => {
            let step = step_cells.max(1) as f64 * res;
            let half = window_m / 2.0;
            let n = (window_m / step).floor() as i64;
            let mut pts = Vec::new();
            for a in 0..=n {
                for b in 0..=n {
                    pts.push(snap(
                        global,
                        (
                            prior.0 - half + a as f64 * step,
                            prior.1 - half + b as f64 * step,
                        ),
                    ));
                }
            }
            let scores = matcher.score_points(local, global, &pts)?;
            let k = argmax(&scores);
            let centre = pts[k];
            let fine = matcher.score_map(local, global, centre, 2.0 * step + res)?;
            let (i, j, s) = fine.best();
            let at = fine.position(i, j);
            let d = sparse_distinctiveness(at, s, &pts, &scores, acceptance.peak_radius_m);
            (at, s, d, pts.len() + fine.scores.len(), None)
        }
        Search::Particles {
            particles,
            iterations,
            seed,
        } => {
            use rand::{RngExt, SeedableRng};
            let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
            let half = window_m / 2.0;
            let n = particles.max(4);
            let mut pts: Vec<(f64, f64)> = (0..n)
                .map(|_| {
                    snap(
                        global,
                        (
                            prior.0 + rng.random_range(-half..=half),
                            prior.1 + rng.random_range(-half..=half),
                        ),
                    )
                })
                .collect();
            let mut evals = 0;
            let mut best = (prior, f32::NEG_INFINITY);
            let (mut seen, mut seen_scores) = (Vec::new(), Vec::new());
            let mut spread = half / 2.0;
            for _ in 0..iterations.max(1) {
                let scores = matcher.score_points(local, global, &pts)?;
                evals += pts.len();
                seen.extend_from_slice(&pts);
                seen_scores.extend_from_slice(&scores);
                for (p, &s) in pts.iter().zip(&scores) {
                    if s > best.1 {
                        best = (*p, s);
                    }
                }
                // Resample in proportion to exp(score / temperature), then jitter.
                let max = scores.iter().copied().fold(f32::NEG_INFINITY, f32::max);
                let w: Vec<f64> = scores
                    .iter()
                    .map(|&s| f64::from((s - max) * 20.0).exp())
                    .collect();
                let total: f64 = w.iter().sum();
                let mut next = Vec::with_capacity(n);
                for _ in 0..n {
                    let mut u = rng.random_range(0.0..total);
                    let mut k = 0;
                    while k + 1 < w.len() && u > w[k] {
                        u -= w[k];
                        k += 1;
                    }
                    let (x, y) = pts[k];
                    let jx = rng.random_range(-spread..=spread);
                    let jy = rng.random_range(-spread..=spread);
                    let q = (
                        (x + jx).clamp(prior.0 - half, prior.0 + half),
                        (y + jy).clamp(prior.1 - half, prior.1 + half),
                    );
                    next.push(snap(global, q));
                }
                pts = next;
                spread = (spread * 0.5).max(res);
            }
            let d = sparse_distinctiveness(
                best.0,
                best.1,
                &seen,
                &seen_scores,
                acceptance.peak_radius_m,
            );
            (best.0, best.1, d, evals, None)
        }
    };
    let (col, row) = global.world_to_pixel(best.0, best.1);
    let mut reason = None;
    let mut confidence = None;
    let min_score = acceptance.min_score.max(matcher.min_score_floor());
    if own {
        match map.as_ref().and_then(|m| matcher.confidence(m)) {
            Some(c) => {
                confidence = Some(c.value);
                if c.value.is_nan() || c.value < c.min {
                    reason = Some(format!(
                        "confidence {:.3} is under the calibrated threshold {:.3}",
                        c.value, c.min
                    ));
                }
            }
            None => {
                reason = Some(format!(
                    "{} judges its fixes on the full score map; use the full search",
                    matcher.name()
                ))
            }
        }
    } else if score.is_nan() || score < min_score {
        reason = Some(format!(
            "best score {score:.3} is under the acceptance threshold {min_score:.3}"
        ));
    } else if distinct.is_finite() && distinct < acceptance.min_distinctiveness {
        reason = Some(format!(
            "the best peak stands out by only {distinct:.3} (needs {}): another place matches as well",
            acceptance.min_distinctiveness
        ));
    }
    Ok((
        Fix {
            method: matcher.name().to_string(),
            x: best.0,
            y: best.1,
            col,
            row,
            score,
            distinctiveness: distinct,
            confidence,
            accepted: reason.is_none(),
            reason,
            evaluations,
            search_ms: started.elapsed().as_secs_f64() * 1e3,
        },
        map,
    ))
}

/// A mark on a heatmap: a label and a world position.
#[derive(Debug, Clone)]
pub struct Mark {
    /// Legend text.
    pub label: String,
    /// World position.
    pub at: (f64, f64),
    /// RGB colour.
    pub color: [u8; 3],
}

/// The score map as a heatmap (thesis figures 4.8 and 4.9): axes in metres
/// east and north of the prior, marks drawn as circles with a legend.
pub fn render_heatmap(
    map: &ScoreMap,
    marks: &[Mark],
    title: &str,
) -> Result<crate::render::RgbImage> {
    use crate::render::{FONT_FAMILY, ensure_font};
    use plotters::prelude::*;
    ensure_font();
    let (w, h) = (820u32, 760u32);
    let mut buf = vec![255u8; (w * h * 3) as usize];
    let err =
        |e: &dyn std::fmt::Display| Error::invalid(format!("drawing the heatmap failed: {e}"));
    let finite: Vec<f32> = map
        .scores
        .iter()
        .copied()
        .filter(|v| v.is_finite())
        .collect();
    let lo = finite.iter().copied().fold(f32::INFINITY, f32::min);
    let hi = finite.iter().copied().fold(f32::NEG_INFINITY, f32::max);
    let span = if hi > lo { hi - lo } else { 1.0 };
    let half = map.size as f64 * map.step_m / 2.0;
    {
        let root = BitMapBackend::with_buffer(&mut buf, (w, h)).into_drawing_area();
        root.fill(&WHITE).map_err(|e| err(&e))?;
        let (plot, bar) = root.split_horizontally(w - 110);
        let mut chart = ChartBuilder::on(&plot)
            .caption(title, (FONT_FAMILY, 20))
            .margin(12)
            .x_label_area_size(44)
            .y_label_area_size(56)
            .build_cartesian_2d(-half..half, -half..half)
            .map_err(|e| err(&e))?;
        chart
            .configure_mesh()
            .disable_mesh()
            .x_desc("east of prior (m)")
            .y_desc("north of prior (m)")
            .label_style((FONT_FAMILY, 13))
            .draw()
            .map_err(|e| err(&e))?;
        let step = map.step_m;
        chart
            .draw_series(map.scores.iter().enumerate().map(|(k, &s)| {
                let (i, j) = (k % map.size, k / map.size);
                let (x, y) = map.position(i, j);
                let (x, y) = (x - map.prior.0, y - map.prior.1);
                let t = if s.is_finite() {
                    f64::from((s - lo) / span)
                } else {
                    0.0
                };
                let c = colorous::VIRIDIS.eval_continuous(t.clamp(0.0, 1.0));
                Rectangle::new(
                    [
                        (x - step / 2.0, y - step / 2.0),
                        (x + step / 2.0, y + step / 2.0),
                    ],
                    RGBColor(c.r, c.g, c.b).filled(),
                )
            }))
            .map_err(|e| err(&e))?;
        for m in marks {
            let c = RGBColor(m.color[0], m.color[1], m.color[2]);
            let p = (m.at.0 - map.prior.0, m.at.1 - map.prior.1);
            chart
                .draw_series([Circle::new(p, 9, c.stroke_width(3))])
                .map_err(|e| err(&e))?
                .label(&m.label)
                .legend(move |(x, y)| Circle::new((x + 6, y), 6, c.stroke_width(3)));
        }
        if !marks.is_empty() {
            chart
                .configure_series_labels()
                .label_font((FONT_FAMILY, 14))
                .background_style(WHITE.mix(0.85))
                .border_style(BLACK)
                .draw()
                .map_err(|e| err(&e))?;
        }
        // Colour bar.
        let bar = bar.margin(60, 60, 10, 40);
        let (bw, bh) = bar.dim_in_pixel();
        for y in 0..bh {
            let t = 1.0 - y as f64 / bh.max(1) as f64;
            let c = colorous::VIRIDIS.eval_continuous(t);
            bar.draw(&Rectangle::new(
                [(0, y as i32), (24, y as i32 + 1)],
                RGBColor(c.r, c.g, c.b).filled(),
            ))
            .map_err(|e| err(&e))?;
        }
        let style = (FONT_FAMILY, 13).into_font().color(&BLACK);
        for (t, v) in [(0.0, hi), (1.0, lo)] {
            bar.draw(&Text::new(
                format!("{v:.3}"),
                (28, (t * (bh as f64 - 12.0)) as i32),
                style.clone(),
            ))
            .map_err(|e| err(&e))?;
        }
        bar.draw(&Text::new("score", (0, bh as i32 + 6), style))
            .map_err(|e| err(&e))?;
        let _ = bw;
        root.present().map_err(|e| err(&e))?;
    }
    Ok(crate::render::RgbImage {
        width: w as usize,
        height: h as usize,
        pixels: buf,
    })
}

/// [`ScoreMap::distinctiveness`] for searches that score scattered points:
/// the best score minus the best score among the points farther than
/// `radius_m` from the best position (NaN when none is).
fn sparse_distinctiveness(
    best_at: (f64, f64),
    best: f32,
    points: &[(f64, f64)],
    scores: &[f32],
    radius_m: f64,
) -> f32 {
    let other = points
        .iter()
        .zip(scores)
        .filter(|(p, _)| (p.0 - best_at.0).hypot(p.1 - best_at.1) > radius_m)
        .map(|(_, &s)| s)
        .fold(f32::NEG_INFINITY, f32::max);
    if other.is_finite() {
        best - other
    } else {
        f32::NAN
    }
}

fn argmax(v: &[f32]) -> usize {
    v.iter()
        .enumerate()
        .max_by(|a, b| a.1.total_cmp(b.1))
        .map(|(k, _)| k)
        .unwrap_or(0)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn sparse_distinctiveness_ignores_points_near_the_best() {
        let points = [(0.0, 0.0), (3.0, 0.0), (10.0, 0.0), (0.0, -20.0)];
        let scores = [0.9, 0.88, 0.5, 0.7];
        // (3, 0) lies inside the 5 m radius; the runner-up is (0, -20).
        let d = sparse_distinctiveness((0.0, 0.0), 0.9, &points, &scores, 5.0);
        assert!((d - 0.2).abs() < 1e-6, "{d}");
        // Nothing farther than 50 m: no runner-up, NaN.
        assert!(sparse_distinctiveness((0.0, 0.0), 0.9, &points, &scores, 50.0).is_nan());
    }
}
