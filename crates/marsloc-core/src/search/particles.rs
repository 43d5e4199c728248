//! A particle filter over the window: candidates drawn uniformly, then
//! resampled in proportion to `exp(20 * (score - best))` with a jitter that
//! halves each round (never below one cell). Reproducible from its seed.

use super::{Found, Scorer, snap, sparse_distinctiveness};
use crate::error::Result;
use rand::{RngExt, SeedableRng};

/// `particles` candidates per round for `iterations` rounds.
pub fn search(
    scorer: &Scorer,
    prior: (f64, f64),
    window_m: f64,
    particles: usize,
    iterations: usize,
    seed: u64,
    peak_radius_m: f64,
) -> Result<Found> {
    let global = scorer.global;
    let res = global.resolution_m();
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
    let mut best = (prior, f32::NEG_INFINITY, 0.0);
    let (mut seen, mut seen_scores) = (Vec::new(), Vec::new());
    let mut spread = half / 2.0;
    for _ in 0..iterations.max(1) {
        let (scores, angles) = scorer.score_points(&pts)?;
        evals += pts.len() * scorer.rotations();
        seen.extend_from_slice(&pts);
        seen_scores.extend_from_slice(&scores);
        for ((p, &s), &a) in pts.iter().zip(&scores).zip(&angles) {
            if s > best.1 {
                best = (*p, s, a);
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
    Ok(Found {
        at: best.0,
        score: best.1,
        distinctiveness: sparse_distinctiveness(best.0, best.1, &seen, &seen_scores, peak_radius_m),
        evaluations: evals,
        map: None,
        yaw_deg: Some(best.2),
    })
}
