//! `marsloc sim`: synthesize terrain, simulate what a rover sees.

use anyhow::{Context, Result, bail};
use clap::Subcommand;
use marsloc_core::io::{self, ReadOptions};
use marsloc_core::sim::occlusion::{OcclusionOptions, occlude};
use marsloc_core::sim::terrain::{TerrainConfig, TerrainStyle, synthesize};
use std::path::PathBuf;

/// The `sim` verbs.
#[derive(Debug, Subcommand)]
pub enum SimCommand {
    /// Synthesize Mars-like terrain: fractal relief, craters, rocks.
    ///
    /// Seeded and deterministic: the same options give the same raster. A
    /// --config TOML may set any TerrainConfig field (hurst, relief_std_m,
    /// crater_density_per_km2, crater_min_diameter_m, crater_max_diameter_m,
    /// crater_sfd_slope, crater_depth_ratio, crater_rim_ratio,
    /// rock_density_per_m2, ridge_m, ridge_wavelength_m, quantum_m,
    /// lean_east and lean_north for a regional slope in m/m, sand_fraction,
    /// sand_patch_m and sand_blur_m for patches of smoothed relief, ...);
    /// command-line options override it. --style varied, mixed or patchy
    /// draws the style from the seed instead, as training configs'
    /// synthvar:SEED, synthmix:SEED and synthpatch:SEED tiles do (the same
    /// size and seed give the same tile).
    Terrain {
        /// Columns (and rows, unless --height is given).
        #[arg(long, default_value_t = 512)]
        size: usize,
        /// Rows (default: --size).
        #[arg(long)]
        height: Option<usize>,
        /// Cell size in metres.
        #[arg(long, default_value_t = 1.0)]
        resolution: f64,
        /// Random seed.
        #[arg(long, default_value_t = 0)]
        seed: u64,
        /// TOML with terrain parameters.
        #[arg(long)]
        config: Option<PathBuf>,
        /// A named style instead of --config: default (a cratered Martian
        /// plain), varied (roughness, relief, craters and rocks drawn from
        /// the seed), mixed (varied, most seeds with ridges or valleys,
        /// some stored in steps of 0.1 m, a foot or 1 m) or patchy (mixed,
        /// with patches of sand-smoothed relief over 20-60 % of the tile).
        #[arg(long, conflicts_with = "config", value_parser = parse_style)]
        style: Option<TerrainStyle>,
        /// Output GeoTIFF (.tif) or NPY (.npy).
        #[arg(short, long)]
        output: PathBuf,
        /// Also draw the terrain as shaded relief into this PNG.
        #[arg(long, value_name = "PNG")]
        preview: Option<PathBuf>,
    },
    /// Mark the cells a sensor above the raster's centre cannot see as NaN.
    Occlude {
        /// Input DEM (any format `dem info` reads).
        input: PathBuf,
        // The GeoTIFF or NPY to write.
        #[command(flatten)]
        output: super::OutputArg,
        /// Sensor height above the terrain under it, metres.
        #[arg(long, default_value_t = 2.0)]
        mast_height: f64,
        /// Also hide cells farther than this from the sensor, metres.
        #[arg(long)]
        max_range: Option<f64>,
    },
    /// Simulate rover traverses over a DEM and write a rover-log directory.
    Traverse(super::traverse::TraverseArgs),
}

/// `--style`: a [`TerrainStyle`] by name.
fn parse_style(s: &str) -> Result<TerrainStyle, String> {
    s.parse().map_err(|e: marsloc_core::Error| e.to_string())
}

/// Runs one `sim` verb.
pub fn run(cmd: SimCommand) -> Result<()> {
    match cmd {
        SimCommand::Terrain {
            size,
            height,
            resolution,
            seed,
            config,
            style,
            output,
            preview,
        } => {
            let height = height.unwrap_or(size);
            let cfg = match style {
                Some(style) => style.config(size, height, resolution, seed),
                None => TerrainConfig {
                    width: size,
                    height,
                    resolution_m: resolution,
                    seed,
                    ..super::read_toml_or_default(config.as_deref())?
                },
            };
            io::RasterFormat::from_path(&output)?;
            for p in std::iter::once(&output).chain(preview.as_ref()) {
                io::check_output(p, &[])?;
            }
            let raster = synthesize(&cfg)?;
            io::write_raster(&raster, &output)?;
            let s = raster.stats();
            eprintln!(
                "wrote {} ({} x {} cells at {} m, relief {:.1} m)",
                output.display(),
                raster.width(),
                raster.height(),
                resolution,
                s.max - s.min
            );
            if let Some(png) = preview {
                let opts = marsloc_core::render::RenderOptions {
                    title: format!("synthetic terrain, seed {seed}"),
                    ..Default::default()
                };
                marsloc_core::render::render_dem(&raster, &opts)?.save_png(&png)?;
                eprintln!("wrote {}", png.display());
            }
        }
        SimCommand::Occlude {
            input,
            output,
            mast_height,
            max_range,
        } => {
            let output = output.path();
            if let Some(r) = max_range
                && (r.is_nan() || r <= 0.0)
            {
                bail!("--max-range must be positive, got {r}");
            }
            io::RasterFormat::from_path(&output)?;
            io::check_output(&output, &[input.as_path()])?;
            let dem = io::read_dem(&input, &ReadOptions::default())?;
            let out = occlude(
                &dem.raster,
                &OcclusionOptions {
                    mast_height_m: mast_height,
                    max_range_m: max_range,
                },
            )
            .with_context(|| format!("{}", input.display()))?;
            io::write_raster(&out, &output)?;
            let hidden = out.nan_fraction() - dem.raster.nan_fraction();
            eprintln!(
                "wrote {} ({:.1} % of cells hidden)",
                output.display(),
                100.0 * hidden
            );
        }
        SimCommand::Traverse(args) => super::traverse::run(args)?,
    }
    Ok(())
}
