//! `marsloc sim traverse`: simulated rover logs in the rover-log directory format.

use anyhow::{Context, Result, bail};
use clap::Args;
use marsloc_core::io::rover_log::RoverLog;
use marsloc_core::io::{self, ReadOptions};
use marsloc_core::render::{Overlay, RenderOptions, draw_overlays, render_dem_placed};
use marsloc_core::sim::traverse::{TraverseConfig, simulate};
use std::path::{Path, PathBuf};

/// Options of `marsloc sim traverse`.
#[derive(Debug, Args)]
pub struct TraverseArgs {
    /// The orbital DEM the rover drives on (any format `dem info` reads).
    #[arg(long)]
    dem: PathBuf,
    /// The rover-log directory to write (must not exist yet).
    #[arg(short, long)]
    output: PathBuf,
    /// TOML with TraverseConfig fields (fov_deg, max_range_m, noise_at_10m_m, drift_per_m, ...).
    #[arg(long)]
    config: Option<PathBuf>,
    /// Number of traverses [default: 3].
    #[arg(long)]
    traverses: Option<u32>,
    /// Poses per traverse [default: 30].
    #[arg(long)]
    poses: Option<usize>,
    /// Random seed [default: 0].
    #[arg(long)]
    seed: Option<u64>,
}

/// Runs `sim traverse`.
pub fn run(a: TraverseArgs) -> Result<()> {
    let mut cfg: TraverseConfig = super::read_toml_or_default(a.config.as_deref())?;
    if let Some(t) = a.traverses {
        cfg.traverses = t;
    }
    if let Some(p) = a.poses {
        cfg.poses_per_traverse = p;
    }
    if let Some(s) = a.seed {
        cfg.seed = s;
    }
    if a.output.exists() {
        bail!(
            "{}: already exists; choose a new directory",
            a.output.display()
        );
    }
    let dem = io::read_dem(&a.dem, &ReadOptions::default())?;
    let log = simulate(&dem.raster, &cfg).with_context(|| format!("{}", a.dem.display()))?;
    // Build the directory under a temporary name, then move it into place.
    let tmp = temporary_dir(&a.output)?;
    let result = log.write(&tmp).map_err(anyhow::Error::from).and_then(|_| {
        let overview = overview(&log)?;
        overview.save_png(tmp.join("overview.png"))?;
        std::fs::rename(&tmp, &a.output).with_context(|| format!("{}", a.output.display()))
    });
    if result.is_err() {
        let _ = std::fs::remove_dir_all(&tmp);
    }
    result?;
    let nan: f64 =
        log.local_maps.iter().map(|m| m.nan_fraction()).sum::<f64>() / log.local_maps.len() as f64;
    eprintln!(
        "wrote {} ({} traverses, {} poses, local maps {:.0} % unseen on average; overview.png)",
        a.output.display(),
        cfg.traverses,
        log.poses.len(),
        100.0 * nan
    );
    Ok(())
}

fn temporary_dir(target: &Path) -> Result<PathBuf> {
    let name = target
        .file_name()
        .with_context(|| format!("{}: not a directory name", target.display()))?;
    let mut tmp = std::ffi::OsString::from(".");
    tmp.push(name);
    tmp.push(format!(".{}.tmp", std::process::id()));
    Ok(target.with_file_name(tmp))
}

/// Paths (true in white, recorded in red) and local-map footprints over the DEM.
pub fn overview(log: &RoverLog) -> Result<marsloc_core::render::RgbImage> {
    let opts = RenderOptions {
        title: format!(
            "{} poses in {} traverses",
            log.poses.len(),
            log.poses.iter().map(|p| p.traverse).max().unwrap_or(0) + 1
        ),
        ..RenderOptions::default()
    };
    let (mut img, place) = render_dem_placed(&log.global, &opts)?;
    let mut overlays = Vec::new();
    let (ox, oy) = (log.manifest.offset_x_m, log.manifest.offset_y_m);
    let half = 0.5 * log.manifest.local_cells as f64 * log.manifest.local_resolution_m;
    let traverses: std::collections::BTreeSet<u32> = log.poses.iter().map(|p| p.traverse).collect();
    for t in traverses {
        let poses: Vec<_> = log.poses.iter().filter(|p| p.traverse == t).collect();
        for (k, p) in poses.iter().enumerate() {
            if k % 10 == 0 {
                overlays.push(Overlay::square(
                    (p.x + ox, p.y + oy),
                    half,
                    [255, 200, 0],
                    1,
                ));
            }
        }
        if poses.iter().all(|p| p.truth.is_some()) {
            overlays.push(Overlay {
                points: poses
                    .iter()
                    .map(|p| p.truth.map(|(x, y)| (x + ox, y + oy)).unwrap_or_default())
                    .collect(),
                closed: false,
                color: [255, 255, 255],
                width: 3,
            });
        }
        overlays.push(Overlay {
            points: poses.iter().map(|p| (p.x + ox, p.y + oy)).collect(),
            closed: false,
            color: [220, 30, 30],
            width: 2,
        });
    }
    draw_overlays(&mut img, &place, &overlays)?;
    Ok(img)
}
