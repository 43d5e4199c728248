//! Evaluation cases: simulated rover local maps with their true positions
//! and drifted priors, the input of `marsloc evaluate` and of a learned
//! matcher's calibration.

use crate::error::{Error, Result};
use crate::raster::{GeoTransform, Raster};
use crate::sim::pairs::{PairGenerator, SimConfig};
use rand::{RngExt, SeedableRng};
use rand_chacha::ChaCha8Rng;

/// One test case: a local map, where it truly is and where the rover
/// thinks it is.
#[derive(Debug, Clone)]
pub struct Case {
    /// The local map, placed at its true position.
    pub local: Raster,
    /// True world position of the local map's centre.
    pub truth: (f64, f64),
    /// The prior (drifted) position the search is centred on.
    pub prior: (f64, f64),
}

/// `count` simulated local maps on `dem` (noise, warp and occlusion as
/// `sim` says), each with a prior anywhere in a `window_m` square around
/// the truth that still holds the whole local map; reproducible from `seed`.
pub fn simulate_cases(
    dem: &Raster,
    sim: &SimConfig,
    count: usize,
    window_m: f64,
    seed: u64,
) -> Result<Vec<Case>> {
    let generator = PairGenerator::new(dem, sim.clone())?;
    let n = sim.local_size().cells;
    let res = sim.local_size().resolution_m;
    let half_l = n as f64 * res / 2.0;
    let (x0, y0, x1, y1) = dem.extent();
    let margin = window_m / 2.0 + half_l + 2.0;
    if x1 - x0 <= 2.0 * margin || y1 - y0 <= 2.0 * margin {
        return Err(Error::invalid(format!(
            "the DEM ({:.0} x {:.0} m) is too small for a {window_m:.0} m window and {:.0} m local maps",
            x1 - x0,
            y1 - y0,
            2.0 * half_l
        )));
    }
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let mut cases = Vec::with_capacity(count);
    let mut tries = 0;
    while cases.len() < count {
        tries += 1;
        if tries > 50 * count + 100 {
            return Err(Error::invalid(format!(
                "could not place {count} local maps with valid data on this DEM"
            )));
        }
        let truth = (
            rng.random_range(x0 + margin..x1 - margin),
            rng.random_range(y0 + margin..y1 - margin),
        );
        let Some(data) = generator.local_map_at(&mut rng, truth.0, truth.1)? else {
            continue;
        };
        let off = window_m / 2.0 - half_l.min(window_m / 4.0);
        let prior = (
            truth.0 + rng.random_range(-off..=off),
            truth.1 + rng.random_range(-off..=off),
        );
        let gt = GeoTransform::new(truth.0 - half_l, truth.1 + half_l, res, res)?;
        cases.push(Case {
            local: Raster::new(n, n, data, gt)?,
            truth,
            prior,
        });
    }
    Ok(cases)
}
