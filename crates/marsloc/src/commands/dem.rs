//! `marsloc dem`: see what a DEM or point cloud holds, convert it, picture it.

use anyhow::{Context, Result, bail};
use clap::{Args, Subcommand};
use marsloc_core::io::{self, Dem, PointFilter, ReadOptions};
use marsloc_core::render::{RenderOptions, render_dem};
use marsloc_core::resample::resample_area;
use serde::Serialize;
use std::path::{Path, PathBuf};

/// The `dem` verbs.
#[derive(Debug, Subcommand)]
pub enum DemCommand {
    /// Print size, placement, CRS and elevation statistics of a DEM or point cloud.
    ///
    /// Reads GeoTIFF (.tif), PDS3 (.IMG with attached label, or .LBL + data
    /// file), PLY point clouds (rasterized at --resolution) and NPY arrays.
    Info {
        /// The file to inspect.
        file: PathBuf,
        /// Print JSON for scripts instead of a table.
        #[arg(long)]
        json: bool,
        #[command(flatten)]
        points: PointArgs,
    },
    /// Convert any readable DEM or point cloud to a float32 GeoTIFF or NPY.
    ///
    /// The output format follows the extension of --output (.tif, .tiff or .npy;
    /// NPY gets a .geo.json sidecar with the georeferencing). Point clouds are
    /// rasterized at --resolution (mean z per cell); rasters are resampled to
    /// --resolution by area averaging when it is given.
    Convert {
        /// The file to read.
        input: PathBuf,
        // The file to write (.tif, .tiff or .npy; the format follows the extension).
        #[command(flatten)]
        output: super::OutputArg,
        #[command(flatten)]
        points: PointArgs,
        /// For point clouds with red/green/blue: also write the mean colour per cell as PNG.
        #[arg(long, value_name = "PNG")]
        color: Option<PathBuf>,
        /// Fill every missing cell from the valid ones around it (harmonic
        /// interpolation, smooth and without overshoot), as a lidar DTM is
        /// interpolated between its ground returns. It fills edge wedges
        /// too, so clip the result to the surveyed area you trust.
        #[arg(long)]
        fill_holes: bool,
    },
    /// Draw a DEM as shaded relief with a colour bar in metres and a scale bar.
    Render {
        /// The file to draw.
        input: PathBuf,
        /// The PNG to write.
        #[arg(short, long)]
        output: PathBuf,
        #[command(flatten)]
        points: PointArgs,
        /// Longest side of the map in pixels.
        #[arg(long, default_value_t = 1200)]
        max_size: usize,
        /// Vertical exaggeration of the hillshade.
        #[arg(long, default_value_t = 1.0)]
        z_factor: f64,
        /// Title above the map (default: the file name).
        #[arg(long)]
        title: Option<String>,
    },
}

/// Options for reading point clouds and resampling.
#[derive(Debug, Args)]
pub struct PointArgs {
    /// Cell size in metres: rasterization of point clouds (default 1), resampling of rasters (default: keep).
    #[arg(long, value_name = "M")]
    resolution: Option<f64>,
    /// Point clouds: keep only ground points (classification = 2).
    #[arg(long, conflicts_with = "filter")]
    ground_only: bool,
    /// Point clouds: keep only points whose property equals a value, e.g. classification=2.
    #[arg(long, value_name = "PROP=VALUE", value_parser = PointFilter::parse)]
    filter: Option<PointFilter>,
}

impl PointArgs {
    fn read(&self, path: &Path) -> Result<Dem> {
        if let Some(r) = self.resolution
            && !(r.is_finite() && r > 0.0)
        {
            bail!("--resolution must be a positive number of metres, got {r}");
        }
        let opts = ReadOptions {
            point_resolution_m: self.resolution.unwrap_or(1.0),
            point_filter: if self.ground_only {
                Some(PointFilter::ground())
            } else {
                self.filter.clone()
            },
            ..ReadOptions::default()
        };
        let mut dem = io::read_dem(path, &opts)?;
        if dem.format != io::DemFormat::Ply {
            if opts.point_filter.is_some() {
                bail!(
                    "{}: --ground-only and --filter apply to point clouds only",
                    path.display()
                );
            }
            if let Some(r) = self.resolution {
                dem.raster = resample_area(&dem.raster, r)
                    .with_context(|| format!("{}: resampling to {r} m", path.display()))?;
            }
        }
        Ok(dem)
    }
}

/// What `dem info --json` prints.
#[derive(Debug, Serialize)]
struct Info {
    file: String,
    format: &'static str,
    sample_type: String,
    width: usize,
    height: usize,
    resolution_m: f64,
    pixel_size: [f64; 2],
    origin: [f64; 2],
    extent: [f64; 4],
    georeferenced: bool,
    crs: Option<String>,
    nodata: Option<f64>,
    valid_fraction: f64,
    valid_cells: usize,
    missing_cells: usize,
    min: f64,
    max: f64,
    mean: f64,
    std: f64,
    points_used: Option<usize>,
}

impl Info {
    fn of(path: &Path, dem: &Dem) -> Self {
        let r = &dem.raster;
        let s = r.stats();
        let t = r.transform();
        let (x0, y0, x1, y1) = r.extent();
        Self {
            file: path.display().to_string(),
            format: dem.format.name(),
            sample_type: dem.sample_type.clone(),
            width: r.width(),
            height: r.height(),
            resolution_m: r.resolution_m(),
            pixel_size: [t.pixel_width(), t.pixel_height()],
            origin: [t.origin_x(), t.origin_y()],
            extent: [x0, y0, x1, y1],
            georeferenced: dem.georeferenced,
            crs: r.crs().map(|c| c.text.clone()),
            nodata: dem.nodata,
            valid_fraction: s.valid_fraction,
            valid_cells: s.valid,
            missing_cells: s.cells - s.valid,
            min: s.min,
            max: s.max,
            mean: s.mean,
            std: s.std,
            points_used: dem.points_used,
        }
    }

    fn print_table(&self) {
        println!("file          {}", self.file);
        println!("format        {} ({})", self.format, self.sample_type);
        println!("size          {} x {} cells", self.width, self.height);
        println!("resolution    {} m", self.resolution_m);
        println!(
            "origin        ({}, {}), upper-left corner{}",
            self.origin[0],
            self.origin[1],
            if self.georeferenced {
                ""
            } else {
                " (no georeferencing in the file)"
            }
        );
        println!(
            "extent        x {} .. {}, y {} .. {}",
            self.extent[0], self.extent[2], self.extent[1], self.extent[3]
        );
        println!("crs           {}", self.crs.as_deref().unwrap_or("none"));
        if let Some(nd) = self.nodata {
            if nd.abs() >= 1e7 {
                println!("nodata        {nd:e}");
            } else {
                println!("nodata        {nd}");
            }
        }
        if let Some(p) = self.points_used {
            println!("points        {p}");
        }
        println!(
            "valid         {:.6} ({} cells, {} missing)",
            self.valid_fraction, self.valid_cells, self.missing_cells
        );
        println!(
            "elevation     min {:.3} m, max {:.3} m, mean {:.3} m, std {:.3} m",
            self.min, self.max, self.mean, self.std
        );
    }
}

/// Runs one `dem` verb.
pub fn run(cmd: DemCommand) -> Result<()> {
    match cmd {
        DemCommand::Info { file, json, points } => {
            let dem = points.read(&file)?;
            let info = Info::of(&file, &dem);
            if json {
                println!("{}", serde_json::to_string_pretty(&info)?);
            } else {
                info.print_table();
            }
        }
        DemCommand::Convert {
            input,
            output,
            points,
            color,
            fill_holes,
        } => {
            let output = output.path();
            // Check the output name before reading anything.
            io::RasterFormat::from_path(&output)?;
            io::check_output(&output, &[input.as_path()])?;
            if let Some(png) = &color {
                io::check_output(png, &[input.as_path(), output.as_path()])?;
            }
            let mut dem = points.read(&input)?;
            if color.is_some() && dem.color.is_none() {
                bail!(
                    "{}: --color needs a point cloud with red, green and blue",
                    input.display()
                );
            }
            let mut filled = String::new();
            if fill_holes {
                let before = dem.raster.stats();
                dem.raster = marsloc_core::inpaint::inpaint(&dem.raster)
                    .with_context(|| format!("{}: --fill-holes", input.display()))?;
                filled = format!(", {} filled", before.cells - before.valid);
            }
            io::write_raster(&dem.raster, &output)?;
            if let (Some(png), Some(c)) = (color, &dem.color) {
                let img = marsloc_core::render::RgbImage {
                    width: dem.raster.width(),
                    height: dem.raster.height(),
                    pixels: c.iter().flatten().copied().collect(),
                };
                img.save_png(&png)?;
                eprintln!("wrote {}", png.display());
            }
            let s = dem.raster.stats();
            eprintln!(
                "wrote {} ({} x {} cells, {} m, {} valid{filled})",
                output.display(),
                dem.raster.width(),
                dem.raster.height(),
                dem.raster.resolution_m(),
                s.valid
            );
        }
        DemCommand::Render {
            input,
            output,
            points,
            max_size,
            z_factor,
            title,
        } => {
            if max_size < 16 {
                bail!("--max-size must be at least 16 pixels");
            }
            io::check_output(&output, &[input.as_path()])?;
            let dem = points.read(&input)?;
            let title = title.unwrap_or_else(|| {
                input
                    .file_name()
                    .map(|n| n.to_string_lossy().into_owned())
                    .unwrap_or_default()
            });
            let opts = RenderOptions {
                max_size_px: max_size,
                z_factor,
                title,
                ..RenderOptions::default()
            };
            let img =
                render_dem(&dem.raster, &opts).with_context(|| format!("{}", input.display()))?;
            img.save_png(&output)?;
            eprintln!(
                "wrote {} ({} x {} px)",
                output.display(),
                img.width,
                img.height
            );
        }
    }
    Ok(())
}
