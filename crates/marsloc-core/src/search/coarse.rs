//! Coarse-to-fine: a grid every `step_cells` cells over the window, then
//! every cell within a step of the best coarse candidate. About
//! `step_cells`^2 times fewer candidates than the full search; it can miss
//! a narrow peak that falls between coarse candidates.

use super::{Found, Scorer, argmax, snap, sparse_distinctiveness};
use crate::error::Result;

/// Coarse grid, then a fine window around its best candidate.
pub fn search(
    scorer: &Scorer,
    prior: (f64, f64),
    window_m: f64,
    step_cells: usize,
    peak_radius_m: f64,
) -> Result<Found> {
    let global = scorer.global;
    let res = global.resolution_m();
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
    let (scores, _) = scorer.score_points(&pts)?;
    let centre = pts[argmax(&scores)];
    let (fine, angles) = scorer.score_map(centre, 2.0 * step + res)?;
    let (i, j, score) = fine.best();
    let at = fine.peak_position();
    Ok(Found {
        at,
        score,
        distinctiveness: sparse_distinctiveness(at, score, &pts, &scores, peak_radius_m),
        evaluations: (pts.len() + fine.scores.len()) * scorer.rotations(),
        map: None,
        yaw_deg: angles.get(j * fine.size + i).copied(),
    })
}
