//! Search strategies: which candidate centres of the window around the prior
//! a [`Matcher`] scores, and which of them is best.
//!
//! A [`Search`] is a [`Strategy`] (every cell, coarse-to-fine, or a particle
//! filter; one file each) and an optional [`YawSearch`]: with yaw, every
//! strategy scores the local map turned by each angle and keeps, per
//! candidate, the best. Strategies only find; whether what they found is a
//! fix is [`crate::localize::Acceptance`]'s job, in one place for all of
//! them.

pub mod coarse;
pub mod full;
pub mod particles;
pub mod yaw;

pub use yaw::{YawSearch, rotated};

use crate::error::Result;
use crate::matching::{Matcher, ScoreMap};
use crate::raster::Raster;
use serde::Serialize;

/// How candidates are chosen.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, serde::Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case")]
pub enum Strategy {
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

/// The coarse grid's step of the coarse-to-fine search by default, cells.
pub const DEFAULT_COARSE_STEP: usize = 4;
/// The particle filter's candidates per round by default.
pub const DEFAULT_PARTICLES: usize = 200;
/// The particle filter's rounds by default.
pub const DEFAULT_ROUNDS: usize = 6;

impl Strategy {
    /// The name [`Strategy::named`] reads back (`full`, `coarse`, `particles`).
    pub fn name(&self) -> &'static str {
        match self {
            Strategy::Full => "full",
            Strategy::CoarseToFine { .. } => "coarse",
            Strategy::Particles { .. } => "particles",
        }
    }

    /// A strategy by the name the CLI and the Python package use (`full`,
    /// `coarse`, `particles`), with the default settings; `seed` seeds the
    /// particle filter.
    pub fn named(name: &str, seed: u64) -> Result<Self> {
        [
            Strategy::Full,
            Strategy::CoarseToFine {
                step_cells: DEFAULT_COARSE_STEP,
            },
            Strategy::Particles {
                particles: DEFAULT_PARTICLES,
                iterations: DEFAULT_ROUNDS,
                seed,
            },
        ]
        .into_iter()
        .find(|s| s.name() == name)
        .ok_or_else(|| {
            crate::error::Error::invalid(format!(
                "unknown search {name:?}: use full, coarse or particles"
            ))
        })
    }
}

/// A search: the strategy and, optionally, the yaw hypotheses.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, serde::Deserialize)]
pub struct Search {
    /// Which candidates are scored.
    pub strategy: Strategy,
    /// Rotations of the local map tried at each candidate (none: only the
    /// map as given).
    pub yaw: Option<YawSearch>,
}

impl Search {
    /// Refuses, before any fix, a search that makes no full score map for
    /// a matcher that judges its fixes on one (the calibrated dense
    /// matcher): every fix would be rejected, after scoring its candidates
    /// one by one.
    pub fn check_for(&self, matcher: &dyn Matcher) -> Result<()> {
        if matcher.has_own_acceptance() && self.strategy != Strategy::Full {
            let why = crate::localize::Rejection::NeedsFullSearch {
                method: matcher.name().to_string(),
            };
            return Err(crate::error::Error::invalid(format!(
                "the {} search makes no score map, and {why}",
                self.strategy.name()
            )));
        }
        Ok(())
    }

    /// Every cell of the window, no yaw: the thesis's search.
    pub const FULL: Self = Self {
        strategy: Strategy::Full,
        yaw: None,
    };

    /// `strategy` with no yaw.
    pub fn new(strategy: Strategy) -> Self {
        Self {
            strategy,
            yaw: None,
        }
    }

    /// The same search with these yaw hypotheses.
    pub fn with_yaw(self, yaw: Option<YawSearch>) -> Self {
        Self { yaw, ..self }
    }

    /// The same search with the particle filter's draws seeded by `seed`
    /// (other strategies draw nothing), so that each fix of an evaluation
    /// gets its own draws, reproducibly.
    pub fn reseeded(self, seed: u64) -> Self {
        match self.strategy {
            Strategy::Particles {
                particles,
                iterations,
                ..
            } => Self {
                strategy: Strategy::Particles {
                    particles,
                    iterations,
                    seed,
                },
                ..self
            },
            _ => self,
        }
    }

    /// A short name for reports: `full`, `coarse` or `particles`, with the
    /// yaw range when there is one.
    pub fn describe(&self) -> String {
        let s = match self.strategy {
            Strategy::Full => "full".to_string(),
            Strategy::CoarseToFine { step_cells } => format!("coarse (step {step_cells} cells)"),
            Strategy::Particles {
                particles,
                iterations,
                ..
            } => format!("particles ({particles} x {iterations} rounds)"),
        };
        match self.yaw {
            Some(y) => format!("{s}, yaw +-{} deg every {} deg", y.range_deg, y.step_deg),
            None => s,
        }
    }
}

/// What a search found, before acceptance.
#[derive(Debug, Clone)]
pub struct Found {
    /// World position of the best candidate.
    pub at: (f64, f64),
    /// Its score.
    pub score: f32,
    /// Best score minus the best score farther than the peak radius, among
    /// the candidates scored (NaN when none is that far).
    pub distinctiveness: f32,
    /// Candidates scored (times the yaw hypotheses).
    pub evaluations: usize,
    /// The whole score map (full search only).
    pub map: Option<ScoreMap>,
    /// The rotation of the local map that scored best, degrees (yaw search only).
    pub yaw_deg: Option<f64>,
}

/// A matcher bound to one local map (turned by each yaw hypothesis) and the
/// orbital map: what the strategies call. Per candidate, the best score over
/// the rotations counts.
pub struct Scorer<'a> {
    matcher: &'a dyn Matcher,
    global: &'a Raster,
    /// (angle, local map turned by it); one entry at 0 without yaw.
    locals: Vec<(f64, Raster)>,
}

impl<'a> Scorer<'a> {
    /// Turns `local` by each angle of `yaw` once, up front.
    pub fn new(
        matcher: &'a dyn Matcher,
        local: &Raster,
        global: &'a Raster,
        yaw: Option<&YawSearch>,
    ) -> Result<Self> {
        let locals = match yaw {
            None => vec![(0.0, local.clone())],
            Some(y) => y
                .angles()?
                .into_iter()
                .map(|a| Ok((a, rotated(local, a)?)))
                .collect::<Result<_>>()?,
        };
        Ok(Self {
            matcher,
            global,
            locals,
        })
    }

    /// Rotations tried per candidate.
    pub fn rotations(&self) -> usize {
        self.locals.len()
    }

    /// The score map of a `window_m` square around `prior`, and per
    /// candidate the angle that scored best.
    pub fn score_map(&self, prior: (f64, f64), window_m: f64) -> Result<(ScoreMap, Vec<f64>)> {
        let mut best: Option<(ScoreMap, Vec<f64>)> = None;
        for (angle, local) in &self.locals {
            let map = self
                .matcher
                .score_map(local, self.global, prior, window_m)?;
            keep_best(&mut best, map, *angle);
        }
        Ok(best.expect("a scorer holds at least one local map"))
    }

    /// Scores at `points`, best over the rotations, with the angle of each.
    pub fn score_points(&self, points: &[(f64, f64)]) -> Result<(Vec<f32>, Vec<f64>)> {
        let mut scores = vec![f32::NEG_INFINITY; points.len()];
        let mut angles = vec![0.0; points.len()];
        for (angle, local) in &self.locals {
            let s = self.matcher.score_points(local, self.global, points)?;
            for ((b, a), v) in scores.iter_mut().zip(angles.iter_mut()).zip(s) {
                if v > *b {
                    *b = v;
                    *a = *angle;
                }
            }
        }
        Ok((scores, angles))
    }
}

/// Folds `map` (scored at `angle`) into the running per-candidate best.
fn keep_best(best: &mut Option<(ScoreMap, Vec<f64>)>, map: ScoreMap, angle: f64) {
    match best.as_mut() {
        None => {
            let n = map.scores.len();
            *best = Some((map, vec![angle; n]));
        }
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

/// Runs `search` with `scorer` around `prior` in a `window_m` square;
/// `peak_radius_m` is the radius around the best candidate ignored when
/// measuring how much it stands out.
pub fn run(
    search: &Search,
    scorer: &Scorer,
    prior: (f64, f64),
    window_m: f64,
    peak_radius_m: f64,
) -> Result<Found> {
    let mut found = match search.strategy {
        Strategy::Full => full::search(scorer, prior, window_m, peak_radius_m)?,
        Strategy::CoarseToFine { step_cells } => {
            coarse::search(scorer, prior, window_m, step_cells, peak_radius_m)?
        }
        Strategy::Particles {
            particles,
            iterations,
            seed,
        } => particles::search(
            scorer,
            prior,
            window_m,
            particles,
            iterations,
            seed,
            peak_radius_m,
        )?,
    };
    if search.yaw.is_none() {
        found.yaw_deg = None;
    }
    Ok(found)
}

/// The centre of the orbital cell holding `p`.
fn snap(global: &Raster, p: (f64, f64)) -> (f64, f64) {
    let (c, r) = global.world_to_pixel(p.0, p.1);
    global.pixel_to_world(c.floor() + 0.5, r.floor() + 0.5)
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
    fn strategies_read_back_from_their_names_and_refuse_others() {
        for name in ["full", "coarse", "particles"] {
            assert_eq!(Strategy::named(name, 3).unwrap().name(), name);
        }
        assert_eq!(
            Strategy::named("particles", 3).unwrap(),
            Strategy::Particles {
                particles: DEFAULT_PARTICLES,
                iterations: DEFAULT_ROUNDS,
                seed: 3
            }
        );
        let err = Strategy::named("wide", 0).unwrap_err().to_string();
        assert!(err.contains("unknown search \"wide\""), "{err}");
    }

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

    #[test]
    fn reseeding_changes_only_the_particle_filter() {
        let p = Search::new(Strategy::Particles {
            particles: 10,
            iterations: 2,
            seed: 1,
        });
        assert_eq!(
            p.reseeded(9).strategy,
            Strategy::Particles {
                particles: 10,
                iterations: 2,
                seed: 9
            }
        );
        assert_eq!(Search::FULL.reseeded(9), Search::FULL);
    }
}
