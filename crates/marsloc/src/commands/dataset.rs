//! `marsloc dataset`: look at training pairs, export them for other tools.

use anyhow::{Context, Result, bail};
use clap::Subcommand;
use indicatif::{ProgressBar, ProgressStyle};
use marsloc_core::io::npy::NpyStreamWriter;
use marsloc_core::io::rover_log::{MAX_GLOBAL_NAN, MAX_LOCAL_NAN, RoverLog};
use marsloc_core::io::{self, ReadOptions, write_atomic};
use marsloc_core::render::{Panel, render_panels};
use marsloc_core::sim::pairs::{PairGenerator, SimConfig};
use marsloc_core::{GeoTransform, Raster};
use std::path::{Path, PathBuf};

/// The `dataset` verbs.
#[derive(Debug, Subcommand)]
pub enum DatasetCommand {
    /// Draw a grid of local/global pairs with their distances (thesis figures 2.4 and 2.9).
    Preview {
        /// DEM to sample simulated pairs from.
        #[arg(long, required_unless_present = "log", conflicts_with = "log")]
        dem: Option<PathBuf>,
        /// Or a rover-log directory: its local maps beside the global patch at each pose.
        #[arg(long)]
        log: Option<PathBuf>,
        /// TOML with simulation settings (SimConfig fields, top level or under [sim]).
        #[arg(long)]
        config: Option<PathBuf>,
        /// Number of pairs.
        #[arg(long, default_value_t = 8)]
        count: usize,
        /// Random seed.
        #[arg(long, default_value_t = 0)]
        seed: u64,
        /// The PNG to write.
        #[arg(short, long)]
        output: PathBuf,
    },
    /// Write N pairs as local.npy, global.npy (N x H x W float32, NaN = no data) and pairs.csv.
    Export {
        /// DEM to sample pairs from.
        #[arg(long)]
        dem: PathBuf,
        /// Number of pairs.
        #[arg(long)]
        count: usize,
        /// Random seed: the same seed and config give the same pairs.
        #[arg(long, default_value_t = 0)]
        seed: u64,
        /// TOML with simulation settings (SimConfig fields such as map_length_m, resolution_m,
        /// global_resolution_m, max_nan, noise_m, perspective_scale, mast_height_m, shift_std_m,
        /// shift_mode; top level or under [sim]; the README lists them with their defaults).
        #[arg(long)]
        config: Option<PathBuf>,
        /// Output directory (created).
        #[arg(short, long)]
        output: PathBuf,
        /// Write more than the 16 GiB an export may fill without it.
        #[arg(long)]
        force: bool,
    },
}

/// The most bytes `dataset export` writes without `--force`.
const MAX_EXPORT_BYTES: f64 = 16.0 * (1u64 << 30) as f64;

/// Reads a SimConfig TOML, or the defaults.
pub fn load_sim_config(path: Option<&Path>) -> Result<SimConfig> {
    match path {
        Some(p) => {
            let text = std::fs::read_to_string(p).with_context(|| format!("{}", p.display()))?;
            SimConfig::from_toml(&text).with_context(|| format!("{}", p.display()))
        }
        None => Ok(SimConfig::default()),
    }
}

fn patch_raster(data: Vec<f32>, cells: usize, res: f64) -> Result<Raster> {
    Ok(Raster::new(
        cells,
        cells,
        data,
        GeoTransform::with_resolution(res)?,
    )?)
}

/// Runs one `dataset` verb.
pub fn run(cmd: DatasetCommand) -> Result<()> {
    match cmd {
        DatasetCommand::Preview {
            dem,
            log,
            config,
            count,
            seed,
            output,
        } => {
            if count == 0 || count > 64 {
                bail!("--count must be between 1 and 64");
            }
            let mut panels = Vec::new();
            let title;
            if let Some(dir) = log {
                let log = RoverLog::load(&dir)?;
                let keep = log.thesis_filtered()?;
                if keep.is_empty() {
                    bail!(
                        "{}: no pose passes the filters (local map <= {} % NaN, global patch <= {} % NaN)",
                        dir.display(),
                        MAX_LOCAL_NAN * 100.0,
                        MAX_GLOBAL_NAN * 100.0
                    );
                }
                let n = log.manifest.local_cells;
                for &i in keep.iter().step_by((keep.len() / count).max(1)).take(count) {
                    let p = &log.poses[i];
                    // What training sees: the pair at the recorded pose.
                    let pair = log.pair(i, 0.0, 0.0)?;
                    let res = log.manifest.local_resolution_m;
                    let l = patch_raster(pair.local, n, res)?;
                    let g = patch_raster(pair.global, n, res)?;
                    let range = stats_range(&l, &g);
                    panels.push(Panel {
                        raster: l,
                        caption: format!("local #{} (traverse {})", p.id, p.traverse),
                        range,
                    });
                    panels.push(Panel {
                        raster: g,
                        caption: "global at recorded pose".into(),
                        range,
                    });
                }
                title = format!("{}: rover local maps and global patches", dir.display());
            } else {
                let dem_path = dem.expect("clap requires --dem or --log");
                let cfg = load_sim_config(config.as_deref())?;
                let d = io::read_dem(&dem_path, &ReadOptions::default())?;
                let generator = PairGenerator::new(&d.raster, cfg)
                    .with_context(|| format!("{}", dem_path.display()))?;
                let (l, g) = (
                    generator.config().local_size(),
                    generator.config().global_size(),
                );
                for p in generator.batch(seed, 0, count)? {
                    let lr = patch_raster(p.local, l.cells, l.resolution_m)?;
                    let gr = patch_raster(p.global, g.cells, g.resolution_m)?;
                    let range = stats_range(&lr, &gr);
                    panels.push(Panel {
                        raster: lr,
                        caption: "local (simulated)".into(),
                        range,
                    });
                    panels.push(Panel {
                        raster: gr,
                        caption: format!("global, d = {:.1} m", p.distance_m),
                        range,
                    });
                }
                title = format!("{}: simulated pairs, seed {seed}", dem_path.display());
            }
            let img = render_panels(&panels, 4, 200, &title)?;
            img.save_png(&output)?;
            eprintln!("wrote {} ({} pairs)", output.display(), panels.len() / 2);
        }
        DatasetCommand::Export {
            dem,
            count,
            seed,
            config,
            output,
            force,
        } => {
            if count == 0 {
                bail!("--count must be at least 1");
            }
            let cfg = load_sim_config(config.as_deref())?;
            let (l, g) = (cfg.local_size(), cfg.global_size());
            let bytes = count as f64 * 4.0 * (l.cells.pow(2) + g.cells.pow(2)) as f64;
            if bytes > MAX_EXPORT_BYTES && !force {
                bail!(
                    "--count {count}: the export would write {:.1} GB, over the 16 GiB limit; \
                     pass --force to write it anyway",
                    bytes / 1e9
                );
            }
            let d = io::read_dem(&dem, &ReadOptions::default())?;
            let generator = PairGenerator::new(&d.raster, cfg.clone())
                .with_context(|| format!("{}", dem.display()))?;
            io::create_output_dir(&output)?;
            let mut local = NpyStreamWriter::create(
                output.join("local.npy"),
                &[count as u64, l.cells as u64, l.cells as u64],
            )?;
            let mut global = NpyStreamWriter::create(
                output.join("global.npy"),
                &[count as u64, g.cells as u64, g.cells as u64],
            )?;
            let mut csv = String::from("index,x,y,dx,dy,distance_m\n");
            let bar = ProgressBar::new(count as u64).with_style(
                ProgressStyle::with_template("{bar:40} {pos}/{len} pairs, {per_sec}, eta {eta}")
                    .expect("valid template"),
            );
            let start = std::time::Instant::now();
            let batch = 512usize;
            for b in (0..count).step_by(batch) {
                let n = batch.min(count - b);
                for (k, p) in generator.batch(seed, b as u64, n)?.into_iter().enumerate() {
                    local.write(&p.local)?;
                    global.write(&p.global)?;
                    csv.push_str(&format!(
                        "{},{:.4},{:.4},{:.4},{:.4},{:.4}\n",
                        b + k,
                        p.x,
                        p.y,
                        p.dx,
                        p.dy,
                        p.distance_m
                    ));
                }
                bar.inc(n as u64);
            }
            bar.finish_and_clear();
            local.finish()?;
            global.finish()?;
            write_atomic(output.join("pairs.csv"), csv.as_bytes())?;
            let toml = toml::to_string_pretty(&cfg)?;
            write_atomic(output.join("sim.toml"), toml.as_bytes())?;
            let secs = start.elapsed().as_secs_f64();
            eprintln!(
                "wrote {count} pairs to {} ({:.0} pairs/s on {} threads)",
                output.display(),
                count as f64 / secs,
                rayon::current_num_threads()
            );
        }
    }
    Ok(())
}

/// One colour range for a local map and its global patch, so they compare.
fn stats_range(a: &Raster, b: &Raster) -> Option<(f64, f64)> {
    let (sa, sb) = (a.stats(), b.stats());
    let lo = sa.min.min(sb.min);
    let hi = sa.max.max(sb.max);
    (lo.is_finite() && hi.is_finite()).then_some((lo, hi))
}
