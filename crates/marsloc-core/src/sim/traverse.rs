//! A traverse simulator that writes rover-log datasets like the thesis's
//! Tenerife set from any DEM (the format itself, `marsloc-rover-log/1`, is
//! [`crate::io::rover_log`]'s).
//!
//! The simulator drives smooth random paths, and at each pose fuses what a
//! mast stereo camera saw over the last few poses: a limited field of view
//! and range, occlusion from the mast, range-dependent stereo noise
//! (`sigma = noise_at_10m_m * (r / 10 m)^2`), odometry drift in the recorded
//! poses, and now and then a triangular SLAM artefact like those of thesis
//! figure 2.9.

use crate::engine::input::{global_input, local_input};
use crate::error::{Error, Result};
use crate::inpaint::inpaint;
use crate::io::rover_log::{FORMAT, Manifest, Pose, RoverLog};
use crate::raster::{GeoTransform, Raster};
use crate::sim::occlusion::OcclusionPlan;
use crate::window::window_at_world;
use rand::{RngExt, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, Normal};
use serde::{Deserialize, Serialize};

/// Parameters of [`simulate`].
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct TraverseConfig {
    /// Number of traverses.
    pub traverses: u32,
    /// Poses per traverse.
    pub poses_per_traverse: usize,
    /// Distance between poses, metres.
    pub pose_spacing_m: f64,
    /// Rover speed, m/s (sets the time column).
    pub speed_m_per_s: f64,
    /// Heading change per pose, standard deviation, degrees.
    pub turn_std_deg: f64,
    /// Side of the local map, metres.
    pub map_length_m: f64,
    /// Local map cell size, metres.
    pub resolution_m: f64,
    /// Camera height, metres.
    pub mast_height_m: f64,
    /// Horizontal field of view, degrees.
    pub fov_deg: f64,
    /// Stereo range, metres.
    pub max_range_m: f64,
    /// Elevation noise at 10 m, metres (grows with range squared).
    pub noise_at_10m_m: f64,
    /// Views fused into each local map (this pose and the ones before).
    pub frames_per_map: usize,
    /// Odometry drift per metre travelled (standard deviation of the position error growth).
    pub drift_per_m: f64,
    /// Probability that a local map carries a triangular SLAM artefact.
    pub artefact_probability: f64,
    /// Random seed.
    pub seed: u64,
}

impl Default for TraverseConfig {
    fn default() -> Self {
        Self {
            traverses: 3,
            poses_per_traverse: 30,
            pose_spacing_m: 4.0,
            speed_m_per_s: 0.05,
            turn_std_deg: 12.0,
            map_length_m: 80.0,
            resolution_m: 1.0,
            mast_height_m: 2.0,
            fov_deg: 100.0,
            max_range_m: 40.0,
            noise_at_10m_m: 0.03,
            frames_per_map: 16,
            drift_per_m: 0.02,
            artefact_probability: 0.1,
            seed: 0,
        }
    }
}

/// Simulates `cfg.traverses` traverses over `dem`.
pub fn simulate(dem: &Raster, cfg: &TraverseConfig) -> Result<RoverLog> {
    let n = (cfg.map_length_m / cfg.resolution_m).round() as usize;
    if n < 8 || cfg.poses_per_traverse == 0 || cfg.traverses == 0 {
        return Err(Error::invalid(
            "traverse config: need >= 8 cells per map, >= 1 traverse and pose",
        ));
    }
    if !(cfg.pose_spacing_m > 0.0
        && cfg.speed_m_per_s > 0.0
        && cfg.max_range_m > 0.0
        && cfg.fov_deg > 0.0)
    {
        return Err(Error::invalid(
            "traverse config: spacing, speed, range and field of view must be positive",
        ));
    }
    let (x0, y0, x1, y1) = dem.extent();
    let margin = cfg.map_length_m * 0.5 + cfg.pose_spacing_m;
    if x1 - x0 < 2.0 * margin + cfg.pose_spacing_m || y1 - y0 < 2.0 * margin + cfg.pose_spacing_m {
        return Err(Error::invalid(format!(
            "the DEM ({:.0} x {:.0} m) is too small for {} m local maps",
            x1 - x0,
            y1 - y0,
            cfg.map_length_m
        )));
    }
    // Work at the local resolution.
    let terrain = if (dem.resolution_m() - cfg.resolution_m).abs() < 1e-9 {
        dem.clone()
    } else {
        crate::resample::resample_area(dem, cfg.resolution_m)?
    };
    let mut rng = ChaCha8Rng::seed_from_u64(cfg.seed);
    let offset = (x0.floor(), y0.floor());
    let mut poses = Vec::new();
    let mut maps = Vec::new();
    let mut id = 0u64;
    for t in 0..cfg.traverses {
        let path = drive(
            &terrain,
            cfg,
            &mut rng,
            (x0 + margin, y0 + margin, x1 - margin, y1 - margin),
        )?;
        let mut drift = (0.0f64, 0.0f64);
        let step_noise =
            Normal::new(0.0, cfg.drift_per_m * cfg.pose_spacing_m.sqrt()).expect("finite std");
        for (k, &(x, y, heading)) in path.iter().enumerate() {
            if k > 0 {
                drift.0 += step_noise.sample(&mut rng);
                drift.1 += step_noise.sample(&mut rng);
            }
            let views = &path[k.saturating_sub(cfg.frames_per_map - 1)..=k];
            let map = local_map(&terrain, cfg, &mut rng, (x, y), views, n)?;
            // Place the map in the pose frame, centred on the recorded pose.
            let (px, py) = (x - offset.0 + drift.0, y - offset.1 + drift.1);
            let half = 0.5 * n as f64 * cfg.resolution_m;
            let placed = Raster::new(
                n,
                n,
                map,
                GeoTransform::new(px - half, py + half, cfg.resolution_m, cfg.resolution_m)?,
            )?;
            poses.push(Pose {
                id,
                traverse: t,
                time_s: k as f64 * cfg.pose_spacing_m / cfg.speed_m_per_s,
                x: px,
                y: py,
                heading_deg: heading.to_degrees().rem_euclid(360.0),
                truth: Some((x - offset.0, y - offset.1)),
            });
            maps.push(placed);
            id += 1;
        }
    }
    Ok(RoverLog {
        manifest: Manifest {
            format: FORMAT.into(),
            global_dem: "global.tif".into(),
            offset_x_m: offset.0,
            offset_y_m: offset.1,
            local_resolution_m: cfg.resolution_m,
            local_cells: n,
        },
        poses,
        local_maps: maps,
        global: dem.clone(),
    })
}

/// A smooth random path: (x, y, heading in radians clockwise from north).
fn drive(
    terrain: &Raster,
    cfg: &TraverseConfig,
    rng: &mut ChaCha8Rng,
    b: (f64, f64, f64, f64),
) -> Result<Vec<(f64, f64, f64)>> {
    let turn = Normal::new(0.0, cfg.turn_std_deg.to_radians().max(1e-9)).expect("finite std");
    for _ in 0..100 {
        let (mut x, mut y) = (rng.random_range(b.0..=b.2), rng.random_range(b.1..=b.3));
        let (c, r) = terrain.world_to_pixel(x, y);
        if terrain
            .try_get(c as isize, r as isize)
            .is_none_or(f32::is_nan)
        {
            continue;
        }
        let mut heading = rng.random_range(0.0..std::f64::consts::TAU);
        let mut path = vec![(x, y, heading)];
        while path.len() < cfg.poses_per_traverse {
            heading += turn.sample(rng);
            let (mut nx, mut ny) = (
                x + cfg.pose_spacing_m * heading.sin(),
                y + cfg.pose_spacing_m * heading.cos(),
            );
            // Turn back towards the centre at the edges.
            if nx < b.0 || nx > b.2 || ny < b.1 || ny > b.3 {
                heading =
                    ((0.5 * (b.0 + b.2) - x).atan2(0.5 * (b.1 + b.3) - y)) + turn.sample(rng) * 0.5;
                nx = x + cfg.pose_spacing_m * heading.sin();
                ny = y + cfg.pose_spacing_m * heading.cos();
            }
            x = nx.clamp(b.0, b.2);
            y = ny.clamp(b.1, b.3);
            path.push((x, y, heading));
        }
        return Ok(path);
    }
    Err(Error::invalid(
        "found no valid start position for a traverse in 100 tries",
    ))
}

/// The fused local map at `centre` from the camera views at `views`.
fn local_map(
    terrain: &Raster,
    cfg: &TraverseConfig,
    rng: &mut ChaCha8Rng,
    centre: (f64, f64),
    views: &[(f64, f64, f64)],
    n: usize,
) -> Result<Vec<f32>> {
    let truth = window_at_world(terrain, centre.0, centre.1, n, n)?;
    let truth = if truth.nan_fraction() > 0.0 && truth.nan_fraction() < 1.0 {
        inpaint(&truth)?
    } else {
        truth
    };
    let res = cfg.resolution_m;
    let mut sum = vec![0.0f64; n * n];
    let mut count = vec![0u32; n * n];
    let unit = Normal::new(0.0, 1.0).expect("unit normal");
    let mut horizon = Vec::new();
    for &(vx, vy, heading) in views {
        // Camera position in the map's index coordinates.
        let (c, r) = truth.world_to_pixel(vx, vy);
        let obs = (c - 0.5, r - 0.5);
        if obs.0 < 0.0 || obs.1 < 0.0 || obs.0 > (n - 1) as f64 || obs.1 > (n - 1) as f64 {
            continue;
        }
        let plan = OcclusionPlan::new(n, n, obs)?;
        let mut seen = truth.data().to_vec();
        let Ok(zs) = plan.sensor_elevation(&seen, cfg.mast_height_m) else {
            continue;
        };
        plan.apply(&mut seen, res, zs, Some(cfg.max_range_m), &mut horizon);
        let half_fov = cfg.fov_deg.to_radians() / 2.0;
        for j in 0..n {
            for i in 0..n {
                let k = j * n + i;
                if seen[k].is_nan() {
                    continue;
                }
                let (dx, dy) = ((i as f64 - obs.0) * res, (obs.1 - j as f64) * res);
                let range = dx.hypot(dy);
                if range > 0.5 * res {
                    let bearing = dx.atan2(dy);
                    let off = (bearing - heading + std::f64::consts::PI)
                        .rem_euclid(std::f64::consts::TAU)
                        - std::f64::consts::PI;
                    if off.abs() > half_fov {
                        continue;
                    }
                }
                let sigma = cfg.noise_at_10m_m * (range / 10.0).powi(2);
                sum[k] += f64::from(seen[k]) + sigma * unit.sample(rng);
                count[k] += 1;
            }
        }
    }
    let mut map: Vec<f32> = sum
        .iter()
        .zip(&count)
        .map(|(&s, &c)| {
            if c == 0 {
                f32::NAN
            } else {
                (s / f64::from(c)) as f32
            }
        })
        .collect();
    if rng.random_bool(cfg.artefact_probability.clamp(0.0, 1.0)) {
        add_triangle_artefact(&mut map, n, rng);
    }
    Ok(map)
}

/// A SLAM artefact: a triangle of observed cells lifted or dropped by up to a metre.
fn add_triangle_artefact(map: &mut [f32], n: usize, rng: &mut ChaCha8Rng) {
    let p: Vec<(f64, f64)> = (0..3)
        .map(|_| {
            (
                rng.random_range(0.0..n as f64),
                rng.random_range(0.0..n as f64),
            )
        })
        .collect();
    let lift = rng.random_range(-1.0..1.0) as f32;
    let sign = |a: (f64, f64), b: (f64, f64), c: (f64, f64)| {
        (a.0 - c.0) * (b.1 - c.1) - (b.0 - c.0) * (a.1 - c.1)
    };
    for j in 0..n {
        for i in 0..n {
            let q = (i as f64 + 0.5, j as f64 + 0.5);
            let (d1, d2, d3) = (
                sign(q, p[0], p[1]),
                sign(q, p[1], p[2]),
                sign(q, p[2], p[0]),
            );
            let inside =
                !((d1 < 0.0 || d2 < 0.0 || d3 < 0.0) && (d1 > 0.0 || d2 > 0.0 || d3 > 0.0));
            if inside && !map[j * n + i].is_nan() {
                map[j * n + i] += lift;
            }
        }
    }
}

/// Training pairs from a rover log (the simulation's side of the format).
impl RoverLog {
    /// A training pair from pose `index`: its recorded local map (mean
    /// removed) and the global patch at the recorded position shifted by
    /// (`dx`, `dy`) metres (inpainted, mean removed), at the local map's size.
    pub fn pair(&self, index: usize, dx: f64, dy: f64) -> Result<crate::sim::pairs::Pair> {
        let pose = self
            .poses
            .get(index)
            .ok_or_else(|| Error::invalid(format!("pose index {index} out of range")))?;
        let n = self.manifest.local_cells;
        let (x, y) = self.map_position(pose);
        let grid = if (self.global.resolution_m() - self.manifest.local_resolution_m).abs() < 1e-9 {
            None
        } else {
            Some(crate::resample::resample_area(
                &self.global,
                self.manifest.local_resolution_m,
            )?)
        };
        let global = window_at_world(grid.as_ref().unwrap_or(&self.global), x + dx, y + dy, n, n)?;
        let at = |e: Error| Error::invalid(format!("pose {}: {e}", pose.id));
        let global = global_input(&global).map_err(at)?;
        let local = local_input(&self.local_maps[index]).map_err(at)?;
        Ok(crate::sim::pairs::Pair {
            local,
            global,
            x,
            y,
            dx,
            dy,
            distance_m: dx.hypot(dy),
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::sim::terrain::{TerrainConfig, synthesize};

    fn test_dem() -> Raster {
        let cfg = TerrainConfig {
            width: 220,
            height: 200,
            seed: 1,
            ..Default::default()
        };
        synthesize(&cfg).unwrap()
    }

    fn small_cfg() -> TraverseConfig {
        TraverseConfig {
            traverses: 2,
            poses_per_traverse: 5,
            frames_per_map: 3,
            seed: 4,
            ..Default::default()
        }
    }

    #[test]
    fn simulated_log_round_trips_and_filters() {
        let dem = test_dem();
        let log = simulate(&dem, &small_cfg()).unwrap();
        assert_eq!(log.poses.len(), 10);
        // Maps are partial (field of view, range, occlusion) but not empty.
        for m in &log.local_maps {
            let f = m.nan_fraction();
            assert!(f > 0.3 && f < 0.99, "NaN fraction {f}");
        }
        // Consecutive poses are one spacing apart (in truth).
        let (a, b) = (log.poses[0].truth.unwrap(), log.poses[1].truth.unwrap());
        assert!(((a.0 - b.0).hypot(a.1 - b.1) - 4.0).abs() < 1e-6);
        let dir = tempfile::tempdir().unwrap();
        log.write(dir.path()).unwrap();
        let back = RoverLog::load(dir.path()).unwrap();
        assert_eq!(back.poses.len(), 10);
        assert_eq!(back.manifest, log.manifest);
        assert!((back.poses[3].x - log.poses[3].x).abs() < 1e-3);
        let keep = back.filtered(0.99, 0.05).unwrap();
        assert!(!keep.is_empty());
        let p = back.pair(keep[0], 3.0, -4.0).unwrap();
        assert_eq!(
            (p.local.len(), p.global.len(), p.distance_m),
            (6400, 6400, 5.0)
        );
        assert!(p.global.iter().all(|v| v.is_finite()));
        let (train, val) = back.split_by_traverse(&keep, &[1]);
        assert!(train.iter().all(|&i| back.poses[i].traverse == 0));
        assert!(val.iter().all(|&i| back.poses[i].traverse == 1));
        // The strict thesis filter drops maps that are more than 65 % empty.
        let strict = back.filtered(0.0, 0.05).unwrap();
        assert!(strict.is_empty());
    }

    #[test]
    fn bad_logs_and_small_dems_are_errors() {
        let t = GeoTransform::with_resolution(1.0).unwrap();
        let small = Raster::filled(60, 60, 0.0, t).unwrap();
        assert!(simulate(&small, &small_cfg()).is_err());
        let dir = tempfile::tempdir().unwrap();
        // A pose outside the global DEM.
        let dem = test_dem();
        let log = simulate(&dem, &small_cfg()).unwrap();
        log.write(dir.path()).unwrap();
        let csv = std::fs::read_to_string(dir.path().join("poses.csv")).unwrap();
        let moved = csv.replacen("\n0,0,0.0,", "\n0,0,0.0,9999", 1);
        std::fs::write(dir.path().join("poses.csv"), moved).unwrap();
        let e = RoverLog::load(dir.path()).unwrap_err().to_string();
        assert!(e.contains("outside the global DEM"), "{e}");
    }
}
