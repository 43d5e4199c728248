//! Training pairs: a simulated rover local map, a patch of the orbital map
//! near it, and the distance between their centres (thesis section 2.1).
//!
//! [`PairGenerator`] holds a DEM (resampled once to the local and the global
//! patch resolution, which may differ) and makes pair `i` of a seed from its
//! own random stream (ChaCha8, stream `i`), so any pair can be rebuilt alone,
//! batches come out identical whatever the thread count, and generation
//! parallelises over pairs with rayon. Sampling retries are bounded: a DEM
//! that cannot yield a valid patch gives an error saying why, never a loop.

use crate::engine::input::{global_input, remove_mean};
use crate::error::{Error, Result};
use crate::gradient::slope;
use crate::inpaint::inpaint;
use crate::raster::Raster;
use crate::resample::at_resolution;
use crate::sim::distort::{NoiseTexture, random_perspective, warp};
use crate::sim::occlusion::OcclusionPlan;
use crate::window::window_at_world;
use rand::{RngExt, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, Normal};
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

/// How the global patch is shifted from the local one.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum ShiftMode {
    /// Each axis ~ N(0, shift_std_m).
    Normal,
    /// The thesis's boolean mode: half the pairs unshifted, half shifted by
    /// exactly `shift_std_m` in a random direction.
    Boolean,
    /// Each axis uniform within `+-shift_std_m`, then moved (by at most half
    /// a cell) so that the global patch lies on whole cells of the DEM, as
    /// an orbital window cut at a fix does: the dense matcher's training
    /// pairs, whose offset is then anywhere in the window, sub-cell.
    Uniform,
}

/// Everything that shapes a pair; the TOML a user writes (`[sim]` table).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct SimConfig {
    /// Side of the local map, metres (thesis: 80).
    pub map_length_m: f64,
    /// Cell size of the local map, metres (thesis: 1).
    pub resolution_m: f64,
    /// Side of the global patch, metres (default: same as the local map).
    pub global_map_length_m: Option<f64>,
    /// Cell size of the global patch, metres (default: same as the local map).
    pub global_resolution_m: Option<f64>,
    /// Reject a patch with more NaN than this fraction (thesis: 0.05).
    pub max_nan: f64,
    /// Apply the slope filter.
    pub slope_filter: bool,
    /// Slope (rise over run) above which a cell counts as steep.
    pub min_slope: f64,
    /// Fewest steep cells a patch may have, as a fraction.
    pub min_slope_fraction: f64,
    /// Most steep cells a patch may have, as a fraction.
    pub max_slope_fraction: f64,
    /// Simplex noise amplitude, metres (thesis: 0.2).
    pub noise_m: f64,
    /// Simplex noise feature size, metres.
    pub noise_feature_m: f64,
    /// Perspective warp scale (thesis: 0.01); 0 disables it.
    pub perspective_scale: f64,
    /// Apply ray-cast occlusion.
    pub occlusion: bool,
    /// Sensor height above the terrain, metres (thesis: 2).
    pub mast_height_m: f64,
    /// Cells farther than this from the sensor are not seen, metres.
    pub max_range_m: Option<f64>,
    /// Shift standard deviation, metres (thesis: 15).
    pub shift_std_m: f64,
    /// Normal or boolean shifts.
    pub shift_mode: ShiftMode,
    /// Tries per pair before giving up with an error.
    pub max_tries: usize,
}

impl Default for SimConfig {
    fn default() -> Self {
        Self {
            map_length_m: 80.0,
            resolution_m: 1.0,
            global_map_length_m: None,
            global_resolution_m: None,
            max_nan: 0.05,
            slope_filter: false,
            min_slope: 0.5,
            min_slope_fraction: 0.10,
            max_slope_fraction: 0.40,
            noise_m: 0.2,
            noise_feature_m: 10.0,
            perspective_scale: 0.01,
            occlusion: true,
            mast_height_m: 2.0,
            max_range_m: None,
            shift_std_m: 15.0,
            shift_mode: ShiftMode::Normal,
            max_tries: 200,
        }
    }
}

/// Size of a square patch: side in cells and cell size.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PatchSize {
    /// Cells per side.
    pub cells: usize,
    /// Cell size in metres.
    pub resolution_m: f64,
}

impl SimConfig {
    /// Reads a config from TOML text: either the fields at the top level or
    /// under a `[sim]` table (so one training TOML can hold it).
    pub fn from_toml(text: &str) -> Result<Self> {
        Self::from_table(Self::table_of(text)?)
    }

    /// Reads a config like [`SimConfig::from_toml`] for a verb that uses
    /// only the fields `used` (`verb` names it in the error): any other
    /// field, or any table beside `[sim]`, is refused by name rather than
    /// silently ignored.
    pub fn from_toml_using(text: &str, used: &[&str], verb: &str) -> Result<Self> {
        let value: toml::Table = text
            .parse()
            .map_err(|e: toml::de::Error| Error::invalid(e.to_string()))?;
        if value.contains_key("sim")
            && let Some(other) = value.keys().find(|k| k.as_str() != "sim")
        {
            return Err(Error::invalid(format!(
                "{other} is not used by {verb}: give it a sim config (the fields at the top level \
                 or under [sim] alone)"
            )));
        }
        let table = Self::table_of(text)?;
        if let Some(unused) = table.keys().find(|k| !used.contains(&k.as_str())) {
            return Err(Error::invalid(format!(
                "sim.{unused} is not used by {verb} (it uses {}): remove it",
                used.join(", ")
            )));
        }
        Self::from_table(table)
    }

    /// The `[sim]` table of a TOML text, or its top level when it has none.
    fn table_of(text: &str) -> Result<toml::Table> {
        let value: toml::Table = text
            .parse()
            .map_err(|e: toml::de::Error| Error::invalid(e.to_string()))?;
        Ok(match value.get("sim") {
            Some(toml::Value::Table(t)) => t.clone(),
            _ => value,
        })
    }

    fn from_table(table: toml::Table) -> Result<Self> {
        let cfg: SimConfig = table
            .try_into()
            .map_err(|e: toml::de::Error| Error::invalid(e.message().to_string()))?;
        cfg.validate()?;
        Ok(cfg)
    }

    /// The thesis's settings at a DEM's own cell size: 80 x 80-cell local
    /// maps (what `evaluate` simulates without a config).
    pub fn for_dem(dem: &Raster) -> Self {
        let res = dem.resolution_m();
        Self {
            resolution_m: res,
            map_length_m: 80.0 * res,
            ..Self::default()
        }
    }

    /// The local map's size.
    pub fn local_size(&self) -> PatchSize {
        PatchSize {
            cells: (self.map_length_m / self.resolution_m).round().max(1.0) as usize,
            resolution_m: self.resolution_m,
        }
    }

    /// The global patch's size.
    pub fn global_size(&self) -> PatchSize {
        let res = self.global_resolution_m.unwrap_or(self.resolution_m);
        let len = self.global_map_length_m.unwrap_or(self.map_length_m);
        PatchSize {
            cells: (len / res).round().max(1.0) as usize,
            resolution_m: res,
        }
    }

    /// Checks every field; the error names the field at fault.
    pub fn validate(&self) -> Result<()> {
        let bad = |s: &str| Err(Error::invalid(format!("sim config: {s}")));
        let pos = |v: f64| v.is_finite() && v > 0.0;
        if !pos(self.map_length_m) || !pos(self.resolution_m) {
            return bad("map_length_m and resolution_m must be positive");
        }
        if self.global_map_length_m.is_some_and(|v| !pos(v))
            || self.global_resolution_m.is_some_and(|v| !pos(v))
        {
            return bad("global_map_length_m and global_resolution_m must be positive");
        }
        if self.local_size().cells < 3 || self.global_size().cells < 3 {
            return bad("patches need at least 3 cells per side");
        }
        if self.local_size().cells > 4096 || self.global_size().cells > 4096 {
            return bad("patches may have at most 4096 cells per side");
        }
        if !(0.0..=1.0).contains(&self.max_nan) {
            return bad("max_nan must be within 0..1");
        }
        if !(self.shift_std_m >= 0.0
            && self.noise_m >= 0.0
            && self.mast_height_m >= 0.0
            && self.perspective_scale >= 0.0)
        {
            return bad(
                "shift_std_m, noise_m, mast_height_m and perspective_scale must not be negative",
            );
        }
        if !(self.noise_feature_m.is_finite() && self.noise_feature_m > 0.0) {
            return bad("noise_feature_m must be positive");
        }
        if self.max_tries == 0 {
            return bad("max_tries must be at least 1");
        }
        Ok(())
    }
}

/// One training pair.
#[derive(Debug, Clone, PartialEq)]
pub struct Pair {
    /// The simulated local map, mean removed, NaN where unseen (`local_cells^2`).
    pub local: Vec<f32>,
    /// The orbital patch, inpainted and mean removed (`global_cells^2`).
    pub global: Vec<f32>,
    /// World position of the local map's centre.
    pub x: f64,
    /// World position of the local map's centre.
    pub y: f64,
    /// Shift of the global patch's centre from the local one, east, metres.
    pub dx: f64,
    /// Shift of the global patch's centre from the local one, north, metres.
    pub dy: f64,
    /// `sqrt(dx^2 + dy^2)`: the label the network learns.
    pub distance_m: f64,
}

/// Pairs drawn in groups: `size` pairs whose local maps lie within
/// `radius_m` of one anchor on one DEM, so that every local map of a group
/// can be compared with every global patch of it, the true distance known
/// from the positions ([`group_distances`]). One pass through the branches
/// then supervises `size^2` distances instead of `size`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Grouping {
    /// Pairs per group (1 = independent pairs).
    pub size: usize,
    /// Local map centres lie within this distance of the group's anchor, metres.
    pub radius_m: f64,
}

/// The true distance between every local map and every global patch of each
/// group of `size` consecutive pairs: entry `(g, i, j)` at
/// `g * size^2 + i * size + j` is the distance from local map `i`'s centre
/// to global patch `j`'s. The diagonal holds the pairs' own labels.
pub fn group_distances(pairs: &[Pair], size: usize) -> Vec<f32> {
    let size = size.max(1);
    let mut out = Vec::with_capacity(pairs.len() * size);
    for group in pairs.chunks(size) {
        for l in group {
            for g in group {
                out.push((g.x + g.dx - l.x).hypot(g.y + g.dy - l.y) as f32);
            }
        }
    }
    out
}

/// Anything that makes numbered, reproducible pairs: one DEM's
/// [`PairGenerator`] or a [`PairMix`] of several. The trainer's
/// [`PairStream`](crate::sim::stream::PairStream) takes any of them.
pub trait PairSource: Send + Sync {
    /// Pair `index` of `seed`; the same arguments always give the same pair.
    fn pair(&self, seed: u64, index: u64) -> Result<Pair>;

    /// Group `index` of `seed` (see [`Grouping`]); the same arguments always
    /// give the same pairs.
    fn group(&self, seed: u64, index: u64, grouping: Grouping) -> Result<Vec<Pair>>;

    /// Pairs `start..start + count` of `seed`, made in parallel.
    fn batch(&self, seed: u64, start: u64, count: usize) -> Result<Vec<Pair>> {
        (0..count as u64)
            .into_par_iter()
            .map(|i| self.pair(seed, start + i))
            .collect()
    }

    /// Groups `start..start + count` of `seed`, made in parallel, their
    /// pairs in order (group by group).
    fn groups(&self, seed: u64, start: u64, count: usize, grouping: Grouping) -> Result<Vec<Pair>> {
        let groups: Vec<Vec<Pair>> = (0..count as u64)
            .into_par_iter()
            .map(|i| self.group(seed, start + i, grouping))
            .collect::<Result<_>>()?;
        Ok(groups.into_iter().flatten().collect())
    }
}

impl PairSource for PairGenerator {
    fn pair(&self, seed: u64, index: u64) -> Result<Pair> {
        PairGenerator::pair(self, seed, index)
    }
    fn group(&self, seed: u64, index: u64, grouping: Grouping) -> Result<Vec<Pair>> {
        PairGenerator::group(self, seed, index, grouping)
    }
}

/// Pairs drawn from several DEMs: pair `i` comes from generator `i mod n`,
/// so every DEM contributes equally to every batch.
pub struct PairMix {
    generators: Vec<PairGenerator>,
}

impl PairMix {
    /// A mix of at least one generator.
    pub fn new(generators: Vec<PairGenerator>) -> Result<Self> {
        if generators.is_empty() {
            return Err(Error::invalid("a pair mix needs at least one DEM"));
        }
        Ok(Self { generators })
    }

    /// The generators, in order.
    pub fn generators(&self) -> &[PairGenerator] {
        &self.generators
    }
}

impl PairSource for PairMix {
    fn pair(&self, seed: u64, index: u64) -> Result<Pair> {
        let n = self.generators.len() as u64;
        self.generators[(index % n) as usize].pair(seed, index / n)
    }
    fn group(&self, seed: u64, index: u64, grouping: Grouping) -> Result<Vec<Pair>> {
        let n = self.generators.len() as u64;
        self.generators[(index % n) as usize].group(seed, index / n, grouping)
    }
}

/// Why a sampling attempt was rejected, counted for the error message.
#[derive(Debug, Default, Clone, Copy)]
struct Rejections {
    local_nan: usize,
    global_nan: usize,
    slope: usize,
}

/// Makes training pairs from one DEM.
pub struct PairGenerator {
    config: SimConfig,
    local_dem: Raster,
    global_dem: Raster,
    plan: OcclusionPlan,
    noise: NoiseTexture,
    /// Centres are drawn from this world box (min_x, min_y, max_x, max_y).
    bounds: (f64, f64, f64, f64),
}

impl std::fmt::Debug for PairGenerator {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("PairGenerator")
            .field("config", &self.config)
            .field("bounds", &self.bounds)
            .finish_non_exhaustive()
    }
}

impl PairGenerator {
    /// Prepares a generator: checks the config and that the DEM can hold a
    /// patch, resamples it to the patch resolutions.
    pub fn new(dem: &Raster, config: SimConfig) -> Result<Self> {
        config.validate()?;
        if dem.stats().valid == 0 {
            return Err(Error::invalid("the DEM has no valid cell"));
        }
        let (l, g) = (config.local_size(), config.global_size());
        let need_m = (l.cells as f64 * l.resolution_m).max(g.cells as f64 * g.resolution_m);
        let (x0, y0, x1, y1) = dem.extent();
        if x1 - x0 < need_m || y1 - y0 < need_m {
            return Err(Error::invalid(format!(
                "the DEM is {:.1} x {:.1} m, smaller than one {need_m:.1} m patch",
                x1 - x0,
                y1 - y0
            )));
        }
        let at = |res: f64| -> Result<Raster> { Ok(at_resolution(dem, res)?.into_owned()) };
        // The CRS is not needed for patches; dropping it spares a clone per window.
        let local_dem = at(l.resolution_m)?.with_crs(None);
        let global_dem = if (g.resolution_m - l.resolution_m).abs() < 1e-12 {
            local_dem.clone()
        } else {
            at(g.resolution_m)?.with_crs(None)
        };
        let half = 0.5 * l.cells as f64 * l.resolution_m;
        let bounds = (x0 + half, y0 + half, x1 - half, y1 - half);
        let plan = OcclusionPlan::centered(l.cells, l.cells)?;
        let noise = NoiseTexture::new(config.noise_feature_m, l.resolution_m, 0x6d61_7273);
        Ok(Self {
            config,
            local_dem,
            global_dem,
            plan,
            noise,
            bounds,
        })
    }

    /// The configuration in use.
    pub fn config(&self) -> &SimConfig {
        &self.config
    }

    /// The DEM at the local resolution (for pictures and overlays).
    pub fn local_dem(&self) -> &Raster {
        &self.local_dem
    }

    /// Pair `index` of `seed`; the same arguments always give the same pair.
    pub fn pair(&self, seed: u64, index: u64) -> Result<Pair> {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        rng.set_stream(index);
        let mut rej = Rejections::default();
        for _ in 0..self.config.max_tries {
            let x = rng.random_range(self.bounds.0..=self.bounds.2);
            let y = rng.random_range(self.bounds.1..=self.bounds.3);
            if let Some(p) = self.shifted_pair(&mut rng, x, y, &mut rej)? {
                return Ok(p);
            }
        }
        Err(self.no_pair(self.config.max_tries, &rej))
    }

    /// Group `index` of `seed`: `grouping.size` pairs whose local map
    /// centres are drawn uniformly within `grouping.radius_m` of one anchor
    /// (and inside the DEM), each with its own shift. An anchor where a
    /// member finds no valid pair in `max_tries` is replaced by another;
    /// after `max_tries * size` tries in all (what `size` calls of
    /// [`Self::pair`] may spend) the group is refused.
    pub fn group(&self, seed: u64, index: u64, grouping: Grouping) -> Result<Vec<Pair>> {
        if grouping.size == 0 || !(grouping.radius_m.is_finite() && grouping.radius_m >= 0.0) {
            return Err(Error::invalid(
                "a pair group needs at least one pair and a radius of 0 m or more",
            ));
        }
        // Another key than `pair`'s, so group k is not pair k's draws.
        let mut rng = ChaCha8Rng::seed_from_u64(seed ^ 0x6772_6f75_7073_0000);
        rng.set_stream(index);
        let mut rej = Rejections::default();
        let (x0, y0, x1, y1) = self.bounds;
        let mut tries_left = self.config.max_tries.saturating_mul(grouping.size);
        'anchor: for _ in 0..self.config.max_tries {
            let ax = rng.random_range(x0..=x1);
            let ay = rng.random_range(y0..=y1);
            let mut group = Vec::with_capacity(grouping.size);
            while group.len() < grouping.size {
                let mut found = None;
                for _ in 0..self.config.max_tries {
                    if tries_left == 0 {
                        break 'anchor;
                    }
                    tries_left -= 1;
                    let r = grouping.radius_m * rng.random_range(0.0f64..=1.0).sqrt();
                    let a = rng.random_range(0.0..std::f64::consts::TAU);
                    let x = (ax + r * a.cos()).clamp(x0, x1);
                    let y = (ay + r * a.sin()).clamp(y0, y1);
                    found = self.shifted_pair(&mut rng, x, y, &mut rej)?;
                    if found.is_some() {
                        break;
                    }
                }
                match found {
                    Some(p) => group.push(p),
                    None => continue 'anchor,
                }
            }
            return Ok(group);
        }
        Err(self.no_pair(
            self.config.max_tries.saturating_mul(grouping.size) - tries_left,
            &rej,
        ))
    }

    /// A pair whose local map is centred at (`x`, `y`), with a shift drawn
    /// from the config; `None` when the patches there are refused.
    fn shifted_pair(
        &self,
        rng: &mut ChaCha8Rng,
        x: f64,
        y: f64,
        rej: &mut Rejections,
    ) -> Result<Option<Pair>> {
        let (mut dx, mut dy) = self.draw_shift(rng);
        if self.config.shift_mode == ShiftMode::Uniform {
            (dx, dy) = self.aligned(x, y, dx, dy);
        }
        self.try_pair(rng, x, y, dx, dy, rej)
    }

    /// The error when sampling gave up, with the reasons counted.
    fn no_pair(&self, tries: usize, rej: &Rejections) -> Error {
        Error::invalid(format!(
            "no valid pair in {tries} tries: {} local patches over max_nan {}, {} global patches over max_nan, \
             {} outside the slope filter; the DEM may hold too little valid data for {} m patches",
            rej.local_nan, self.config.max_nan, rej.global_nan, rej.slope, self.config.map_length_m
        ))
    }

    /// One simulated local map at a random place and one global patch per
    /// entry of `shifts_m`, each that far from the local map's centre in a
    /// direction drawn at random (0 gives the aligned patch): pairs that
    /// share their `local`, for testing whether a network ranks a shifted
    /// patch farther than a nearer one. Reproducible like [`Self::pair`].
    pub fn shift_set(&self, seed: u64, index: u64, shifts_m: &[f64]) -> Result<Vec<Pair>> {
        let mut rng = ChaCha8Rng::seed_from_u64(seed ^ 0x7368_6966_7473_0000);
        rng.set_stream(index);
        let mut rej = Rejections::default();
        'place: for _ in 0..self.config.max_tries {
            let x = rng.random_range(self.bounds.0..=self.bounds.2);
            let y = rng.random_range(self.bounds.1..=self.bounds.3);
            let mut set: Vec<Pair> = Vec::with_capacity(shifts_m.len());
            for &s in shifts_m {
                let a = rng.random_range(0.0..std::f64::consts::TAU);
                let (dx, dy) = (s * a.cos(), s * a.sin());
                match self.try_pair(&mut rng, x, y, dx, dy, &mut rej)? {
                    Some(mut p) => {
                        if let Some(first) = set.first() {
                            p.local.clone_from(&first.local);
                        }
                        set.push(p);
                    }
                    None => continue 'place,
                }
            }
            return Ok(set);
        }
        Err(self.no_pair(self.config.max_tries, &rej))
    }

    /// Pairs `start..start + count` of `seed`, made in parallel.
    pub fn batch(&self, seed: u64, start: u64, count: usize) -> Result<Vec<Pair>> {
        (0..count as u64)
            .into_par_iter()
            .map(|i| self.pair(seed, start + i))
            .collect()
    }

    /// A local map as the rover would see it at world (`x`, `y`): the patch
    /// there, inpainted, distorted, occluded, mean removed. `None` when the
    /// patch holds too much no-data.
    pub fn local_map_at(&self, rng: &mut ChaCha8Rng, x: f64, y: f64) -> Result<Option<Vec<f32>>> {
        let l = self.config.local_size();
        let patch = window_at_world(&self.local_dem, x, y, l.cells, l.cells)?;
        if patch.nan_fraction() > self.config.max_nan {
            return Ok(None);
        }
        let patch = if patch.nan_fraction() > 0.0 {
            inpaint(&patch)?
        } else {
            patch
        };
        Ok(Some(self.distort(rng, patch.data())?))
    }

    /// The shift moved so that the global patch's cells are whole DEM cells.
    fn aligned(&self, x: f64, y: f64, dx: f64, dy: f64) -> (f64, f64) {
        let g = self.config.global_size();
        let half = g.cells as f64 / 2.0;
        let (c, r) = self.global_dem.world_to_pixel(x + dx, y + dy);
        let (c, r) = ((c - half).round() + half, (r - half).round() + half);
        let (gx, gy) = self.global_dem.pixel_to_world(c, r);
        (gx - x, gy - y)
    }

    fn draw_shift(&self, rng: &mut ChaCha8Rng) -> (f64, f64) {
        let s = self.config.shift_std_m;
        match self.config.shift_mode {
            ShiftMode::Normal => {
                let n = Normal::new(0.0, s.max(1e-300)).expect("positive std");
                if s == 0.0 {
                    (0.0, 0.0)
                } else {
                    (n.sample(rng), n.sample(rng))
                }
            }
            ShiftMode::Uniform => {
                if s == 0.0 {
                    (0.0, 0.0)
                } else {
                    (rng.random_range(-s..=s), rng.random_range(-s..=s))
                }
            }
            ShiftMode::Boolean => {
                if rng.random_bool(0.5) {
                    (0.0, 0.0)
                } else {
                    let a = rng.random_range(0.0..std::f64::consts::TAU);
                    (s * a.cos(), s * a.sin())
                }
            }
        }
    }

    #[allow(clippy::too_many_arguments)]
    fn try_pair(
        &self,
        rng: &mut ChaCha8Rng,
        x: f64,
        y: f64,
        dx: f64,
        dy: f64,
        rej: &mut Rejections,
    ) -> Result<Option<Pair>> {
        let (l, g) = (self.config.local_size(), self.config.global_size());
        let local = window_at_world(&self.local_dem, x, y, l.cells, l.cells)?;
        if local.nan_fraction() > self.config.max_nan {
            rej.local_nan += 1;
            return Ok(None);
        }
        let local = if local.nan_fraction() > 0.0 {
            inpaint(&local)?
        } else {
            local
        };
        if self.config.slope_filter {
            let s = slope(&local)?;
            let steep = s
                .data()
                .iter()
                .filter(|&&v| f64::from(v) > self.config.min_slope)
                .count();
            let frac = steep as f64 / s.data().len() as f64;
            if frac < self.config.min_slope_fraction || frac > self.config.max_slope_fraction {
                rej.slope += 1;
                return Ok(None);
            }
        }
        let global = window_at_world(&self.global_dem, x + dx, y + dy, g.cells, g.cells)?;
        if global.nan_fraction() > self.config.max_nan {
            rej.global_nan += 1;
            return Ok(None);
        }
        let global = global_input(&global)?;
        let local_map = self.distort(rng, local.data())?;
        Ok(Some(Pair {
            local: local_map,
            global,
            x,
            y,
            dx,
            dy,
            distance_m: dx.hypot(dy),
        }))
    }

    /// Occlusion from the true patch, noise and warp on a copy, the unseen
    /// cells then removed, mean subtracted.
    fn distort(&self, rng: &mut ChaCha8Rng, truth: &[f32]) -> Result<Vec<f32>> {
        let l = self.config.local_size();
        let n = l.cells;
        let mut seen = truth.to_vec();
        if self.config.occlusion {
            let zs = self
                .plan
                .sensor_elevation(truth, self.config.mast_height_m)?;
            self.plan.apply(
                &mut seen,
                l.resolution_m,
                zs,
                self.config.max_range_m,
                &mut Vec::new(),
            );
        } else if let Some(r) = self.config.max_range_m {
            // Range limit without occlusion: a plan with the mast high above everything.
            self.plan.apply(
                &mut seen,
                l.resolution_m,
                f32::INFINITY,
                Some(r),
                &mut Vec::new(),
            );
        }
        let mut noisy = truth.to_vec();
        let offset = (rng.random_range(0..1 << 20), rng.random_range(0..1 << 20));
        self.noise
            .add_to(&mut noisy, n, n, self.config.noise_m, offset);
        let mut out = match random_perspective(rng, n, n, self.config.perspective_scale) {
            Some(h) => {
                let mut w = vec![0.0; n * n];
                warp(&noisy, &mut w, n, n, &h);
                w
            }
            None => noisy,
        };
        for (o, s) in out.iter_mut().zip(&seen) {
            if s.is_nan() {
                *o = f32::NAN;
            }
        }
        remove_mean(&mut out);
        Ok(out)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_verb_refuses_the_sim_fields_it_does_not_use() {
        let used = ["map_length_m", "resolution_m"];
        let ok = SimConfig::from_toml_using("[sim]\nresolution_m = 0.5\n", &used, "evaluate");
        assert_eq!(ok.unwrap().resolution_m, 0.5);
        let err = SimConfig::from_toml_using("noise_m = 1.0\n", &used, "evaluate").unwrap_err();
        assert!(
            err.to_string().contains(
                "sim.noise_m is not used by evaluate (it uses map_length_m, resolution_m)"
            ),
            "{err}"
        );
        let err = SimConfig::from_toml_using("[sim]\n[model]\nalpha = 1.0\n", &used, "evaluate")
            .unwrap_err();
        assert!(
            err.to_string().contains("model is not used by evaluate"),
            "{err}"
        );
        // Misspelt fields are still refused as unknown.
        assert!(SimConfig::from_toml_using("resolution = 2\n", &used, "x").is_err());
    }
    use crate::sim::terrain::{TerrainConfig, synthesize};

    fn dem() -> Raster {
        synthesize(&TerrainConfig {
            width: 200,
            height: 160,
            seed: 2,
            ..Default::default()
        })
        .unwrap()
    }

    /// Bit-for-bit equality, NaN included.
    fn same(a: &Pair, b: &Pair) -> bool {
        let bits = |v: &[f32]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
        bits(&a.local) == bits(&b.local)
            && bits(&a.global) == bits(&b.global)
            && (a.x, a.y, a.dx, a.dy) == (b.x, b.y, b.dx, b.dy)
    }

    #[test]
    fn pairs_are_reproducible_and_labelled() {
        let g = PairGenerator::new(&dem(), SimConfig::default()).unwrap();
        let a = g.pair(9, 3).unwrap();
        let b = g.pair(9, 3).unwrap();
        assert!(same(&a, &b));
        let c = g.pair(9, 4).unwrap();
        assert_ne!(a.x, c.x);
        assert_eq!(a.local.len(), 6400);
        assert_eq!(a.global.len(), 6400);
        assert!((a.distance_m - a.dx.hypot(a.dy)).abs() < 1e-12);
        // Some cells occluded, the rest finite; the global patch is complete.
        assert!(a.local.iter().any(|v| v.is_nan()));
        assert!(a.global.iter().all(|v| v.is_finite()));
        let batch = g.batch(9, 2, 3).unwrap();
        assert!(same(&batch[1], &a));
    }

    #[test]
    fn groups_lie_around_one_anchor_and_know_every_cross_distance() {
        let g = PairGenerator::new(&dem(), SimConfig::default()).unwrap();
        let grouping = Grouping {
            size: 4,
            radius_m: 6.0,
        };
        let a = g.group(9, 3, grouping).unwrap();
        let b = g.group(9, 3, grouping).unwrap();
        assert_eq!(a.len(), 4);
        assert!(a.iter().zip(&b).all(|(p, q)| same(p, q)));
        assert!(!same(&a[0], &g.group(9, 4, grouping).unwrap()[0]));
        // Every local centre within twice the radius of every other.
        for p in &a {
            for q in &a {
                assert!((p.x - q.x).hypot(p.y - q.y) <= 12.0 + 1e-9);
            }
        }
        let d = group_distances(&a, 4);
        assert_eq!(d.len(), 16);
        for (i, p) in a.iter().enumerate() {
            assert!((d[i * 5] as f64 - p.distance_m).abs() < 1e-4);
        }
        // Local 1 against global 2: from local 1's centre to global 2's.
        let want = (a[2].x + a[2].dx - a[1].x).hypot(a[2].y + a[2].dy - a[1].y);
        assert!((d[4 + 2] as f64 - want).abs() < 1e-4);
        assert!(
            g.group(
                9,
                0,
                Grouping {
                    size: 0,
                    radius_m: 1.0
                }
            )
            .is_err()
        );
    }

    #[test]
    fn a_shift_set_shares_its_local_map_and_keeps_each_distance() {
        let g = PairGenerator::new(&dem(), SimConfig::default()).unwrap();
        let set = g.shift_set(4, 7, &[0.0, 30.0, 12.5]).unwrap();
        assert_eq!(set.len(), 3);
        let bits = |v: &[f32]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
        assert!(set.iter().all(|p| bits(&p.local) == bits(&set[0].local)));
        for (p, want) in set.iter().zip([0.0, 30.0, 12.5]) {
            assert!((p.distance_m - want).abs() < 1e-9);
            assert_eq!((p.x, p.y), (set[0].x, set[0].y));
        }
        assert_ne!(bits(&set[0].global), bits(&set[1].global));
        let again = g.shift_set(4, 7, &[0.0, 30.0, 12.5]).unwrap();
        assert!(set.iter().zip(&again).all(|(p, q)| same(p, q)));
    }

    #[test]
    fn toml_config_top_level_or_sim_table() {
        let a = SimConfig::from_toml("shift_std_m = 10.0\nshift_mode = \"boolean\"").unwrap();
        assert_eq!((a.shift_std_m, a.shift_mode), (10.0, ShiftMode::Boolean));
        let b = SimConfig::from_toml("[sim]\nnoise_m = 0.5\n[train]\nepochs = 3").unwrap();
        assert_eq!(b.noise_m, 0.5);
        let e = SimConfig::from_toml("noise_mm = 1")
            .unwrap_err()
            .to_string();
        assert!(e.contains("noise_mm"), "{e}");
        assert!(SimConfig::from_toml("max_nan = 2.0").is_err());
    }

    #[test]
    fn boolean_mode_shifts_by_zero_or_exactly_the_std() {
        let cfg = SimConfig {
            shift_mode: ShiftMode::Boolean,
            ..SimConfig::default()
        };
        let g = PairGenerator::new(&dem(), cfg).unwrap();
        let d: Vec<f64> = (0..40).map(|i| g.pair(1, i).unwrap().distance_m).collect();
        assert!(d.iter().all(|&v| v == 0.0 || (v - 15.0).abs() < 1e-9));
        let zeros = d.iter().filter(|&&v| v == 0.0).count();
        assert!((8..=32).contains(&zeros), "{zeros} of 40 unshifted");
    }

    #[test]
    fn different_local_and_global_sizes() {
        let cfg = SimConfig {
            global_map_length_m: Some(60.0),
            global_resolution_m: Some(2.0),
            ..SimConfig::default()
        };
        let g = PairGenerator::new(&dem(), cfg).unwrap();
        let p = g.pair(0, 0).unwrap();
        assert_eq!((p.local.len(), p.global.len()), (6400, 900));
    }

    #[test]
    fn impossible_dems_give_errors_not_loops() {
        let t = crate::GeoTransform::with_resolution(1.0).unwrap();
        let small = Raster::filled(50, 50, 0.0, t).unwrap();
        assert!(
            PairGenerator::new(&small, SimConfig::default())
                .unwrap_err()
                .to_string()
                .contains("smaller")
        );
        let nan = Raster::filled(200, 200, f32::NAN, t).unwrap();
        assert!(PairGenerator::new(&nan, SimConfig::default()).is_err());
        // Mostly NaN: valid cells exist but no 80 m patch is 95 % valid.
        let mut sparse = Raster::filled(200, 200, f32::NAN, t).unwrap();
        for i in (0..200).step_by(7) {
            sparse.set(i, i, 1.0);
        }
        let g = PairGenerator::new(
            &sparse,
            SimConfig {
                max_tries: 20,
                ..SimConfig::default()
            },
        )
        .unwrap();
        let e = g.pair(0, 0).unwrap_err().to_string();
        assert!(e.contains("no valid pair in 20 tries"), "{e}");
        // A group spends what its pairs would, not max_tries per anchor and
        // member (20^2 x 3 tries here).
        let grouping = Grouping {
            size: 3,
            radius_m: 5.0,
        };
        let e = g.group(0, 0, grouping).unwrap_err().to_string();
        assert!(e.contains("no valid pair in 60 tries"), "{e}");
    }
}
