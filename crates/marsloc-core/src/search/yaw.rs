//! Yaw hypotheses: the rover's heading may be off, so the local map is
//! scored turned by each angle of a range ([`super::Scorer`] keeps, per
//! candidate, the best rotation).

use crate::error::{Error, Result};
use crate::raster::Raster;
use serde::Serialize;

/// Rotations of the local map tried at each candidate: every `step_deg`
/// within plus or minus `range_deg`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, serde::Deserialize)]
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

#[cfg(test)]
mod tests {
    use super::*;
    use crate::matching::ncc::NccMatcher;
    use crate::search::Scorer;
    use crate::sim::terrain::{TerrainConfig, synthesize};
    use crate::window::window_at_world;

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
        let (plain, _) = Scorer::new(&NccMatcher, &local, &dem, None)
            .unwrap()
            .score_map(prior, 31.0)
            .unwrap();
        let yaw = YawSearch {
            range_deg: 20.0,
            step_deg: 5.0,
        };
        let scorer = Scorer::new(&NccMatcher, &local, &dem, Some(&yaw)).unwrap();
        assert_eq!(scorer.rotations(), 9);
        let (map, angles) = scorer.score_map(prior, 31.0).unwrap();
        let (i, j, s) = map.best();
        assert_eq!(map.position(i, j), truth);
        assert_eq!(angles[j * map.size + i], -10.0);
        assert!(
            s > plain.best().2 + 0.05,
            "yaw search {s} vs none {}",
            plain.best().2
        );
        // Scattered points take the best rotation too (their scores differ
        // slightly from the map's: the one-cell region's border gradients).
        let (pts, pa) = scorer.score_points(&[truth, (140.0, 140.0)]).unwrap();
        assert_eq!(pa[0], -10.0);
        assert!(pts[0] > pts[1] + 0.05, "{pts:?}");
        assert!(
            YawSearch {
                range_deg: 5.0,
                step_deg: 0.0
            }
            .angles()
            .is_err()
        );
    }
}
