//! The rover-log format (`marsloc-rover-log/1`): recorded local maps with
//! the poses they were seen from, read by `marsloc evaluate --log` and
//! `marsloc dataset`, written by the traverse simulator
//! ([`crate::sim::traverse`]) or by a converter from a real rover's logs.
//!
//! # Directory format (`marsloc-rover-log/1`)
//!
//! ```text
//! LOGDIR/
//!   manifest.toml   format, global DEM file, pose-to-map offset, local map size
//!   poses.csv       id,traverse,time,x,y,heading[,true_x,true_y]
//!   global.tif      the orbital DEM (map frame)
//!   local/000000.tif ...  one local map per pose row, named by id
//! ```
//!
//! Poses are in the rover's frame: map coordinates are `x + offset_x_m`,
//! `y + offset_y_m` ([`RoverLog::map_position`], [`RoverLog::truth_position`];
//! `marsloc localize --log LOGDIR --pose ID` does this for the user). `time` is seconds from the start of the traverse,
//! `heading` degrees clockwise from north. Each local map is a rover-centred
//! GeoTIFF (NaN where nothing was seen) placed in the pose frame. Logs from
//! a real rover need only `x, y` (its GPS or best estimate); simulated logs
//! add `true_x, true_y`, the position before odometry drift.

use crate::error::{Error, Result};
use crate::io::{self, ReadOptions, write_atomic};
use crate::raster::Raster;
use crate::window::window_at_world;
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};

/// The `manifest.toml` of a rover-log directory.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Manifest {
    /// Always `marsloc-rover-log/1`.
    pub format: String,
    /// The global DEM, relative to the directory.
    pub global_dem: String,
    /// Map x = pose x + this.
    pub offset_x_m: f64,
    /// Map y = pose y + this.
    pub offset_y_m: f64,
    /// Cell size of the local maps, metres.
    pub local_resolution_m: f64,
    /// Cells per side of the local maps.
    pub local_cells: usize,
}

/// The format tag written into manifests.
pub const FORMAT: &str = "marsloc-rover-log/1";

/// One row of `poses.csv`.
#[derive(Debug, Clone, PartialEq)]
pub struct Pose {
    /// Row id; the local map is `local/{id:06}.tif`.
    pub id: u64,
    /// Traverse number, for splitting.
    pub traverse: u32,
    /// Seconds since the traverse started.
    pub time_s: f64,
    /// Recorded position, pose frame.
    pub x: f64,
    /// Recorded position, pose frame.
    pub y: f64,
    /// Degrees clockwise from north.
    pub heading_deg: f64,
    /// Position before drift, when known (simulated logs).
    pub truth: Option<(f64, f64)>,
}

/// The most of a pose's local map that may be unobserved for it to be used
/// (the thesis's filter).
pub const MAX_LOCAL_NAN: f64 = 0.65;
/// The most of the orbital patch around a pose that may be no data for it
/// to be used (the thesis's filter).
pub const MAX_GLOBAL_NAN: f64 = 0.05;

/// A rover log in memory.
#[derive(Debug, Clone)]
pub struct RoverLog {
    /// The manifest.
    pub manifest: Manifest,
    /// One pose per local map.
    pub poses: Vec<Pose>,
    /// Local maps, rover-centred, in the pose frame.
    pub local_maps: Vec<Raster>,
    /// The global DEM.
    pub global: Raster,
}

impl RoverLog {
    /// Writes the log as a `marsloc-rover-log/1` directory (created if needed).
    pub fn write(&self, dir: impl AsRef<Path>) -> Result<()> {
        let dir = dir.as_ref();
        std::fs::create_dir_all(dir.join("local")).map_err(|e| Error::io(dir, e))?;
        io::write_raster(&self.global, dir.join(&self.manifest.global_dem))?;
        for (p, m) in self.poses.iter().zip(&self.local_maps) {
            io::write_raster(m, dir.join("local").join(format!("{:06}.tif", p.id)))?;
        }
        let mut csv = String::from("id,traverse,time,x,y,heading,true_x,true_y\n");
        for p in &self.poses {
            let (tx, ty) = p.truth.map_or((String::new(), String::new()), |(a, b)| {
                (format!("{a:.3}"), format!("{b:.3}"))
            });
            csv.push_str(&format!(
                "{},{},{:.1},{:.3},{:.3},{:.2},{tx},{ty}\n",
                p.id, p.traverse, p.time_s, p.x, p.y, p.heading_deg
            ));
        }
        write_atomic(dir.join("poses.csv"), csv.as_bytes())?;
        let manifest =
            toml::to_string_pretty(&self.manifest).map_err(|e| Error::invalid(e.to_string()))?;
        write_atomic(dir.join("manifest.toml"), manifest.as_bytes())
    }

    /// Reads a rover-log directory.
    pub fn load(dir: impl AsRef<Path>) -> Result<Self> {
        let dir = dir.as_ref();
        let mpath = dir.join("manifest.toml");
        let text = std::fs::read_to_string(&mpath).map_err(|e| Error::io(&mpath, e))?;
        let manifest: Manifest = toml::from_str(&text)
            .map_err(|e| Error::format(&mpath, "rover log", e.message().to_string()))?;
        if manifest.format != FORMAT {
            return Err(Error::format(
                &mpath,
                "rover log",
                format!("format {:?} is not {FORMAT}", manifest.format),
            ));
        }
        let global = io::read_dem(dir.join(&manifest.global_dem), &ReadOptions::default())?.raster;
        let ppath = dir.join("poses.csv");
        let poses = parse_poses(&ppath)?;
        for p in &poses {
            let (x, y) = (p.x + manifest.offset_x_m, p.y + manifest.offset_y_m);
            if !global.contains_world(x, y) {
                let (x0, y0, x1, y1) = global.extent();
                return Err(Error::format(
                    &ppath,
                    "poses.csv",
                    format!(
                        "pose {} at map ({x:.1}, {y:.1}) lies outside the global DEM ({x0:.1}..{x1:.1}, {y0:.1}..{y1:.1})",
                        p.id
                    ),
                ));
            }
        }
        let local_maps = poses
            .iter()
            .map(|p| io::read_dem(local_path(dir, p.id), &ReadOptions::default()).map(|d| d.raster))
            .collect::<Result<Vec<_>>>()?;
        Ok(Self {
            manifest,
            poses,
            local_maps,
            global,
        })
    }

    /// The map-frame position of a pose.
    pub fn map_position(&self, pose: &Pose) -> (f64, f64) {
        (
            pose.x + self.manifest.offset_x_m,
            pose.y + self.manifest.offset_y_m,
        )
    }

    /// The map-frame true position of a pose, when the log knows it
    /// (simulated logs).
    pub fn truth_position(&self, pose: &Pose) -> Option<(f64, f64)> {
        pose.truth
            .map(|(x, y)| (x + self.manifest.offset_x_m, y + self.manifest.offset_y_m))
    }

    /// The index of the pose with row id `id`; the error names the log.
    pub fn pose_index(&self, id: u64, dir: &Path) -> Result<usize> {
        self.poses.iter().position(|p| p.id == id).ok_or_else(|| {
            Error::invalid(format!(
                "{}: no pose {id} in poses.csv (ids {}..{})",
                dir.display(),
                self.poses.first().map_or(0, |p| p.id),
                self.poses.last().map_or(0, |p| p.id)
            ))
        })
    }

    /// Indices of the poses that pass [`Self::filtered`] at the thesis's
    /// limits, [`MAX_LOCAL_NAN`] and [`MAX_GLOBAL_NAN`]: the poses every
    /// evaluation, dataset and calibration of a log uses.
    pub fn thesis_filtered(&self) -> Result<Vec<usize>> {
        self.filtered(MAX_LOCAL_NAN, MAX_GLOBAL_NAN)
    }

    /// Indices of the poses that pass the thesis's filters: the local map at
    /// most `max_local_nan` NaN (0.65), the global patch around the pose
    /// (the local map's extent) at most `max_global_nan` NaN (0.05).
    pub fn filtered(&self, max_local_nan: f64, max_global_nan: f64) -> Result<Vec<usize>> {
        let side_m = self.manifest.local_cells as f64 * self.manifest.local_resolution_m;
        let n = ((side_m / self.global.resolution_m()).round() as usize).max(1);
        let mut keep = Vec::new();
        for (i, (p, m)) in self.poses.iter().zip(&self.local_maps).enumerate() {
            if m.nan_fraction() > max_local_nan {
                continue;
            }
            let (x, y) = self.map_position(p);
            let g = window_at_world(&self.global, x, y, n, n)?;
            if g.nan_fraction() > max_global_nan {
                continue;
            }
            keep.push(i);
        }
        Ok(keep)
    }

    /// Splits pose indices into (training, validation) by traverse.
    pub fn split_by_traverse(
        &self,
        indices: &[usize],
        validation_traverses: &[u32],
    ) -> (Vec<usize>, Vec<usize>) {
        indices
            .iter()
            .partition(|&&i| !validation_traverses.contains(&self.poses[i].traverse))
    }
}

/// The local map file of pose `id` in the log directory `dir`.
pub fn local_path(dir: &Path, id: u64) -> PathBuf {
    dir.join("local").join(format!("{id:06}.tif"))
}

fn parse_poses(path: &Path) -> Result<Vec<Pose>> {
    let text = std::fs::read_to_string(path).map_err(|e| Error::io(path, e))?;
    let mut lines = text.lines();
    let header: Vec<&str> = lines
        .next()
        .unwrap_or("")
        .split(',')
        .map(str::trim)
        .collect();
    let col = |name: &str| header.iter().position(|h| *h == name);
    let need = ["id", "traverse", "time", "x", "y", "heading"];
    let idx: Vec<usize> = need
        .iter()
        .map(|n| col(n).ok_or_else(|| Error::format(path, "poses.csv", format!("no column {n:?}"))))
        .collect::<Result<_>>()?;
    let (tx, ty) = (col("true_x"), col("true_y"));
    let mut poses = Vec::new();
    for (k, line) in lines.enumerate().filter(|(_, l)| !l.trim().is_empty()) {
        let f: Vec<&str> = line.split(',').map(str::trim).collect();
        let bad =
            |what: &str| Error::format(path, "poses.csv", format!("line {}: bad {what}", k + 2));
        let num = |i: usize, what: &str| -> Result<f64> {
            f.get(i)
                .and_then(|s| s.parse::<f64>().ok())
                .filter(|v| v.is_finite())
                .ok_or_else(|| bad(what))
        };
        let truth = match (tx.and_then(|i| f.get(i)), ty.and_then(|i| f.get(i))) {
            (Some(a), Some(b)) if !a.is_empty() && !b.is_empty() => Some((
                a.parse().map_err(|_| bad("true_x"))?,
                b.parse().map_err(|_| bad("true_y"))?,
            )),
            _ => None,
        };
        poses.push(Pose {
            id: f
                .get(idx[0])
                .and_then(|s| s.parse().ok())
                .ok_or_else(|| bad("id"))?,
            traverse: f
                .get(idx[1])
                .and_then(|s| s.parse().ok())
                .ok_or_else(|| bad("traverse"))?,
            time_s: num(idx[2], "time")?,
            x: num(idx[3], "x")?,
            y: num(idx[4], "y")?,
            heading_deg: num(idx[5], "heading")?,
            truth,
        });
    }
    if poses.is_empty() {
        return Err(Error::format(path, "poses.csv", "no poses"));
    }
    Ok(poses)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_manifest_of_another_format_and_a_pose_table_without_heading_are_refused() {
        let dir = tempfile::tempdir().unwrap();
        std::fs::write(dir.path().join("manifest.toml"), "format = \"other\"").unwrap();
        assert!(RoverLog::load(dir.path()).is_err());
        std::fs::write(
            dir.path().join("poses.csv"),
            "id,traverse,time,x,y\n1,0,0,1,2\n",
        )
        .unwrap();
        let e = parse_poses(&dir.path().join("poses.csv"))
            .unwrap_err()
            .to_string();
        assert!(e.contains("poses.csv") && e.contains("heading"), "{e}");
    }
}
