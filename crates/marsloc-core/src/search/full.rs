//! The full search: every cell of the window, one score map (the thesis's
//! and GA SLAM's way, and the only one that gives the whole map for a
//! heatmap and for matchers that judge their own fixes).

use super::{Found, Scorer};
use crate::error::Result;

/// Scores every candidate of a `window_m` square around `prior`.
pub fn search(
    scorer: &Scorer,
    prior: (f64, f64),
    window_m: f64,
    peak_radius_m: f64,
) -> Result<Found> {
    let (map, angles) = scorer.score_map(prior, window_m)?;
    let (i, j, score) = map.best();
    Ok(Found {
        at: map.peak_position(),
        score,
        distinctiveness: map.distinctiveness(peak_radius_m),
        evaluations: map.scores.len() * scorer.rotations(),
        yaw_deg: angles.get(j * map.size + i).copied(),
        map: Some(map),
    })
}
