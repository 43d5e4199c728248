//! Mars-like terrain synthesis: fractal relief, craters and rocks.
//!
//! For unlimited training data, tests and the demo. Three layers, all seeded
//! and deterministic for a given [`TerrainConfig`]:
//!
//! - **fractal relief**: fractional Brownian motion made by spectral
//!   synthesis (white noise shaped by `|k|^-(H + 1)` in the Fourier domain,
//!   `rustfft` for the inverse transform), scaled to `relief_std_m`;
//! - **craters**: diameters drawn from a power-law cumulative size-frequency
//!   distribution `N(>D) ~ D^-slope`, each a parabolic bowl of depth
//!   `depth_ratio * D` inside a raised rim of `rim_ratio * D`, with ejecta
//!   falling off as `r^-3` out to three radii; a random degradation factor
//!   makes older craters shallower and softer;
//! - **rocks**: power-law sized boulders, each a smooth dome;
//! - optionally, **ridges or valleys**: a ridged multifractal (`noise`'s
//!   `RidgedMulti` over Perlin noise), the sharp crests and branching
//!   drainage of eroded Earth terrain that fractal relief and craters lack;
//! - optionally, **sand patches**: where a low-frequency noise field
//!   (Perlin fBm at `sand_patch_m`) falls below the quantile
//!   `sand_fraction`, the relief is blended towards a blurred copy of
//!   itself (three box passes, about `sand_blur_m` of standard deviation),
//!   as wind-blown sand fills the small relief of a plain. Real orbital
//!   DEMs are patchy like this (smooth ripples and sand sheets beside rough
//!   bedrock), where the other layers are the same statistics everywhere;
//! - optionally, a **vertical step**: elevations rounded to a multiple, as
//!   DEMs stored in whole feet or metres are.
//!
//! Sizes are in metres, so the same config gives the same landscape sampled
//! at any resolution.

use crate::error::{Error, Result};
use crate::raster::{GeoTransform, Raster};
use rand::{RngExt, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, StandardNormal};
use rayon::prelude::*;
use rustfft::FftPlanner;
use rustfft::num_complex::Complex;
use serde::{Deserialize, Serialize};

/// Parameters of [`synthesize`]; the defaults look like a HiRISE DTM of a
/// cratered Martian plain at 1 m/px.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct TerrainConfig {
    /// Columns.
    pub width: usize,
    /// Rows.
    pub height: usize,
    /// Cell size in metres.
    pub resolution_m: f64,
    /// Random seed: the same seed gives the same terrain.
    pub seed: u64,
    /// Hurst exponent of the fractal relief (0 rough .. 1 smooth).
    pub hurst: f64,
    /// Standard deviation of the fractal relief, metres.
    pub relief_std_m: f64,
    /// Longest wavelength of the relief, metres (longer ones are flattened).
    pub relief_max_wavelength_m: f64,
    /// Craters per square kilometre larger than `crater_min_diameter_m`.
    pub crater_density_per_km2: f64,
    /// Smallest crater diameter, metres.
    pub crater_min_diameter_m: f64,
    /// Largest crater diameter, metres.
    pub crater_max_diameter_m: f64,
    /// Exponent of the cumulative size-frequency distribution.
    pub crater_sfd_slope: f64,
    /// Depth of a fresh crater over its diameter.
    pub crater_depth_ratio: f64,
    /// Rim height of a fresh crater over its diameter.
    pub crater_rim_ratio: f64,
    /// Rocks per square metre.
    pub rock_density_per_m2: f64,
    /// Smallest rock diameter, metres.
    pub rock_min_diameter_m: f64,
    /// Largest rock diameter, metres.
    pub rock_max_diameter_m: f64,
    /// Height of the ridged layer, metres: positive raises ridges,
    /// negative cuts valleys, 0 leaves it out.
    pub ridge_m: f64,
    /// Longest wavelength of the ridged layer, metres.
    pub ridge_wavelength_m: f64,
    /// Vertical step of the stored elevations, metres (0.3048 for a DEM in
    /// whole feet); 0 keeps them continuous.
    pub quantum_m: f64,
    /// Regional slope added over the whole tile, rise per metre east
    /// (m/m). The relief alone is nearly level at a local map's scale
    /// (longer wavelengths are flattened), while real terrain leans: this
    /// makes the leaning tiles that test a matcher for it.
    pub lean_east: f64,
    /// The same, rise per metre north (m/m).
    pub lean_north: f64,
    /// Fraction of the tile under sand patches (0 leaves them out, 1 covers it).
    pub sand_fraction: f64,
    /// Size of the sand patches: the wavelength of the field that places them, metres.
    pub sand_patch_m: f64,
    /// How far sand smooths the relief under it: the blur's standard deviation, metres.
    pub sand_blur_m: f64,
}

impl Default for TerrainConfig {
    fn default() -> Self {
        Self {
            width: 512,
            height: 512,
            resolution_m: 1.0,
            seed: 0,
            hurst: 0.8,
            relief_std_m: 4.0,
            relief_max_wavelength_m: 600.0,
            crater_density_per_km2: 400.0,
            crater_min_diameter_m: 4.0,
            crater_max_diameter_m: 150.0,
            crater_sfd_slope: 2.0,
            crater_depth_ratio: 0.18,
            crater_rim_ratio: 0.035,
            rock_density_per_m2: 0.004,
            rock_min_diameter_m: 0.6,
            rock_max_diameter_m: 3.0,
            ridge_m: 0.0,
            ridge_wavelength_m: 300.0,
            quantum_m: 0.0,
            lean_east: 0.0,
            lean_north: 0.0,
            sand_fraction: 0.0,
            sand_patch_m: 120.0,
            sand_blur_m: 3.0,
        }
    }
}

impl TerrainConfig {
    /// A terrain of `width x height` cells at `resolution_m` whose
    /// statistics are drawn from `seed`: roughness (Hurst 0.5..0.95),
    /// relief (0.5..15 m, log-uniform), longest wavelength (100..1,000 m),
    /// crater density (20..1,500 per km², log-uniform), crater depth
    /// (0.1..0.22 of the diameter) and rocks (none to 0.01 per m²). Training
    /// on many of these instead of one style keeps a learned matcher from
    /// fitting one kind of terrain; the same seed also gives the same
    /// terrain.
    pub fn varied(width: usize, height: usize, resolution_m: f64, seed: u64) -> Self {
        let mut rng = ChaCha8Rng::seed_from_u64(seed ^ 0x7661_7269_6564);
        let log_uniform =
            |rng: &mut ChaCha8Rng, lo: f64, hi: f64| (rng.random_range(lo.ln()..hi.ln())).exp();
        Self {
            width,
            height,
            resolution_m,
            seed,
            hurst: rng.random_range(0.5..0.95),
            relief_std_m: log_uniform(&mut rng, 0.5, 15.0),
            relief_max_wavelength_m: rng.random_range(100.0..1000.0),
            crater_density_per_km2: log_uniform(&mut rng, 20.0, 1500.0),
            crater_depth_ratio: rng.random_range(0.1..0.22),
            rock_density_per_m2: if rng.random_bool(0.3) {
                0.0
            } else {
                rng.random_range(0.0..0.01)
            },
            ..Self::default()
        }
    }

    /// [`Self::varied`] widened towards eroded Earth terrain: most seeds
    /// add a ridged layer (ridges or valleys, 1..40 m high, log-uniform,
    /// wavelength 80..800 m) and some store the elevations in steps of
    /// 0.1 m, one foot or 1 m. `varied` stays as it was, so the tiles that
    /// trained the shipped models are unchanged.
    pub fn mixed(width: usize, height: usize, resolution_m: f64, seed: u64) -> Self {
        let mut rng = ChaCha8Rng::seed_from_u64(seed ^ 0x6d69_7865_6421);
        let ridge_m = if rng.random_bool(0.75) {
            let crest_m = (rng.random_range(1.0f64.ln()..40.0f64.ln())).exp();
            if rng.random_bool(0.5) {
                crest_m
            } else {
                -crest_m
            }
        } else {
            0.0
        };
        let ridge_wavelength_m = rng.random_range(80.0..800.0);
        let quantum_m = if rng.random_bool(0.4) {
            [0.1, 0.3048, 1.0][rng.random_range(0..3)]
        } else {
            0.0
        };
        Self {
            ridge_m,
            ridge_wavelength_m,
            quantum_m,
            ..Self::varied(width, height, resolution_m, seed)
        }
    }

    /// [`Self::mixed`] with sand patches: 20..60 % of the tile, patches of
    /// 40..300 m (log-uniform), smoothed by 2..6 m. A matcher trained on
    /// tiles of one texture everywhere can score a place by how alike the
    /// textures are on average; on these, the place next door differs.
    pub fn patchy(width: usize, height: usize, resolution_m: f64, seed: u64) -> Self {
        let mut rng = ChaCha8Rng::seed_from_u64(seed ^ 0x7061_7463_6879);
        Self {
            sand_fraction: rng.random_range(0.2..0.6),
            sand_patch_m: (rng.random_range(40.0f64.ln()..300.0f64.ln())).exp(),
            sand_blur_m: rng.random_range(2.0..6.0),
            ..Self::mixed(width, height, resolution_m, seed)
        }
    }

    fn validate(&self) -> Result<()> {
        let bad = |what: &str| Err(Error::invalid(format!("terrain config: {what}")));
        if !(0.0..=1.0).contains(&self.sand_fraction) {
            return bad("sand_fraction must be within 0..1");
        }
        if !(self.sand_patch_m > 0.0
            && self.sand_patch_m.is_finite()
            && self.sand_blur_m >= 0.0
            && self.sand_blur_m.is_finite())
        {
            return bad("sand_patch_m must be positive and sand_blur_m not negative");
        }
        if self.width < 2 || self.height < 2 {
            return bad("width and height must be at least 2");
        }
        if !(self.resolution_m > 0.0 && self.resolution_m.is_finite()) {
            return bad("resolution_m must be positive");
        }
        let cells = self.width as f64 * self.height as f64;
        // The height field, the fractal's spectrum and scratch: about 16 bytes a cell.
        crate::raster::check_working_memory(cells * 16.0, || {
            format!("a {} x {} terrain", self.width, self.height)
        })?;
        // Craters and rocks are drawn per square metre, so a huge cell size
        // asks for astronomically many of them.
        let area_m2 = cells * self.resolution_m * self.resolution_m;
        let features = self.crater_density_per_km2.max(0.0) * area_m2 / 1e6
            + self.rock_density_per_m2.max(0.0) * area_m2;
        if features.is_nan() || features > MAX_FEATURES {
            return Err(Error::invalid(format!(
                "terrain config: {:.1} km2 at these densities holds about {features:.2e} craters \
                 and rocks, over the limit of {MAX_FEATURES:.0e}; use a smaller resolution_m or size",
                area_m2 / 1e6
            )));
        }
        if !(0.0..=1.5).contains(&self.hurst) {
            return bad("hurst must be within 0..1.5");
        }
        if !(self.crater_min_diameter_m > 0.0
            && self.crater_max_diameter_m >= self.crater_min_diameter_m)
        {
            return bad("need 0 < crater_min_diameter_m <= crater_max_diameter_m");
        }
        if !(self.rock_min_diameter_m > 0.0 && self.rock_max_diameter_m >= self.rock_min_diameter_m)
        {
            return bad("need 0 < rock_min_diameter_m <= rock_max_diameter_m");
        }
        if self.crater_density_per_km2 < 0.0
            || self.rock_density_per_m2 < 0.0
            || self.relief_std_m < 0.0
        {
            return bad("densities and relief must not be negative");
        }
        if self.crater_sfd_slope <= 0.0 {
            return bad("crater_sfd_slope must be positive");
        }
        if !(self.ridge_m.is_finite() && self.ridge_wavelength_m > 0.0) {
            return bad("ridge_m must be finite and ridge_wavelength_m positive");
        }
        if !(self.quantum_m >= 0.0 && self.quantum_m.is_finite()) {
            return bad("quantum_m must not be negative");
        }
        if !(self.lean_east.abs() <= 2.0 && self.lean_north.abs() <= 2.0) {
            return bad("lean_east and lean_north must be slopes within -2..2 (m/m)");
        }
        Ok(())
    }
}

/// A named family of terrain: the one home of the names training configs
/// (`synth:SEED`, `synthvar:SEED`, `synthmix:SEED`, `synthpatch:SEED`), `marsloc sim terrain
/// --style` and Python's `synthesize` use for a [`TerrainConfig`], so a
/// training tile can be made again anywhere from its name.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum TerrainStyle {
    /// [`TerrainConfig::default`]: a cratered Martian plain.
    Default,
    /// [`TerrainConfig::varied`]: roughness, relief, craters and rocks drawn from the seed.
    Varied,
    /// [`TerrainConfig::mixed`]: varied, with ridges or valleys and vertical steps.
    Mixed,
    /// [`TerrainConfig::patchy`]: mixed, with sand patches.
    Patchy,
}

impl TerrainStyle {
    /// Every style, in the order of their names' documentation.
    pub const ALL: [TerrainStyle; 4] = [Self::Default, Self::Varied, Self::Mixed, Self::Patchy];

    /// The style's name (`default`, `varied`, `mixed`, `patchy`).
    pub fn name(self) -> &'static str {
        match self {
            Self::Default => "default",
            Self::Varied => "varied",
            Self::Mixed => "mixed",
            Self::Patchy => "patchy",
        }
    }

    /// The prefix of a DEM name that asks for a tile of this style.
    pub fn prefix(self) -> &'static str {
        match self {
            Self::Default => "synth:",
            Self::Varied => "synthvar:",
            Self::Mixed => "synthmix:",
            Self::Patchy => "synthpatch:",
        }
    }

    /// The config of a `width x height` tile at `resolution_m` for `seed`.
    pub fn config(
        self,
        width: usize,
        height: usize,
        resolution_m: f64,
        seed: u64,
    ) -> TerrainConfig {
        match self {
            Self::Default => TerrainConfig {
                width,
                height,
                resolution_m,
                seed,
                ..TerrainConfig::default()
            },
            Self::Varied => TerrainConfig::varied(width, height, resolution_m, seed),
            Self::Mixed => TerrainConfig::mixed(width, height, resolution_m, seed),
            Self::Patchy => TerrainConfig::patchy(width, height, resolution_m, seed),
        }
    }

    /// The style and seed a DEM name asks for (`synthmix:12`); `None` for a
    /// name that is no synthesized tile (a file path), an error for a
    /// style prefix without an integer seed.
    pub fn parse_name(name: &str) -> Option<Result<(Self, u64)>> {
        Self::ALL.into_iter().find_map(|style| {
            let seed = name.strip_prefix(style.prefix())?;
            Some(seed.parse().map(|seed| (style, seed)).map_err(|_| {
                Error::invalid(format!(
                    "\"{name}\": {} needs an integer seed",
                    style.prefix()
                ))
            }))
        })
    }
}

impl std::str::FromStr for TerrainStyle {
    type Err = Error;

    fn from_str(s: &str) -> Result<Self> {
        crate::config::variant_from_str(s)
            .map_err(|e| Error::invalid(format!("terrain style {s:?}: {e}")))
    }
}

/// The most craters and rocks one terrain may expect to hold.
const MAX_FEATURES: f64 = 1e7;

/// A diameter from a truncated Pareto distribution: `N(>D) ~ D^-slope` between `lo` and `hi`.
fn power_law(rng: &mut ChaCha8Rng, lo: f64, hi: f64, slope: f64) -> f64 {
    let u: f64 = rng.random();
    let r = (lo / hi).powf(slope);
    lo * (1.0 - u * (1.0 - r)).powf(-1.0 / slope)
}

fn poisson_count(rng: &mut ChaCha8Rng, mean: f64) -> usize {
    if mean <= 0.0 {
        return 0;
    }
    // Normal approximation for large means, exact for small ones.
    if mean > 50.0 {
        let z: f64 = StandardNormal.sample(rng);
        return (mean + z * mean.sqrt()).round().max(0.0) as usize;
    }
    let l = (-mean).exp();
    let mut k = 0;
    let mut p = 1.0;
    loop {
        p *= rng.random::<f64>();
        if p <= l {
            return k;
        }
        k += 1;
    }
}

/// Fractal relief by spectral synthesis, zero mean, standard deviation `std_m`.
fn fractal_relief(cfg: &TerrainConfig, rng: &mut ChaCha8Rng) -> Vec<f32> {
    let (w, h) = (cfg.width, cfg.height);
    let mut spec = vec![Complex::new(0.0f64, 0.0); w * h];
    let beta = cfg.hurst + 1.0; // amplitude exponent for 2-D fBm
    let k_min = cfg.resolution_m / cfg.relief_max_wavelength_m.max(cfg.resolution_m);
    for r in 0..h {
        let fy = if r <= h / 2 {
            r as f64
        } else {
            r as f64 - h as f64
        } / h as f64;
        for c in 0..w {
            let fx = if c <= w / 2 {
                c as f64
            } else {
                c as f64 - w as f64
            } / w as f64;
            let k = (fx * fx + fy * fy).sqrt().max(k_min);
            let a = if r == 0 && c == 0 { 0.0 } else { k.powf(-beta) };
            let re: f64 = StandardNormal.sample(rng);
            let im: f64 = StandardNormal.sample(rng);
            spec[r * w + c] = Complex::new(re * a, im * a);
        }
    }
    let mut planner = FftPlanner::<f64>::new();
    let row_fft = planner.plan_fft_inverse(w);
    spec.par_chunks_mut(w).for_each(|row| row_fft.process(row));
    let col_fft = planner.plan_fft_inverse(h);
    let mut col = vec![Complex::new(0.0, 0.0); h];
    for c in 0..w {
        for r in 0..h {
            col[r] = spec[r * w + c];
        }
        col_fft.process(&mut col);
        for r in 0..h {
            spec[r * w + c] = col[r];
        }
    }
    let n = (w * h) as f64;
    let mean = spec.iter().map(|v| v.re).sum::<f64>() / n;
    let var = spec.iter().map(|v| (v.re - mean).powi(2)).sum::<f64>() / n;
    let scale = if var > 0.0 {
        cfg.relief_std_m / var.sqrt()
    } else {
        0.0
    };
    spec.iter()
        .map(|v| ((v.re - mean) * scale) as f32)
        .collect()
}

/// One crater: centre (metres from the upper-left corner), radius, depth, rim.
struct Crater {
    x: f64,
    y: f64,
    radius: f64,
    depth: f64,
    rim: f64,
}

impl Crater {
    /// Elevation change at distance `d` from the centre.
    fn profile(&self, d: f64) -> f64 {
        let r = d / self.radius;
        if r <= 1.0 {
            -self.depth + (self.depth + self.rim) * r * r
        } else if r < 3.0 {
            // r^-3 ejecta, blended to zero at three radii.
            let taper = 1.0 - ((r - 1.0) / 2.0).powi(2);
            self.rim * r.powi(-3) * taper.max(0.0)
        } else {
            0.0
        }
    }
}

/// Synthesizes a terrain raster (metres) with its corner at (0, height * res).
pub fn synthesize(cfg: &TerrainConfig) -> Result<Raster> {
    cfg.validate()?;
    let mut rng = ChaCha8Rng::seed_from_u64(cfg.seed);
    let (w, h, res) = (cfg.width, cfg.height, cfg.resolution_m);
    let mut z = fractal_relief(cfg, &mut rng);
    if cfg.ridge_m != 0.0 {
        add_ridges(&mut z, cfg);
    }
    let area_m2 = w as f64 * h as f64 * res * res;

    // Craters, largest footprint 3 radii: margin so edge craters cut in naturally.
    let n_craters = poisson_count(&mut rng, cfg.crater_density_per_km2 * area_m2 / 1e6);
    let mut craters: Vec<Crater> = (0..n_craters)
        .map(|_| {
            let d = power_law(
                &mut rng,
                cfg.crater_min_diameter_m,
                cfg.crater_max_diameter_m,
                cfg.crater_sfd_slope,
            );
            let fresh: f64 = rng.random_range(0.25..1.0);
            Crater {
                x: rng.random_range(-0.1..1.1) * w as f64 * res,
                y: rng.random_range(-0.1..1.1) * h as f64 * res,
                radius: d / 2.0,
                depth: cfg.crater_depth_ratio * d * fresh,
                rim: cfg.crater_rim_ratio * d * fresh,
            }
        })
        .collect();
    // Big craters first, so small fresh ones are stamped on top of them.
    craters.sort_by(|a, b| b.radius.total_cmp(&a.radius));
    for cr in &craters {
        stamp(&mut z, w, h, res, cr.x, cr.y, 3.0 * cr.radius, |d| {
            cr.profile(d)
        });
    }

    // Rocks: smooth domes, height half the diameter.
    let n_rocks = poisson_count(&mut rng, cfg.rock_density_per_m2 * area_m2);
    for _ in 0..n_rocks {
        let d = power_law(
            &mut rng,
            cfg.rock_min_diameter_m,
            cfg.rock_max_diameter_m,
            2.5,
        );
        let (x, y) = (
            rng.random_range(0.0..w as f64 * res),
            rng.random_range(0.0..h as f64 * res),
        );
        let r = d / 2.0;
        let height = 0.5 * d;
        stamp(&mut z, w, h, res, x, y, r.max(res), |dist| {
            let t = (dist / r.max(res)).min(1.0);
            height * (1.0 - t * t).powi(2)
        });
    }
    if cfg.sand_fraction > 0.0 {
        add_sand(&mut z, cfg);
    }
    if cfg.lean_east != 0.0 || cfg.lean_north != 0.0 {
        z.par_chunks_mut(w).enumerate().for_each(|(r, row)| {
            let north = (h - 1 - r) as f64 * res * cfg.lean_north;
            for (c, v) in row.iter_mut().enumerate() {
                *v += (north + c as f64 * res * cfg.lean_east) as f32;
            }
        });
    }
    if cfg.quantum_m > 0.0 {
        let q = cfg.quantum_m as f32;
        z.iter_mut().for_each(|v| *v = (*v / q).round() * q);
    }
    let t = GeoTransform::new(0.0, h as f64 * res, res, res)?;
    Raster::new(w, h, z, t)
}

/// Adds the ridged layer: `RidgedMulti` (six octaves, lacunarity 2) at
/// `ridge_wavelength_m`, zero mean, scaled so its crests stand `ridge_m`
/// above its mean (below it for valleys). Its noise is seeded from
/// `cfg.seed` alone, so it leaves the other layers' draws unchanged.
fn add_ridges(z: &mut [f32], cfg: &TerrainConfig) {
    use noise::{MultiFractal, NoiseFn, Perlin, RidgedMulti};
    let ridged = RidgedMulti::<Perlin>::new((cfg.seed ^ 0x7269_6467) as u32).set_octaves(6);
    let (w, res) = (cfg.width, cfg.resolution_m);
    let f = res / cfg.ridge_wavelength_m;
    let mut layer = vec![0.0f64; z.len()];
    layer.par_chunks_mut(w).enumerate().for_each(|(r, row)| {
        for (c, v) in row.iter_mut().enumerate() {
            *v = ridged.get([(c as f64 + 0.5) * f, (r as f64 + 0.5) * f]);
        }
    });
    let mean = layer.iter().sum::<f64>() / layer.len() as f64;
    let peak = layer.iter().fold(f64::MIN, |m, &v| m.max(v)) - mean;
    if peak <= 0.0 {
        return;
    }
    let scale = cfg.ridge_m / peak;
    for (zi, v) in z.iter_mut().zip(&layer) {
        *zi += ((v - mean) * scale) as f32;
    }
}

/// Lays the sand patches ([`TerrainConfig::sand_fraction`]): cells where
/// the patch field lies below its `sand_fraction` quantile take the blurred
/// relief, with a soft edge (a tenth of the field's spread) between sand
/// and rock. The field is seeded from `cfg.seed` alone, so the other
/// layers' draws are unchanged.
fn add_sand(z: &mut [f32], cfg: &TerrainConfig) {
    use noise::{Fbm, MultiFractal, NoiseFn, Perlin};
    let (w, h, res) = (cfg.width, cfg.height, cfg.resolution_m);
    let fbm = Fbm::<Perlin>::new((cfg.seed ^ 0x7361_6e64) as u32).set_octaves(4);
    let f = res / cfg.sand_patch_m;
    let mut field = vec![0.0f64; z.len()];
    field.par_chunks_mut(w).enumerate().for_each(|(r, row)| {
        for (c, v) in row.iter_mut().enumerate() {
            *v = fbm.get([(c as f64 + 0.5) * f, (r as f64 + 0.5) * f]);
        }
    });
    let mut sorted = field.clone();
    sorted.sort_by(f64::total_cmp);
    let quantile =
        |q: f64| sorted[((q * (sorted.len() - 1) as f64).round() as usize).min(sorted.len() - 1)];
    let cut = quantile(cfg.sand_fraction);
    let band = (0.1 * (quantile(0.95) - quantile(0.05))).max(1e-9);
    let blurred = box_blur(z, w, h, cfg.sand_blur_m / res);
    for ((zi, b), v) in z.iter_mut().zip(&blurred).zip(&field) {
        // 1 deep in sand, 0 on rock, smooth in between.
        let t = ((cut - v) / band + 0.5).clamp(0.0, 1.0);
        let sand = (t * t * (3.0 - 2.0 * t)) as f32;
        *zi += sand * (b - *zi);
    }
}

/// Three passes of a box blur along rows and columns, edges clamped: about
/// a Gaussian of standard deviation `sigma_cells` (none below half a cell).
fn box_blur(z: &[f32], w: usize, h: usize, sigma_cells: f64) -> Vec<f32> {
    // Three boxes of width 2r + 1 have variance 3 ((2r + 1)^2 - 1) / 12.
    let r = ((((4.0 * sigma_cells * sigma_cells + 1.0).sqrt() - 1.0) / 2.0).round() as usize)
        .min(w.max(h));
    let mut out = z.to_vec();
    if r == 0 {
        return out;
    }
    let pass = |line: &mut [f32], scratch: &mut Vec<f32>| {
        let n = line.len();
        scratch.clear();
        scratch.extend_from_slice(line);
        let at = |k: isize| f64::from(scratch[k.clamp(0, n as isize - 1) as usize]);
        let ri = r as isize;
        let mut sum: f64 = (-ri..=ri).map(at).sum();
        let inv = 1.0 / (2 * r + 1) as f64;
        for k in 0..n as isize {
            line[k as usize] = (sum * inv) as f32;
            sum += at(k + ri + 1) - at(k - ri);
        }
    };
    let mut col = vec![0.0f32; h];
    let mut scratch = Vec::new();
    for _ in 0..3 {
        out.par_chunks_mut(w)
            .for_each_init(Vec::new, |s, row| pass(row, s));
        for c in 0..w {
            for r in 0..h {
                col[r] = out[r * w + c];
            }
            pass(&mut col, &mut scratch);
            for r in 0..h {
                out[r * w + c] = col[r];
            }
        }
    }
    out
}

/// Adds `f(distance)` to every cell whose centre lies within `reach` metres of (x, y).
#[allow(clippy::too_many_arguments)]
fn stamp(
    z: &mut [f32],
    w: usize,
    h: usize,
    res: f64,
    x: f64,
    y: f64,
    reach: f64,
    f: impl Fn(f64) -> f64,
) {
    let c0 = ((x - reach) / res - 0.5).floor().max(0.0) as usize;
    let c1 = (((x + reach) / res - 0.5).ceil().max(0.0) as usize).min(w.saturating_sub(1));
    let r0 = ((y - reach) / res - 0.5).floor().max(0.0) as usize;
    let r1 = (((y + reach) / res - 0.5).ceil().max(0.0) as usize).min(h.saturating_sub(1));
    if x + reach < 0.0 || y + reach < 0.0 || c0 > c1 || r0 > r1 {
        return;
    }
    for r in r0..=r1 {
        let cy = (r as f64 + 0.5) * res;
        for c in c0..=c1 {
            let cx = (c as f64 + 0.5) * res;
            let d = ((cx - x).powi(2) + (cy - y).powi(2)).sqrt();
            if d < reach {
                z[r * w + c] += f(d) as f32;
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn small(seed: u64) -> TerrainConfig {
        TerrainConfig {
            width: 128,
            height: 96,
            seed,
            ..TerrainConfig::default()
        }
    }

    #[test]
    fn same_seed_same_terrain_other_seed_other_terrain() {
        let a = synthesize(&small(7)).unwrap();
        let b = synthesize(&small(7)).unwrap();
        let c = synthesize(&small(8)).unwrap();
        assert_eq!(a.data(), b.data());
        assert_ne!(a.data(), c.data());
        assert_eq!((a.width(), a.height()), (128, 96));
        assert!(a.data().iter().all(|v| v.is_finite()));
    }

    #[test]
    fn a_lean_adds_its_plane_to_the_same_relief() {
        let cfg = TerrainConfig {
            lean_east: 0.25,
            lean_north: -0.1,
            resolution_m: 2.0,
            ..small(3)
        };
        let leaned = synthesize(&cfg).unwrap();
        let level = synthesize(&TerrainConfig {
            resolution_m: 2.0,
            ..small(3)
        })
        .unwrap();
        // Rises 0.5 m per 2 m cell east and drops 0.2 m per cell north.
        for (r, c) in [(0, 0), (0, 127), (95, 0), (40, 70)] {
            let d = leaned.get(c, r) - level.get(c, r);
            let want = 0.5 * c as f32 + 0.2 * (r as f32 - 95.0);
            assert!((d - want).abs() < 1e-3, "({r}, {c}): {d} {want}");
        }
        let bad = TerrainConfig {
            lean_north: 3.0,
            ..small(3)
        };
        assert!(bad.validate().is_err());
    }

    #[test]
    fn sand_patches_smooth_the_relief_under_them_and_only_there() {
        let rock = synthesize(&small(3)).unwrap();
        let cfg = TerrainConfig {
            sand_fraction: 0.5,
            sand_patch_m: 40.0,
            ..small(3)
        };
        let sanded = synthesize(&cfg).unwrap();
        let (w, h) = (128, 96);
        // Roughness at a cell: the size of its second differences.
        let rough = |r: &Raster, c: usize, j: usize| {
            let z = |c: usize, j: usize| r.get(c, j);
            (z(c - 1, j) - 2.0 * z(c, j) + z(c + 1, j)).abs()
                + (z(c, j - 1) - 2.0 * z(c, j) + z(c, j + 1)).abs()
        };
        let (mut moved, mut kept, mut before, mut after) = (0, 0, 0.0, 0.0);
        for j in 1..h - 1 {
            for c in 1..w - 1 {
                if (sanded.get(c, j) - rock.get(c, j)).abs() < 1e-6 {
                    kept += 1;
                } else {
                    moved += 1;
                    before += rough(&rock, c, j);
                    after += rough(&sanded, c, j);
                }
            }
        }
        // About half the tile is sand, some of it in the soft edge.
        let frac = moved as f64 / (moved + kept) as f64;
        assert!((0.35..0.75).contains(&frac), "{frac}");
        // Under the sand the small relief is mostly gone.
        assert!(after < 0.5 * before, "{after} {before}");
        // Off by default, and refused out of range.
        let off = synthesize(&TerrainConfig {
            sand_patch_m: 40.0,
            ..small(3)
        })
        .unwrap();
        assert_eq!(off.data(), rock.data());
        let bad = TerrainConfig {
            sand_fraction: 1.5,
            ..small(3)
        };
        assert!(bad.validate().is_err());
        // The patchy style draws sand over mixed terrain.
        let p = TerrainConfig::patchy(64, 64, 1.0, 9);
        assert!(p.sand_fraction >= 0.2 && p.sand_fraction < 0.6);
        assert_eq!(p.ridge_m, TerrainConfig::mixed(64, 64, 1.0, 9).ridge_m);
    }

    #[test]
    fn a_box_blur_keeps_a_plane_and_spreads_a_spike() {
        let (w, h) = (24, 20);
        let plane = vec![3.0f32; w * h];
        assert!(
            box_blur(&plane, w, h, 2.0)
                .iter()
                .all(|v| (v - 3.0).abs() < 1e-5)
        );
        // A spike away from the edges keeps its mass and spreads it.
        let mut spike = vec![0.0f32; w * h];
        spike[10 * w + 12] = 1.0;
        let b = box_blur(&spike, w, h, 2.0);
        let sum: f32 = b.iter().sum();
        assert!((sum - 1.0).abs() < 1e-4, "{sum}");
        assert!(b[10 * w + 12] < 0.2 && b[10 * w + 14] > 0.0);
        assert_eq!(box_blur(&spike, w, h, 0.1), spike);
    }

    #[test]
    fn relief_has_the_requested_spread() {
        let cfg = TerrainConfig {
            crater_density_per_km2: 0.0,
            rock_density_per_m2: 0.0,
            relief_std_m: 3.0,
            ..small(1)
        };
        let s = synthesize(&cfg).unwrap().stats();
        assert!((s.std - 3.0).abs() < 1e-3, "std {}", s.std);
        assert!(s.mean.abs() < 1e-3);
    }

    #[test]
    fn ridges_and_valleys_reach_their_height_and_steps_round() {
        let flat = TerrainConfig {
            crater_density_per_km2: 0.0,
            rock_density_per_m2: 0.0,
            relief_std_m: 0.0,
            ridge_wavelength_m: 60.0,
            ..small(3)
        };
        let ridges = synthesize(&TerrainConfig {
            ridge_m: 5.0,
            ..flat.clone()
        })
        .unwrap();
        let s = ridges.stats();
        assert!(
            (s.max - s.mean - 5.0).abs() < 1e-3,
            "crest {}",
            s.max - s.mean
        );
        assert!(s.mean - s.min > 0.5, "the layer has relief below its mean");
        let valleys = synthesize(&TerrainConfig {
            ridge_m: -5.0,
            ..flat.clone()
        })
        .unwrap();
        let v = valleys.stats();
        assert!(
            (v.mean - v.min - 5.0).abs() < 1e-3,
            "floor {}",
            v.mean - v.min
        );
        let stepped = synthesize(&TerrainConfig {
            quantum_m: 0.3048,
            ..small(3)
        })
        .unwrap();
        let smooth = synthesize(&small(3)).unwrap();
        for (a, b) in stepped.data().iter().zip(smooth.data()) {
            let k = a / 0.3048;
            assert!(
                (k - k.round()).abs() < 1e-3,
                "{a} is not a whole number of feet"
            );
            assert!((a - b).abs() <= 0.1525, "{a} is not {b} rounded");
        }
        // Off by default: the same seed gives the same terrain as before.
        let off = synthesize(&TerrainConfig {
            ridge_wavelength_m: 60.0,
            ..small(3)
        })
        .unwrap();
        assert_eq!(off.data(), smooth.data());
    }

    #[test]
    fn style_names_round_trip_and_bad_seeds_are_named() {
        for style in TerrainStyle::ALL {
            assert_eq!(style.name().parse::<TerrainStyle>().unwrap(), style);
            let name = format!("{}42", style.prefix());
            let (back, seed) = TerrainStyle::parse_name(&name).unwrap().unwrap();
            assert_eq!((back, seed), (style, 42));
            let c = style.config(64, 32, 2.0, 42);
            assert_eq!(
                (c.width, c.height, c.resolution_m, c.seed),
                (64, 32, 2.0, 42)
            );
        }
        assert_eq!(
            TerrainStyle::Mixed.config(8, 8, 1.0, 3),
            TerrainConfig::mixed(8, 8, 1.0, 3)
        );
        assert!(TerrainStyle::parse_name("dems/synth:1.tif").is_none());
        let e = TerrainStyle::parse_name("synthvar:x")
            .unwrap()
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("\"synthvar:x\": synthvar: needs an integer seed"),
            "{e}"
        );
        assert!("rough".parse::<TerrainStyle>().is_err());
    }

    #[test]
    fn mixed_styles_vary_and_keep_varieds_draws() {
        let styles: Vec<TerrainConfig> = (0..40)
            .map(|s| TerrainConfig::mixed(64, 64, 1.0, s))
            .collect();
        assert!(styles.iter().any(|c| c.ridge_m > 0.0));
        assert!(styles.iter().any(|c| c.ridge_m < 0.0));
        assert!(styles.iter().any(|c| c.ridge_m == 0.0));
        assert!(styles.iter().any(|c| c.quantum_m > 0.0));
        for (s, c) in styles.iter().enumerate() {
            let v = TerrainConfig::varied(64, 64, 1.0, s as u64);
            assert_eq!(
                (c.hurst, c.relief_std_m, c.crater_density_per_km2),
                (v.hurst, v.relief_std_m, v.crater_density_per_km2)
            );
            assert!(synthesize(c).unwrap().data().iter().all(|z| z.is_finite()));
        }
    }

    #[test]
    fn a_crater_is_a_bowl_with_a_rim() {
        let cr = Crater {
            x: 0.0,
            y: 0.0,
            radius: 10.0,
            depth: 4.0,
            rim: 1.0,
        };
        assert_eq!(cr.profile(0.0), -4.0);
        assert_eq!(cr.profile(10.0), 1.0);
        assert!(cr.profile(15.0) > 0.0 && cr.profile(15.0) < 1.0);
        assert_eq!(cr.profile(31.0), 0.0);
        // A flat plain with craters only: the deepest point lies in a bowl.
        let cfg = TerrainConfig {
            relief_std_m: 0.0,
            rock_density_per_m2: 0.0,
            crater_density_per_km2: 2000.0,
            ..small(3)
        };
        let s = synthesize(&cfg).unwrap().stats();
        assert!(s.min < -0.5 && s.max > 0.05, "{s:?}");
    }

    #[test]
    fn power_law_stays_in_range_and_favours_small_sizes() {
        let mut rng = ChaCha8Rng::seed_from_u64(0);
        let d: Vec<f64> = (0..10_000)
            .map(|_| power_law(&mut rng, 4.0, 100.0, 2.0))
            .collect();
        assert!(d.iter().all(|&v| (4.0..=100.0).contains(&v)));
        // N(>8) / N(>4) = 1/4 for slope 2 (minus the truncation).
        let frac = d.iter().filter(|&&v| v > 8.0).count() as f64 / d.len() as f64;
        assert!((frac - 0.2481).abs() < 0.02, "{frac}");
    }

    #[test]
    fn bad_config_is_refused() {
        assert!(
            synthesize(&TerrainConfig {
                width: 1,
                ..small(0)
            })
            .is_err()
        );
        assert!(
            synthesize(&TerrainConfig {
                resolution_m: 0.0,
                ..small(0)
            })
            .is_err()
        );
    }
}
