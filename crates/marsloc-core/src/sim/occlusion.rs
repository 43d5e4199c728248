//! Ray-cast occlusion: which cells a sensor on a mast above the rover sees.
//!
//! A cell is visible when the straight segment from the sensor to the cell's
//! surface point stays above the terrain. Marching every ray cell by cell
//! (the thesis's method: about 2 s per 80 x 80 patch in Python, 5.7 ms as a
//! compiled kernel) costs O(n^1.5); this module sweeps the grid once instead,
//! in rings of growing Chebyshev distance from the sensor, carrying for each
//! cell the steepest elevation angle (as a tangent) that any terrain between
//! it and the sensor subtends. A cell's blocking horizon is interpolated from
//! the two cells one ring inward on its line of sight (the XDraw scheme of
//! Franklin and Ray), so the whole patch costs O(n) and no allocation once a
//! [`OcclusionPlan`] is built for its size. [`visible_brute_force`] is the
//! per-ray reference the sweep is tested against.

use crate::error::{Error, Result};
use crate::raster::Raster;
use crate::window::sample_bilinear;

/// One cell of the sweep: its index, the two inner cells its horizon is
/// interpolated from, and the inverse of its distance to the sensor in cells.
#[derive(Debug, Clone, Copy)]
struct Step {
    cell: u32,
    q0: u32,
    q1: u32,
    w1: f32,
    inv_dist: f32,
}

/// The sweep order for one raster size and sensor position, reusable across
/// patches of that size.
#[derive(Debug, Clone)]
pub struct OcclusionPlan {
    width: usize,
    height: usize,
    observer: (f64, f64),
    /// Cells next to the sensor, seen directly: (index, inverse distance).
    direct: Vec<(u32, f32)>,
    /// The other cells in sweep order.
    steps: Vec<Step>,
    /// Distance of each cell to the sensor, in cells (for the range limit).
    dist: Vec<f32>,
}

impl OcclusionPlan {
    /// A plan for `width x height` rasters with the sensor above the index
    /// position `observer` (cell centres at integers).
    pub fn new(width: usize, height: usize, observer: (f64, f64)) -> Result<Self> {
        if width == 0 || height == 0 || width.saturating_mul(height) > u32::MAX as usize {
            return Err(Error::invalid(format!(
                "cannot plan occlusion for {width} x {height}"
            )));
        }
        let (ox, oy) = observer;
        if !(ox.is_finite() && oy.is_finite()) {
            return Err(Error::invalid("sensor position is not finite"));
        }
        let mut cells: Vec<(f64, usize, usize)> = (0..height)
            .flat_map(|j| (0..width).map(move |i| (i, j)))
            .map(|(i, j)| (((i as f64 - ox).abs()).max((j as f64 - oy).abs()), i, j))
            .collect();
        cells.sort_by(|a, b| a.0.total_cmp(&b.0));
        let idx = |i: usize, j: usize| (j * width + i) as u32;
        let mut direct = Vec::new();
        let mut steps = Vec::with_capacity(cells.len());
        let mut dist = vec![0.0f32; width * height];
        for (m, i, j) in cells {
            let (dx, dy) = (i as f64 - ox, j as f64 - oy);
            let d = (dx * dx + dy * dy).sqrt();
            let cell = idx(i, j);
            dist[cell as usize] = d as f32;
            let inv_dist = if d > 0.0 { (1.0 / d) as f32 } else { 0.0 };
            if m <= 1.0 + 1e-9 {
                direct.push((cell, inv_dist));
                continue;
            }
            // Step one cell back along the dominant axis; interpolate along the other.
            let (q0, q1, w1) = if dx.abs() >= dy.abs() {
                let qi = (i as f64 - dx.signum()) as usize;
                let qy = j as f64 - dy / dx.abs();
                let y0 = qy.floor().clamp(0.0, (height - 1) as f64);
                let y1 = (y0 + 1.0).min((height - 1) as f64);
                (
                    idx(qi, y0 as usize),
                    idx(qi, y1 as usize),
                    (qy - y0).clamp(0.0, 1.0) as f32,
                )
            } else {
                let qj = (j as f64 - dy.signum()) as usize;
                let qx = i as f64 - dx / dy.abs();
                let x0 = qx.floor().clamp(0.0, (width - 1) as f64);
                let x1 = (x0 + 1.0).min((width - 1) as f64);
                (
                    idx(x0 as usize, qj),
                    idx(x1 as usize, qj),
                    (qx - x0).clamp(0.0, 1.0) as f32,
                )
            };
            steps.push(Step {
                cell,
                q0,
                q1,
                w1,
                inv_dist,
            });
        }
        Ok(Self {
            width,
            height,
            observer,
            direct,
            steps,
            dist,
        })
    }

    /// A plan with the sensor above the centre of the raster.
    pub fn centered(width: usize, height: usize) -> Result<Self> {
        Self::new(
            width,
            height,
            ((width as f64 - 1.0) / 2.0, (height as f64 - 1.0) / 2.0),
        )
    }

    /// Raster size this plan is for.
    pub fn size(&self) -> (usize, usize) {
        (self.width, self.height)
    }

    /// Marks occluded (and out-of-range) cells of `z` as NaN in place.
    /// `horizon` is scratch space, resized as needed; `z_sensor` is the
    /// absolute sensor elevation. Panics when `z` is not of the plan's size.
    pub fn apply(
        &self,
        z: &mut [f32],
        resolution_m: f64,
        z_sensor: f32,
        max_range_m: Option<f64>,
        horizon: &mut Vec<f32>,
    ) {
        assert_eq!(
            z.len(),
            self.width * self.height,
            "raster size differs from the plan"
        );
        horizon.clear();
        horizon.resize(z.len(), f32::NEG_INFINITY);
        let k = 1.0 / resolution_m as f32;
        for &(c, inv_dist) in &self.direct {
            let v = z[c as usize];
            horizon[c as usize] = if v.is_nan() || inv_dist == 0.0 {
                f32::NEG_INFINITY
            } else {
                (v - z_sensor) * k * inv_dist
            };
        }
        for s in &self.steps {
            let c = s.cell as usize;
            let v = z[c];
            let (h0, h1) = (horizon[s.q0 as usize], horizon[s.q1 as usize]);
            let mut hq = h0 + (h1 - h0) * s.w1;
            if hq.is_nan() {
                hq = h0.max(h1); // both sides at -inf
            }
            let tan = (v - z_sensor) * k * s.inv_dist;
            if v.is_nan() {
                horizon[c] = hq;
            } else if tan < hq {
                horizon[c] = hq;
                z[c] = f32::NAN;
            } else {
                horizon[c] = tan;
            }
        }
        if let Some(r) = max_range_m {
            let max_dist = (r / resolution_m) as f32;
            for (v, &d) in z.iter_mut().zip(&self.dist) {
                if d > max_dist {
                    *v = f32::NAN;
                }
            }
        }
    }

    /// The sensor's elevation above `z`: terrain under the sensor plus the
    /// mast. Fails when there is no terrain under the sensor; panics when `z`
    /// is not of the plan's size.
    pub fn sensor_elevation(&self, z: &[f32], mast_height_m: f64) -> Result<f32> {
        assert_eq!(
            z.len(),
            self.width * self.height,
            "raster size differs from the plan"
        );
        // NaN-aware bilinear interpolation at the observer (as `sample_bilinear`).
        let (ox, oy) = self.observer;
        let (x0, y0) = (ox.floor(), oy.floor());
        let (fx, fy) = (ox - x0, oy - y0);
        let mut sum = 0.0f64;
        let mut wsum = 0.0f64;
        for (dx, dy, wt) in [
            (0, 0, (1.0 - fx) * (1.0 - fy)),
            (1, 0, fx * (1.0 - fy)),
            (0, 1, (1.0 - fx) * fy),
            (1, 1, fx * fy),
        ] {
            let (c, r) = (x0 as i64 + dx, y0 as i64 + dy);
            if wt <= 0.0 || c < 0 || r < 0 || c >= self.width as i64 || r >= self.height as i64 {
                continue;
            }
            let v = z[r as usize * self.width + c as usize];
            if !v.is_nan() {
                sum += f64::from(v) * wt;
                wsum += wt;
            }
        }
        if wsum < 0.5 {
            return Err(Error::invalid("no terrain under the sensor"));
        }
        Ok((sum / wsum + mast_height_m) as f32)
    }
}

/// Options of [`occlude`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct OcclusionOptions {
    /// Sensor height above the terrain under it, metres (thesis: 2).
    pub mast_height_m: f64,
    /// Cells farther than this from the sensor become NaN, metres.
    pub max_range_m: Option<f64>,
}

impl Default for OcclusionOptions {
    fn default() -> Self {
        Self {
            mast_height_m: 2.0,
            max_range_m: None,
        }
    }
}

/// A copy of `raster` with the cells that a sensor `mast_height_m` above its
/// centre cannot see set to NaN.
pub fn occlude(raster: &Raster, opts: &OcclusionOptions) -> Result<Raster> {
    if !(opts.mast_height_m.is_finite() && opts.mast_height_m >= 0.0) {
        return Err(Error::invalid(
            "mast height must be a non-negative number of metres",
        ));
    }
    let plan = OcclusionPlan::centered(raster.width(), raster.height())?;
    let mut z = raster.data().to_vec();
    let zs = plan.sensor_elevation(&z, opts.mast_height_m)?;
    plan.apply(
        &mut z,
        raster.resolution_m(),
        zs,
        opts.max_range_m,
        &mut Vec::new(),
    );
    raster.with_data(z)
}

/// Reference visibility by marching each ray in steps of `step_cells`: true
/// where the segment from the sensor at index position `observer`, elevation
/// `z_sensor`, to the cell's surface point never dips below the terrain
/// (the last half cell before the target is not tested, since the target's
/// own surface lies there).
pub fn visible_brute_force(
    raster: &Raster,
    observer: (f64, f64),
    z_sensor: f32,
    step_cells: f64,
) -> Vec<bool> {
    let (w, h) = (raster.width(), raster.height());
    let mut out = vec![false; w * h];
    for j in 0..h {
        for i in 0..w {
            let zt = raster.get(i, j);
            if zt.is_nan() {
                continue;
            }
            let (dx, dy) = (i as f64 - observer.0, j as f64 - observer.1);
            let len = (dx * dx + dy * dy).sqrt();
            let t_end = 1.0 - 0.5 / len.max(0.5);
            let n = (len / step_cells).ceil() as usize;
            let mut seen = true;
            for k in 1..n {
                let t = k as f64 / n as f64;
                if t >= t_end {
                    break;
                }
                let ground = sample_bilinear(raster, observer.0 + t * dx, observer.1 + t * dy);
                let ray = f64::from(z_sensor) + t * (f64::from(zt) - f64::from(z_sensor));
                if !ground.is_nan() && f64::from(ground) > ray + 1e-6 {
                    seen = false;
                    break;
                }
            }
            out[j * w + i] = seen;
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::GeoTransform;

    fn grid(n: usize, f: impl FnMut(usize, usize) -> f32) -> Raster {
        Raster::from_fn(n, n, GeoTransform::with_resolution(1.0).unwrap(), f).unwrap()
    }

    #[test]
    fn a_plane_sees_everything() {
        let r = grid(41, |c, row| 0.05 * c as f32 - 0.03 * row as f32);
        let o = occlude(&r, &OcclusionOptions::default()).unwrap();
        assert_eq!(o.nan_fraction(), 0.0);
    }

    #[test]
    fn a_wall_hides_what_is_behind_it() {
        // Sensor at (20, 20), 2 m up; a 5 m wall along column 26.
        let r = grid(41, |c, _| if c == 26 { 5.0 } else { 0.0 });
        let o = occlude(&r, &OcclusionOptions::default()).unwrap();
        for row in 10..31 {
            assert!(!o.get(26, row).is_nan(), "the wall itself is seen");
            for c in 28..41 {
                assert!(
                    o.get(c, row).is_nan(),
                    "({c}, {row}) behind the wall is hidden"
                );
            }
            assert!(!o.get(10, row).is_nan());
        }
    }

    #[test]
    fn a_pit_hides_its_floor() {
        // A 4 m deep pit with vertical walls, 6 cells wide, 10 cells from the sensor.
        let r = grid(41, |c, row| {
            if (30..36).contains(&c) && (17..24).contains(&row) {
                -4.0
            } else {
                0.0
            }
        });
        let o = occlude(&r, &OcclusionOptions::default()).unwrap();
        // Floor near the sensor-side wall is hidden; the far wall's foot is hidden too.
        for row in 18..23 {
            assert!(o.get(30, row).is_nan() && o.get(32, row).is_nan());
        }
        assert!(!o.get(29, 20).is_nan(), "the near rim is seen");
    }

    #[test]
    fn max_range_cuts_a_disc() {
        let r = grid(41, |_, _| 0.0);
        let o = occlude(
            &r,
            &OcclusionOptions {
                mast_height_m: 2.0,
                max_range_m: Some(10.0),
            },
        )
        .unwrap();
        assert!(o.get(20, 20 + 10).is_finite());
        assert!(o.get(20, 20 + 11).is_nan());
        assert!(o.get(28, 28).is_nan());
    }

    #[test]
    fn sweep_matches_brute_force_on_synthetic_terrain() {
        let cfg = crate::sim::terrain::TerrainConfig {
            width: 80,
            height: 80,
            seed: 5,
            ..Default::default()
        };
        let r = crate::sim::terrain::synthesize(&cfg).unwrap();
        let plan = OcclusionPlan::centered(80, 80).unwrap();
        let zs = plan.sensor_elevation(r.data(), 2.0).unwrap();
        let mut z = r.data().to_vec();
        plan.apply(&mut z, 1.0, zs, None, &mut Vec::new());
        let reference = visible_brute_force(&r, (39.5, 39.5), zs, 0.1);
        let agree = z
            .iter()
            .zip(&reference)
            .filter(|(v, seen)| v.is_finite() == **seen)
            .count();
        let frac = agree as f64 / z.len() as f64;
        assert!(frac > 0.97, "sweep agrees with brute force on {frac}");
    }
}
