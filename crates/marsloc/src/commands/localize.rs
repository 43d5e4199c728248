//! `marsloc localize`: find the rover on the orbital map from its local map
//! and a prior position, with any method and search.
//!
//! Positions are in the orbital map's world frame. A pose of a rover log
//! (`--log LOGDIR --pose ID`) gives the local map, the prior (its recorded
//! position) and, in simulated logs, the truth, moved from the log's pose
//! frame into the map frame by the manifest's offset, so no hand
//! arithmetic is needed.

use super::methods::{AcceptanceArgs, Method, Models, SearchArgs, matcher, method_parser, read};
use anyhow::{Context, Result};
use clap::Args;
use marsloc_core::io::check_output;
use marsloc_core::localize::localize;
use marsloc_core::plot::fix_heatmap;
use std::path::PathBuf;

/// Arguments of `marsloc localize`.
#[derive(Debug, Args)]
pub struct LocalizeArgs {
    /// The orbital DEM (`--global` is the old spelling; with --log, default
    /// the log's global.tif).
    #[arg(long, alias = "global", required_unless_present = "log")]
    pub dem: Option<PathBuf>,
    /// The rover's local map (any DEM format; NaN or no-data where unseen),
    /// at any cell size: it is resampled to the cells the method needs, and
    /// the fix says so.
    #[arg(long, required_unless_present = "log", conflicts_with = "log")]
    pub local: Option<PathBuf>,
    /// A rover-log directory (`marsloc sim traverse`): localize its pose
    /// --pose, with that pose's local map, its recorded position as the
    /// prior and its true position (when logged) as --truth, all in the
    /// map frame.
    #[arg(long, requires = "pose")]
    pub log: Option<PathBuf>,
    /// The pose id (poses.csv's id column) to localize, with --log.
    #[arg(long, requires = "log")]
    pub pose: Option<u64>,
    /// Prior position X,Y in the orbital map's world coordinates (metres;
    /// with --log, default the pose's recorded position).
    #[arg(long, allow_hyphen_values = true, required_unless_present = "log")]
    pub prior: Option<String>,
    /// Side of the square search window around the prior, metres.
    #[arg(long, default_value_t = 100.0)]
    pub window: f64,
    /// Matcher: dense and nn need --model.
    #[arg(long, value_parser = method_parser(), default_value_t = Method::Ncc)]
    pub method: Method,
    /// Model directory for --method nn or dense.
    #[arg(long)]
    pub model: Option<PathBuf>,
    /// The orbital map's cache made by `marsloc embed` with the same model
    /// (nn: global embeddings; dense: descriptors).
    #[arg(long)]
    pub embeddings: Option<PathBuf>,
    #[command(flatten)]
    pub search: SearchArgs,
    #[command(flatten)]
    pub acceptance: AcceptanceArgs,
    /// The true position X,Y, when known: marked on the heatmap, error reported.
    #[arg(long, allow_hyphen_values = true)]
    pub truth: Option<String>,
    /// Write the score map as a heatmap PNG (full search).
    #[arg(long)]
    pub heatmap: Option<PathBuf>,
    /// Print the fix as JSON.
    #[arg(long)]
    pub json: bool,
}

/// `X,Y` in metres.
fn parse_xy(s: &str) -> Result<(f64, f64)> {
    let (a, b) = s.split_once(',').context("expected X,Y")?;
    Ok((
        a.trim().parse().context("X")?,
        b.trim().parse().context("Y")?,
    ))
}

/// What to localize: the orbital map, the local map, the prior and the
/// truth, from the flags or from a rover log's pose.
struct Inputs {
    dem: marsloc_core::Raster,
    local: marsloc_core::Raster,
    /// Names the local map in errors.
    local_name: String,
    prior: (f64, f64),
    truth: Option<(f64, f64)>,
    /// The files read, which no output may replace.
    files: Vec<PathBuf>,
}

fn inputs(args: &LocalizeArgs) -> Result<Inputs> {
    let flag_prior = args
        .prior
        .as_deref()
        .map(parse_xy)
        .transpose()
        .context("--prior")?;
    let flag_truth = args
        .truth
        .as_deref()
        .map(parse_xy)
        .transpose()
        .context("--truth")?;
    let Some(dir) = &args.log else {
        let (dem, local) = (
            args.dem.as_deref().context("--dem is needed")?,
            args.local.as_deref().context("--local is needed")?,
        );
        return Ok(Inputs {
            dem: read(dem)?,
            local: read(local)?,
            local_name: local.display().to_string(),
            prior: flag_prior.context("--prior is needed")?,
            truth: flag_truth,
            files: vec![dem.to_path_buf(), local.to_path_buf()],
        });
    };
    let log = marsloc_core::io::rover_log::RoverLog::load(dir)?;
    let id = args.pose.context("--pose is needed with --log")?;
    let i = log.pose_index(id, dir)?;
    let prior = flag_prior.unwrap_or(log.map_position(&log.poses[i]));
    let truth = flag_truth.or(log.truth_position(&log.poses[i]));
    let mut files = vec![
        dir.join(&log.manifest.global_dem),
        marsloc_core::io::rover_log::local_path(dir, id),
    ];
    files.extend(args.dem.clone());
    let mut local_maps = log.local_maps;
    Ok(Inputs {
        dem: match &args.dem {
            Some(p) => read(p)?,
            None => log.global,
        },
        local: local_maps.swap_remove(i),
        local_name: format!("{} pose {id}", dir.display()),
        prior,
        truth,
        files,
    })
}

/// `marsloc localize`.
pub fn run_localize(args: LocalizeArgs) -> Result<()> {
    let search = args.search.search(0)?;
    let acceptance = args.acceptance.acceptance()?;
    let models = Models::of(args.model.as_deref(), None, args.embeddings.as_deref());
    models.check_caches(&[args.method])?;
    let Inputs {
        dem: global,
        local,
        local_name,
        prior,
        truth,
        files,
    } = inputs(&args)?;
    if let Some(h) = &args.heatmap {
        let files: Vec<&std::path::Path> = files.iter().map(|p| p.as_path()).collect();
        check_output(h, &files)?;
    }
    let m = matcher(args.method, &models, &global)?;
    search.check_for(m.as_ref())?;
    let (fix, map) = localize(
        m.as_ref(),
        &local,
        &global,
        prior,
        args.window,
        &search,
        &acceptance,
    )
    .with_context(|| local_name.clone())?;
    if let (Some(p), Some(map)) = (&args.heatmap, &map) {
        fix_heatmap(map, &fix, truth, &format!("{} score map", fix.method))?.save_png(p)?;
    }
    let error = truth.map(|t| (fix.x - t.0).hypot(fix.y - t.1));
    if args.json {
        let mut v = serde_json::to_value(&fix)?;
        if let Some(e) = error {
            v["error_m"] = serde_json::json!(e);
        }
        println!("{}", serde_json::to_string_pretty(&v)?);
    } else {
        println!(
            "{}: ({:.2}, {:.2}), score {:.3}, distinctiveness {:.3}{}{}, {} ({} candidates, {:.1} ms{}){}",
            fix.method,
            fix.x,
            fix.y,
            fix.score,
            fix.distinctiveness,
            fix.confidence
                .map(|c| format!(", confidence {c:.3}"))
                .unwrap_or_default(),
            fix.yaw_deg
                .map(|a| format!(", yaw {a:+.1} deg"))
                .unwrap_or_default(),
            match &fix.reason {
                None => "accepted".to_string(),
                Some(r) => format!("rejected: {r}"),
            },
            fix.evaluations,
            fix.search_ms,
            fix.resampled.map(|r| format!(", {r}")).unwrap_or_default(),
            error
                .map(|e| format!(", error {e:.2} m"))
                .unwrap_or_default()
        );
    }
    Ok(())
}
