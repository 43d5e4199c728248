//! Global localization: where on the orbital map is the rover, given its
//! local map and a prior position, and how sure is that?
//!
//! [`localize`] checks the inputs, applies the feature criterion, runs a
//! [`Search`] with any [`Matcher`] and judges what it found with
//! [`Acceptance::judge`], the one acceptance rule for every search, yaw or
//! not. A [`Fix`] is the answer: the best position, its score, how much it
//! stands out from the next-best place, whether it is accepted (and if not,
//! the [`Rejection`]), and the cost.
//!
//! Acceptance follows GA SLAM: a local map with too little relief (its
//! fraction of cells steeper than a threshold) is skipped before matching,
//! since flat terrain cannot be localized; a fix whose score is under the
//! acceptance threshold (or the matcher's own floor), or whose peak does not
//! stand out, is rejected. A matcher that judges its own fixes (the dense
//! matcher's calibrated confidence) replaces those rules. A rejected fix is
//! reported, never silently used.

use crate::error::{Error, Result};
use crate::gradient::slope;
use crate::matching::{Matcher, ScoreMap};
use crate::raster::Raster;
use crate::search::{self, Found, Scorer, Search};
use serde::Serialize;
use std::fmt;
use std::time::Instant;

/// The widest search window, in orbital cells a side: 16.8 million
/// candidates, whose score map and transforms take about 2 GB.
pub const MAX_WINDOW_CELLS: f64 = 4096.0;

/// Refuses a search window that is not a positive, finite length.
pub fn check_window(window_m: f64) -> Result<()> {
    if window_m.is_finite() && window_m > 0.0 {
        return Ok(());
    }
    Err(Error::invalid(format!(
        "--window must be a positive number of metres, got {window_m}"
    )))
}

/// Acceptance rules (GA SLAM's feature criterion and threshold).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, serde::Deserialize)]
pub struct Acceptance {
    /// Slope (rise over run) above which a cell counts as a feature.
    pub feature_slope: f64,
    /// Fewest feature cells, as a fraction of the valid cells, to try at all.
    pub min_feature_fraction: f64,
    /// Lowest best score to accept.
    pub min_score: f32,
    /// Lowest distinctiveness (best minus best beyond `peak_radius_cells`) to accept.
    pub min_distinctiveness: f32,
    /// Radius around the best peak ignored when finding the runner-up, in
    /// orbital cells (a correlation peak is a few cells wide whatever the
    /// cell size; 5 cells is 5 m on HiRISE, 150 m on a 30 m DEM).
    pub peak_radius_cells: f64,
    /// Fewest observed (not NaN) cells of the local map, as a fraction of
    /// its cells, to try at all: a map that is mostly shadow (a low mast
    /// over coarse cells) matches anything.
    pub min_observed_fraction: f64,
    /// Reject a fix whose best candidate lies on the outer ring of the
    /// search window: the true peak may lie beyond it.
    pub reject_window_edge: bool,
    /// Lowest fraction of the local map's observed cells that must fall on
    /// orbital data (not past the map's edge, not on no-data) at the fix:
    /// a placement mostly off the map is never accepted, whatever it scores.
    pub min_orbital_coverage: f64,
}

impl Default for Acceptance {
    fn default() -> Self {
        Self {
            feature_slope: 0.1,
            min_feature_fraction: 0.05,
            min_score: 0.3,
            min_distinctiveness: 0.02,
            peak_radius_cells: 5.0,
            min_observed_fraction: 0.2,
            reject_window_edge: true,
            min_orbital_coverage: 0.5,
        }
    }
}

/// `v` when it is a fraction (0 to 1), else why not ("must be a fraction
/// from 0 to 1, got ..."): the one rule for every fraction-valued
/// acceptance rule, wherever it is given.
pub fn check_fraction(v: f64) -> std::result::Result<f64, String> {
    if (0.0..=1.0).contains(&v) {
        Ok(v)
    } else {
        Err(format!("must be a fraction from 0 to 1, got {v}"))
    }
}

/// Why a fix was rejected.
#[derive(Debug, Clone, PartialEq)]
pub enum Rejection {
    /// The local map is too flat to try (GA SLAM's feature criterion).
    TooLittleRelief {
        /// Fraction of valid cells steeper than `slope`.
        feature_fraction: f64,
        /// The feature slope (rise over run).
        slope: f64,
        /// The fraction needed.
        needed: f64,
    },
    /// The best score is under the threshold (or the matcher's floor).
    LowScore {
        /// The best score.
        score: f32,
        /// The threshold that applied.
        min: f32,
        /// For a matcher whose score stands for a predicted distance (the
        /// thesis's network): the best candidate's predicted distance and
        /// the largest one accepted, metres.
        distance_m: Option<(f64, f64)>,
    },
    /// Another place matches about as well.
    NotDistinctive {
        /// Best minus runner-up.
        distinctiveness: f32,
        /// The lowest accepted.
        min: f32,
    },
    /// The matcher's own confidence is under its calibrated threshold.
    LowConfidence {
        /// The confidence, 0..1.
        confidence: f32,
        /// The calibrated threshold.
        min: f32,
    },
    /// Too little of the local map lies on orbital data at the fix.
    OffMap {
        /// Fraction of the local map's observed cells on orbital data.
        coverage: f64,
        /// The lowest accepted.
        min: f64,
    },
    /// Too little of the local map was observed to try.
    TooLittleObserved {
        /// Fraction of the local map's cells that are observed.
        observed: f64,
        /// The fraction needed.
        needed: f64,
    },
    /// The best candidate lies on the outer ring of the search window, so
    /// the true peak may lie outside it.
    OnWindowEdge {
        /// How far the best candidate lies from the prior, metres (the
        /// larger of the two axes).
        offset_m: f64,
        /// The farthest candidate of the window, metres.
        edge_m: f64,
    },
    /// The matcher judges fixes on the full score map, which this search
    /// does not make.
    NeedsFullSearch {
        /// The matcher's name.
        method: String,
    },
}

impl Rejection {
    /// A stable short name for scripts: `relief`, `observed`, `score`,
    /// `distinctiveness`, `confidence`, `edge`, `coverage` or `search`.
    pub fn kind(&self) -> &'static str {
        match self {
            Rejection::TooLittleRelief { .. } => "relief",
            Rejection::LowScore { .. } => "score",
            Rejection::NotDistinctive { .. } => "distinctiveness",
            Rejection::LowConfidence { .. } => "confidence",
            Rejection::OffMap { .. } => "coverage",
            Rejection::TooLittleObserved { .. } => "observed",
            Rejection::OnWindowEdge { .. } => "edge",
            Rejection::NeedsFullSearch { .. } => "search",
        }
    }
}

impl fmt::Display for Rejection {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Rejection::TooLittleRelief {
                feature_fraction,
                slope,
                needed,
            } => write!(
                f,
                "too little relief: {:.1} % of the local map is steeper than {slope}, the feature criterion needs {:.1} %",
                100.0 * feature_fraction,
                100.0 * needed
            ),
            Rejection::LowScore {
                score,
                min,
                distance_m: Some((d, max)),
            } => write!(
                f,
                "the network predicts its best candidate {d:.2} m from the local map, farther than \
                 the {max:.2} m it accepts (best score {score:.3} is under the acceptance threshold {min:.3})"
            ),
            Rejection::LowScore {
                score,
                min,
                distance_m: None,
            } => write!(
                f,
                "best score {score:.3} is under the acceptance threshold {min:.3}"
            ),
            Rejection::NotDistinctive {
                distinctiveness,
                min,
            } => write!(
                f,
                "the best peak stands out by only {distinctiveness:.3} (needs {min}): another place matches as well"
            ),
            Rejection::LowConfidence { confidence, min } => write!(
                f,
                "confidence {confidence:.3} is under the calibrated threshold {min:.3}"
            ),
            Rejection::OffMap { coverage, min } => write!(
                f,
                "only {:.0} % of the local map lies on orbital data at the fix (needs {:.0} %): it is off the map or on no-data",
                100.0 * coverage,
                100.0 * min
            ),
            Rejection::NeedsFullSearch { method } => write!(
                f,
                "{method} judges its fixes on the full score map; use the full search"
            ),
            Rejection::TooLittleObserved { observed, needed } => write!(
                f,
                "only {:.0} % of the local map is observed (needs {:.0} %): too little to match",
                100.0 * observed,
                100.0 * needed
            ),
            Rejection::OnWindowEdge { offset_m, edge_m } => write!(
                f,
                "the best candidate lies on the window's edge ({offset_m:.1} m from the prior, edge \
                 {edge_m:.1} m): the true place may lie outside; widen --window"
            ),
        }
    }
}

impl Serialize for Rejection {
    /// As its sentence, so that JSON readers see what a person reads.
    fn serialize<S: serde::Serializer>(&self, s: S) -> std::result::Result<S::Ok, S::Error> {
        s.collect_str(self)
    }
}

/// A rejection as the two JSON keys of a [`Fix`]: `reason` and `reject`.
fn reason_and_kind<S: serde::Serializer>(
    reason: &Option<Rejection>,
    s: S,
) -> std::result::Result<S::Ok, S::Error> {
    use serde::ser::SerializeMap;
    let mut m = s.serialize_map(Some(2))?;
    m.serialize_entry("reason", reason)?;
    m.serialize_entry("reject", &reason.as_ref().map(Rejection::kind))?;
    m.end()
}

impl Acceptance {
    /// The defaults with the options a user may set (`localize` and
    /// `evaluate`, on the CLI and in Python), each `None` keeping its
    /// default; checked by [`Acceptance::check`].
    pub fn with_options(
        min_score: Option<f32>,
        accept_window_edge: bool,
        min_feature_fraction: Option<f64>,
    ) -> Result<Self> {
        let d = Self::default();
        let a = Self {
            min_score: min_score.unwrap_or(d.min_score),
            reject_window_edge: !accept_window_edge,
            min_feature_fraction: min_feature_fraction.unwrap_or(d.min_feature_fraction),
            ..d
        };
        a.check()?;
        Ok(a)
    }

    /// Refuses rules no fix could be judged by: a fraction outside 0..1 or
    /// a threshold that is not a number; the error names the field.
    pub fn check(&self) -> Result<()> {
        for (field, v) in [
            ("min_feature_fraction", self.min_feature_fraction),
            ("min_observed_fraction", self.min_observed_fraction),
            ("min_orbital_coverage", self.min_orbital_coverage),
        ] {
            check_fraction(v).map_err(|e| Error::invalid(format!("{field} {e}")))?;
        }
        for (field, v) in [
            ("min_score", self.min_score),
            ("min_distinctiveness", self.min_distinctiveness),
        ] {
            if !v.is_finite() {
                return Err(Error::invalid(format!("{field} must be a number, got {v}")));
            }
        }
        Ok(())
    }

    /// Each rule that differs from [`Acceptance::default`], in words (empty
    /// for the defaults), so that a report says when its fixes were judged
    /// otherwise.
    pub fn differences(&self) -> Vec<String> {
        let d = Self::default();
        let mut out = Vec::new();
        if self.min_feature_fraction != d.min_feature_fraction
            || self.feature_slope != d.feature_slope
        {
            out.push(if self.min_feature_fraction == 0.0 {
                "GA SLAM's feature criterion off".to_string()
            } else {
                format!(
                    "the feature criterion needs {} % of the map steeper than {} (default {} % steeper than {})",
                    100.0 * self.min_feature_fraction,
                    self.feature_slope,
                    100.0 * d.min_feature_fraction,
                    d.feature_slope
                )
            });
        }
        if self.min_score != d.min_score {
            out.push(format!(
                "lowest score {} (default {})",
                self.min_score, d.min_score
            ));
        }
        if self.min_distinctiveness != d.min_distinctiveness
            || self.peak_radius_cells != d.peak_radius_cells
        {
            out.push(format!(
                "lowest distinctiveness {} beyond {} cells (default {} beyond {})",
                self.min_distinctiveness,
                self.peak_radius_cells,
                d.min_distinctiveness,
                d.peak_radius_cells
            ));
        }
        if self.min_observed_fraction != d.min_observed_fraction {
            out.push(format!(
                "{} % of the map observed (default {} %)",
                100.0 * self.min_observed_fraction,
                100.0 * d.min_observed_fraction
            ));
        }
        if self.reject_window_edge != d.reject_window_edge {
            out.push(if self.reject_window_edge {
                "fixes on the window's edge rejected".to_string()
            } else {
                "fixes on the window's edge accepted".to_string()
            });
        }
        if self.min_orbital_coverage != d.min_orbital_coverage {
            out.push(format!(
                "{} % of the map on orbital data (default {} %)",
                100.0 * self.min_orbital_coverage,
                100.0 * d.min_orbital_coverage
            ));
        }
        out
    }

    /// Whether the local map is worth trying: enough of it observed (every
    /// matcher), and enough relief (skipped for matchers with their own
    /// acceptance).
    pub fn check_local(&self, matcher: &dyn Matcher, local: &Raster) -> Result<Option<Rejection>> {
        let observed = local.stats().valid_fraction;
        if observed < self.min_observed_fraction {
            return Ok(Some(Rejection::TooLittleObserved {
                observed,
                needed: self.min_observed_fraction,
            }));
        }
        if matcher.has_own_acceptance() {
            return Ok(None);
        }
        let features = feature_fraction(local, self.feature_slope)?;
        Ok(
            (features < self.min_feature_fraction).then_some(Rejection::TooLittleRelief {
                feature_fraction: features,
                slope: self.feature_slope,
                needed: self.min_feature_fraction,
            }),
        )
    }

    /// The one acceptance rule for what a search found: the matcher's own
    /// confidence for matchers that judge their own fixes; otherwise the
    /// score threshold, then the distinctiveness (each never under the
    /// matcher's floor). Returns the confidence (when the matcher gives one)
    /// and the rejection, if any.
    pub fn judge(&self, matcher: &dyn Matcher, found: &Found) -> (Option<f32>, Option<Rejection>) {
        if matcher.has_own_acceptance() {
            return match found.map.as_ref().and_then(|m| matcher.confidence(m)) {
                Some(c) => (
                    Some(c.value),
                    (c.value.is_nan() || c.value < c.min).then_some(Rejection::LowConfidence {
                        confidence: c.value,
                        min: c.min,
                    }),
                ),
                None => (
                    None,
                    Some(Rejection::NeedsFullSearch {
                        method: matcher.name().to_string(),
                    }),
                ),
            };
        }
        let min = self.min_score.max(matcher.min_score_floor());
        let floor = matcher.min_distinctiveness_floor();
        let min_gap = self.min_distinctiveness.max(floor);
        // A search that scored no rival has no distinctiveness: GA SLAM's
        // rule lets it pass, a calibrated floor cannot be shown to be met.
        let d = found.distinctiveness;
        let unsure = if d.is_nan() {
            floor.is_finite()
        } else {
            d < min_gap
        };
        let rejection = if found.score.is_nan() || found.score < min {
            let distance = |s: f32| matcher.predicted_distance_m(s).filter(|d| d.is_finite());
            Some(Rejection::LowScore {
                score: found.score,
                min,
                distance_m: distance(found.score).zip(distance(min)),
            })
        } else if unsure {
            Some(Rejection::NotDistinctive {
                distinctiveness: d,
                min: min_gap,
            })
        } else {
            None
        };
        (None, rejection)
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
    /// Best score minus the best score outside the peak radius, among the
    /// candidates the search scored (NaN when it scored none that far).
    pub distinctiveness: f32,
    /// The matcher's own confidence (0..1), for matchers that judge their
    /// own fixes (the dense matcher); absent for the others.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub confidence: Option<f32>,
    /// The rotation of the local map that matched best, degrees (yaw
    /// search only).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub yaw_deg: Option<f64>,
    /// True when every acceptance rule passed.
    pub accepted: bool,
    /// Why the fix was rejected, when it was. In JSON, two keys: `reason`
    /// (the sentence, or null) and `reject` (its [`Rejection::kind`], or
    /// null), so scripts need not match the text.
    #[serde(flatten, serialize_with = "reason_and_kind")]
    pub reason: Option<Rejection>,
    /// The local map's cell size when it was not the one the matcher
    /// needs, and the one it was resampled to (absent when it was used as
    /// given).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub resampled: Option<Resampled>,
    /// Candidates scored (times the yaw hypotheses).
    pub evaluations: usize,
    /// Wall time of the search, milliseconds.
    pub search_ms: f64,
}

/// A local map resampled before matching: from its own cell size to the
/// one the matcher needs ([`Matcher::local_resolution_m`]).
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct Resampled {
    /// The local map's own cell size, metres.
    pub from_m: f64,
    /// The cell size it was matched at, metres.
    pub to_m: f64,
}

impl fmt::Display for Resampled {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(
            f,
            "local map resampled from {} m to {} m",
            self.from_m, self.to_m
        )
    }
}

/// The local map at the cell size `matcher` needs on `global`: itself when
/// it already is, else a NaN-aware area-averaged (or, to finer cells,
/// bilinear) copy, with what was done.
pub fn local_for<'a>(
    matcher: &dyn Matcher,
    local: &'a Raster,
    global: &Raster,
) -> Result<(std::borrow::Cow<'a, Raster>, Option<Resampled>)> {
    let want = matcher.local_resolution_m(global.resolution_m())?;
    let have = local.resolution_m();
    let local = crate::resample::at_resolution(local, want)?;
    let resampled = matches!(local, std::borrow::Cow::Owned(_)).then_some(Resampled {
        from_m: have,
        to_m: want,
    });
    Ok((local, resampled))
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

/// The fraction of the local map's observed cells that land on orbital
/// data when the map is centred at `at` (each observed cell's centre is
/// looked up in the orbital map, so the two may have different cells).
pub fn orbital_coverage(local: &Raster, global: &Raster, at: (f64, f64)) -> Result<f64> {
    let (x0, y0, x1, y1) = local.extent();
    let (dx, dy) = (at.0 - (x0 + x1) / 2.0, at.1 - (y0 + y1) / 2.0);
    let (w, h) = (global.width() as f64, global.height() as f64);
    let (mut seen, mut covered) = (0usize, 0usize);
    for (k, l) in local.data().iter().enumerate() {
        if !l.is_finite() {
            continue;
        }
        seen += 1;
        let (x, y) = local
            .transform()
            .cell_center(k % local.width(), k / local.width());
        let (c, r) = global.world_to_pixel(x + dx, y + dy);
        let on = c >= 0.0 && r >= 0.0 && c < w && r < h;
        if on && global.get(c as usize, r as usize).is_finite() {
            covered += 1;
        }
    }
    Ok(if seen == 0 {
        0.0
    } else {
        covered as f64 / seen as f64
    })
}

/// Localizes `local` on `global` around `prior` within a `window_m` square.
/// A local map of another cell size than the matcher needs is resampled
/// first ([`local_for`]; the fix's `resampled` says so). Returns the fix
/// and, for the full grid, the score map (best over the rotations, with
/// yaw).
pub fn localize(
    matcher: &dyn Matcher,
    local: &Raster,
    global: &Raster,
    prior: (f64, f64),
    window_m: f64,
    search: &Search,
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
    check_window(window_m)?;
    let side = window_m / global.resolution_m();
    if !(side.is_finite() && side <= MAX_WINDOW_CELLS) {
        return Err(Error::invalid(format!(
            "the {window_m} m search window is {side:.0} orbital cells a side; the most is \
             {MAX_WINDOW_CELLS} (a wider search means a better prior, not a bigger window)"
        )));
    }
    if local.stats().valid == 0 {
        return Err(Error::invalid("the local map holds no valid cell"));
    }
    let (local, resampled) = local_for(matcher, local, global)?;
    let local = local.as_ref();
    if !global.contains_world(prior.0, prior.1) {
        return Err(Error::invalid(format!(
            "prior ({:.1}, {:.1}) lies outside the orbital map",
            prior.0, prior.1
        )));
    }
    let started = Instant::now();
    let fix = |at: (f64, f64), found: Option<&Found>, confidence, reason: Option<Rejection>| {
        let (col, row) = global.world_to_pixel(at.0, at.1);
        Fix {
            method: matcher.name().to_string(),
            x: at.0,
            y: at.1,
            col,
            row,
            score: found.map_or(f32::NAN, |f| f.score),
            distinctiveness: found.map_or(f32::NAN, |f| f.distinctiveness),
            confidence,
            yaw_deg: found.and_then(|f| f.yaw_deg),
            accepted: reason.is_none(),
            reason,
            resampled,
            evaluations: found.map_or(0, |f| f.evaluations),
            search_ms: started.elapsed().as_secs_f64() * 1e3,
        }
    };
    if let Some(why) = acceptance.check_local(matcher, local)? {
        return Ok((fix(prior, None, None, Some(why)), None));
    }
    let scorer = Scorer::new(matcher, local, global, search.yaw.as_ref())?;
    let res = global.resolution_m();
    let peak_radius_m = acceptance.peak_radius_cells * res;
    let mut found = search::run(search, &scorer, prior, window_m, peak_radius_m)?;
    let (confidence, mut reason) = acceptance.judge(matcher, &found);
    if reason.is_none() && acceptance.reject_window_edge {
        // The farthest candidate: the full grid's outer ring, or the
        // window's half side for the other searches.
        let edge_m = found
            .map
            .as_ref()
            .map_or(window_m / 2.0, |m| (m.size as f64 - 1.0) / 2.0 * m.step_m);
        let offset_m = (found.at.0 - prior.0)
            .abs()
            .max((found.at.1 - prior.1).abs());
        if edge_m > 0.0 && offset_m > edge_m - 0.5 * res {
            reason = Some(Rejection::OnWindowEdge { offset_m, edge_m });
        }
    }
    if reason.is_none() {
        let coverage = orbital_coverage(local, global, found.at)?;
        if coverage < acceptance.min_orbital_coverage {
            reason = Some(Rejection::OffMap {
                coverage,
                min: acceptance.min_orbital_coverage,
            });
        }
    }
    let map = found.map.take();
    Ok((fix(found.at, Some(&found), confidence, reason), map))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::matching::ScoreMap;

    #[test]
    fn acceptance_rules_are_checked_and_their_changes_said() {
        let d = Acceptance::default();
        assert!(d.check().is_ok());
        assert!(d.differences().is_empty());
        assert_eq!(Acceptance::with_options(None, false, None).unwrap(), d);
        let off = Acceptance::with_options(None, true, Some(0.0)).unwrap();
        assert_eq!(
            (off.min_feature_fraction, off.reject_window_edge),
            (0.0, false)
        );
        assert!(Acceptance::with_options(None, false, Some(1.5)).is_err());
        assert_eq!(
            off.differences(),
            [
                "GA SLAM's feature criterion off",
                "fixes on the window's edge accepted"
            ]
        );
        let stricter = Acceptance {
            min_feature_fraction: 0.1,
            min_score: 0.5,
            ..d
        };
        assert_eq!(stricter.differences().len(), 2);
        assert!(stricter.differences()[0].contains("needs 10 %"));
        for bad in [
            Acceptance {
                min_feature_fraction: 1.5,
                ..d
            },
            Acceptance {
                min_orbital_coverage: -0.1,
                ..d
            },
            Acceptance {
                min_score: f32::NAN,
                ..d
            },
        ] {
            let e = bad.check().unwrap_err().to_string();
            assert!(
                e.contains("min_feature_fraction must be a fraction from 0 to 1, got 1.5")
                    || e.contains("min_orbital_coverage must be a fraction from 0 to 1, got -0.1")
                    || e.contains("min_score must be a number, got NaN"),
                "{e}"
            );
        }
        assert_eq!(check_fraction(0.0), Ok(0.0));
        assert!(check_fraction(f64::NAN).is_err());
    }

    /// A matcher with a fixed score map and a score floor, to test the
    /// acceptance rules alone.
    struct Fixed {
        map: ScoreMap,
        floor: f32,
    }

    impl Matcher for Fixed {
        fn name(&self) -> &str {
            "fixed"
        }
        fn score_map(&self, _: &Raster, _: &Raster, _: (f64, f64), _: f64) -> Result<ScoreMap> {
            Ok(self.map.clone())
        }
        fn min_score_floor(&self) -> f32 {
            self.floor
        }
    }

    /// A 10 x 10 local map of `cell` values (at 15..25 m) and a flat
    /// 40 x 40 m orbital map.
    fn maps(cell: impl Fn(usize) -> f32) -> (Raster, Raster) {
        use crate::raster::GeoTransform;
        let local = Raster::new(
            10,
            10,
            (0..100).map(cell).collect(),
            GeoTransform::new(15.0, 25.0, 1.0, 1.0).unwrap(),
        )
        .unwrap();
        let gt = GeoTransform::new(0.0, 40.0, 1.0, 1.0).unwrap();
        (local, Raster::new(40, 40, vec![0.0; 1600], gt).unwrap())
    }

    #[test]
    fn coverage_and_resampling_hold_across_cell_sizes() {
        use crate::raster::GeoTransform;
        // A 40 x 40 m orbital map, its west half no-data.
        let gt = GeoTransform::new(0.0, 40.0, 1.0, 1.0).unwrap();
        let data = (0..1600)
            .map(|k| if k % 40 < 20 { f32::NAN } else { 1.0 })
            .collect();
        let global = Raster::new(40, 40, data, gt).unwrap();
        // A 10 x 10 m local map at 0.5 m (its own placement is irrelevant).
        let fine = Raster::new(
            20,
            20,
            vec![0.0; 400],
            GeoTransform::new(100.0, 100.0, 0.5, 0.5).unwrap(),
        )
        .unwrap();
        for (at, want) in [((30.0, 20.0), 1.0), ((20.0, 20.0), 0.5), ((5.0, 20.0), 0.0)] {
            let c = orbital_coverage(&fine, &global, at).unwrap();
            assert!((c - want).abs() < 1e-9, "{at:?}: {c}");
        }
        // Past the map's edge counts as off the map.
        let c = orbital_coverage(&fine, &global, (38.0, 20.0)).unwrap();
        assert!((c - 0.7).abs() < 1e-9, "{c}");
        // The correlation matchers take the orbital cells: 0.5 m maps are
        // resampled to 10 x 10 cells, 1 m maps used as they are.
        let (l, r) = local_for(&crate::matching::NccMatcher, &fine, &global).unwrap();
        assert_eq!((l.width(), l.height(), l.resolution_m()), (10, 10, 1.0));
        assert_eq!(
            r,
            Some(Resampled {
                from_m: 0.5,
                to_m: 1.0
            })
        );
        let (l2, r2) = local_for(&crate::matching::NccMatcher, &l, &global).unwrap();
        assert!(matches!(l2, std::borrow::Cow::Borrowed(_)) && r2.is_none());
    }

    #[test]
    fn the_matchers_floor_applies_with_and_without_yaw() {
        use crate::search::YawSearch;
        // A steep ramp: enough relief for the feature criterion.
        let (local, global) = maps(|k| (k % 10) as f32);
        let mut scores = vec![0.0; 11 * 11];
        scores[60] = 0.6;
        let matcher = Fixed {
            map: ScoreMap {
                size: 11,
                step_m: 1.0,
                prior: (20.0, 20.0),
                scores,
            },
            floor: 0.7,
        };
        let lenient = Acceptance {
            min_score: 0.0,
            ..Acceptance::default()
        };
        let yaw = Search::FULL.with_yaw(Some(YawSearch {
            range_deg: 4.0,
            step_deg: 2.0,
        }));
        for search in [Search::FULL, yaw] {
            let (fix, map) = localize(
                &matcher,
                &local,
                &global,
                (20.0, 20.0),
                11.0,
                &search,
                &lenient,
            )
            .unwrap();
            assert!(map.is_some());
            assert!(!fix.accepted, "{search:?}");
            assert_eq!(fix.reason.as_ref().map(Rejection::kind), Some("score"));
            let json = serde_json::to_value(&fix).unwrap();
            assert_eq!(json["reject"], "score");
            assert_eq!(json["reason"], fix.reason.as_ref().unwrap().to_string());
            assert_eq!(
                fix.reason.unwrap().to_string(),
                "best score 0.600 is under the acceptance threshold 0.700"
            );
            assert_eq!(fix.evaluations, 121 * search.yaw.map_or(1, |_| 5));
            assert_eq!(fix.yaw_deg.is_some(), search.yaw.is_some());
        }
        // Above the floor the same map is accepted.
        let matcher = Fixed {
            floor: 0.5,
            ..matcher
        };
        let (fix, _) = localize(
            &matcher,
            &local,
            &global,
            (20.0, 20.0),
            11.0,
            &yaw,
            &lenient,
        )
        .unwrap();
        assert!(fix.accepted, "{:?}", fix.reason);
        let json = serde_json::to_value(&fix).unwrap();
        assert!(
            json["reject"].is_null() && json["reason"].is_null(),
            "{json}"
        );
    }

    /// [`Fixed`] with a distinctiveness floor as well.
    struct Gapped(Fixed, f32);

    impl Matcher for Gapped {
        fn name(&self) -> &str {
            "gapped"
        }
        fn score_map(&self, l: &Raster, g: &Raster, p: (f64, f64), w: f64) -> Result<ScoreMap> {
            self.0.score_map(l, g, p, w)
        }
        fn min_distinctiveness_floor(&self) -> f32 {
            self.1
        }
    }

    #[test]
    fn a_matchers_distinctiveness_floor_outranks_a_lower_rule_and_needs_a_rival() {
        let (local, global) = maps(|k| (k % 10) as f32);
        // Best 0.6 at the centre, a rival 0.5 in a corner: 0.1 distinctive.
        let mut scores = vec![0.0; 11 * 11];
        scores[60] = 0.6;
        scores[0] = 0.5;
        let map = ScoreMap {
            size: 11,
            step_m: 1.0,
            prior: (20.0, 20.0),
            scores,
        };
        let rules = Acceptance {
            min_score: 0.0,
            ..Acceptance::default()
        };
        let run = |floor: f32| {
            let m = Gapped(
                Fixed {
                    map: map.clone(),
                    floor: f32::NEG_INFINITY,
                },
                floor,
            );
            localize(
                &m,
                &local,
                &global,
                (20.0, 20.0),
                11.0,
                &Search::FULL,
                &rules,
            )
            .unwrap()
            .0
        };
        let fix = run(0.2);
        assert!(!fix.accepted);
        assert_eq!(
            fix.reason.as_ref().map(Rejection::kind),
            Some("distinctiveness")
        );
        assert!(fix.reason.unwrap().to_string().contains("(needs 0.2)"));
        assert!(run(0.05).accepted);
        assert!(run(f32::NEG_INFINITY).accepted);
        // A search that scored no rival passes GA SLAM's rule, never a floor.
        let found = crate::search::Found {
            at: (20.0, 20.0),
            score: 0.6,
            distinctiveness: f32::NAN,
            evaluations: 1,
            map: None,
            yaw_deg: None,
        };
        let judged = |floor| {
            let m = Gapped(
                Fixed {
                    map: map.clone(),
                    floor: f32::NEG_INFINITY,
                },
                floor,
            );
            rules.judge(&m, &found).1.map(|r| r.kind())
        };
        assert_eq!(judged(f32::NEG_INFINITY), None);
        assert_eq!(judged(0.05), Some("distinctiveness"));
    }

    #[test]
    fn a_best_candidate_off_the_map_is_never_accepted() {
        // The fixed map's best candidate is west of the map's edge: most of
        // the local map centred there is off the orbital map.
        let (local, global) = maps(|k| (k % 10) as f32);
        let mut scores = vec![0.0; 11 * 11];
        scores[5 * 11] = 0.9;
        let matcher = Fixed {
            map: ScoreMap {
                size: 11,
                step_m: 1.0,
                prior: (3.5, 20.5),
                scores,
            },
            floor: 0.0,
        };
        let (fix, _) = localize(
            &matcher,
            &local,
            &global,
            (3.5, 20.5),
            11.0,
            &Search::FULL,
            // The candidate is on the window's edge too; this test is of coverage.
            &Acceptance {
                reject_window_edge: false,
                ..Acceptance::default()
            },
        )
        .unwrap();
        assert_eq!(fix.x, -1.5);
        assert!(!fix.accepted);
        let reason = fix.reason.unwrap();
        assert_eq!(reason.kind(), "coverage", "{reason}");
        assert!(reason.to_string().contains("off the map"), "{reason}");
        assert!(orbital_coverage(&local, &global, (20.0, 20.0)).unwrap() == 1.0);
    }

    #[test]
    fn a_flat_local_map_is_rejected_before_any_search() {
        let (local, global) = maps(|_| 1.0);
        let matcher = Fixed {
            map: ScoreMap {
                size: 1,
                step_m: 1.0,
                prior: (20.0, 20.0),
                scores: vec![1.0],
            },
            floor: 0.0,
        };
        let (fix, map) = localize(
            &matcher,
            &local,
            &global,
            (20.0, 20.0),
            11.0,
            &Search::FULL,
            &Acceptance::default(),
        )
        .unwrap();
        assert!(map.is_none() && !fix.accepted && fix.evaluations == 0);
        assert_eq!(fix.reason.map(|r| r.kind()), Some("relief"));
    }

    #[test]
    fn a_best_candidate_on_the_windows_edge_is_rejected_unless_allowed() {
        let (local, global) = maps(|k| (k % 10) as f32);
        // Best on the east column of the 11 x 11 grid, then one cell inside it.
        for (best, edge) in [(5 * 11 + 10, true), (5 * 11 + 9, false)] {
            let mut scores = vec![0.0; 11 * 11];
            scores[best] = 0.9;
            let matcher = Fixed {
                map: ScoreMap {
                    size: 11,
                    step_m: 1.0,
                    prior: (20.0, 20.0),
                    scores,
                },
                floor: 0.0,
            };
            for reject in [true, false] {
                let acceptance = Acceptance {
                    reject_window_edge: reject,
                    ..Acceptance::default()
                };
                let run = |search: &Search| {
                    localize(
                        &matcher,
                        &local,
                        &global,
                        (20.0, 20.0),
                        11.0,
                        search,
                        &acceptance,
                    )
                    .unwrap()
                    .0
                };
                let fix = run(&Search::FULL);
                let rejected = fix.reason.as_ref().map(Rejection::kind) == Some("edge");
                assert_eq!(
                    rejected,
                    edge && reject,
                    "{best} {reject}: {:?}",
                    fix.reason
                );
                assert_eq!(fix.accepted, !(edge && reject));
                if rejected {
                    assert!(fix.reason.unwrap().to_string().contains("widen --window"));
                }
            }
        }
    }

    #[test]
    fn a_mostly_unobserved_local_map_is_rejected_for_every_matcher() {
        // 15 of 100 cells observed: under the default 20 %.
        let (local, global) = maps(|k| {
            if k % 20 < 3 {
                (k % 10) as f32
            } else {
                f32::NAN
            }
        });
        let matcher = Fixed {
            map: ScoreMap {
                size: 1,
                step_m: 1.0,
                prior: (20.0, 20.0),
                scores: vec![1.0],
            },
            floor: 0.0,
        };
        let (fix, map) = localize(
            &matcher,
            &local,
            &global,
            (20.0, 20.0),
            11.0,
            &Search::FULL,
            &Acceptance::default(),
        )
        .unwrap();
        assert!(map.is_none() && !fix.accepted && fix.evaluations == 0);
        let reason = fix.reason.unwrap();
        assert_eq!(reason.kind(), "observed");
        assert_eq!(
            reason.to_string(),
            "only 15 % of the local map is observed (needs 20 %): too little to match"
        );
    }

    #[test]
    fn the_peak_radius_is_in_orbital_cells() {
        // On 30 m cells, a runner-up two cells (60 m) from the best lies
        // inside the 5-cell radius, so the peak stands out; a 5 m radius
        // would have counted it as another place and rejected the fix.
        use crate::raster::GeoTransform;
        let local = Raster::from_fn(
            10,
            10,
            GeoTransform::new(450.0, 750.0, 30.0, 30.0).unwrap(),
            |c, _| c as f32 * 10.0,
        )
        .unwrap();
        let gt = GeoTransform::new(0.0, 1200.0, 30.0, 30.0).unwrap();
        let global = Raster::new(40, 40, vec![0.0; 1600], gt).unwrap();
        let mut scores = vec![0.0; 11 * 11];
        scores[5 * 11 + 5] = 0.9;
        scores[5 * 11 + 7] = 0.89;
        let map = ScoreMap {
            size: 11,
            step_m: 30.0,
            prior: (600.0, 600.0),
            scores,
        };
        assert!((map.distinctiveness(5.0) - 0.01).abs() < 1e-6);
        assert!((map.distinctiveness(150.0) - 0.9).abs() < 1e-6);
        let matcher = Fixed { map, floor: 0.0 };
        let (fix, _) = localize(
            &matcher,
            &local,
            &global,
            (600.0, 600.0),
            330.0,
            &Search::FULL,
            &Acceptance::default(),
        )
        .unwrap();
        assert!(fix.accepted, "{:?}", fix.reason);
        assert!((fix.distinctiveness - 0.9).abs() < 1e-6);
    }
}
