//! `marsloc localize`: find the rover on the orbital map from its local map
//! and a prior position, with any method and search.

use super::methods::{Method, Models, SearchArgs, matcher, read};
use anyhow::{Context, Result};
use clap::Args;
use marsloc_core::io::check_output;
use marsloc_core::localize::{Acceptance, localize};
use marsloc_core::plot::fix_heatmap;
use std::path::PathBuf;

/// Arguments of `marsloc localize`.
#[derive(Debug, Args)]
pub struct LocalizeArgs {
    /// The orbital DEM (`--global` is the old spelling).
    #[arg(long, alias = "global")]
    pub dem: PathBuf,
    /// The rover's local map (any DEM format; NaN or no-data where unseen), at the orbital resolution.
    #[arg(long)]
    pub local: PathBuf,
    /// Prior position X,Y in the orbital map's world coordinates (metres).
    #[arg(long, allow_hyphen_values = true)]
    pub prior: String,
    /// Side of the square search window around the prior, metres.
    #[arg(long, default_value_t = 100.0)]
    pub window: f64,
    /// Matcher: dense and nn need --model.
    #[arg(long, value_enum, default_value_t = Method::Ncc)]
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
    /// Lowest best score to accept.
    #[arg(long, default_value_t = Acceptance::default().min_score)]
    pub min_score: f32,
    /// Accept a best candidate on the window's outer ring (rejected by
    /// default: the true place may lie outside the window).
    #[arg(long)]
    pub accept_window_edge: bool,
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

/// `marsloc localize`.
pub fn run_localize(args: LocalizeArgs) -> Result<()> {
    let prior = parse_xy(&args.prior).context("--prior")?;
    let truth = args
        .truth
        .as_deref()
        .map(parse_xy)
        .transpose()
        .context("--truth")?;
    let search = args.search.search(0)?;
    if let Some(h) = &args.heatmap {
        check_output(h, &[args.dem.as_path(), args.local.as_path()])?;
    }
    let global = read(&args.dem)?;
    let local = read(&args.local)?;
    let m = matcher(
        args.method,
        &Models::of(args.model.as_deref(), None, args.embeddings.as_deref()),
        &global,
    )?;
    let acceptance = Acceptance {
        min_score: args.min_score,
        reject_window_edge: !args.accept_window_edge,
        ..Acceptance::default()
    };
    let (fix, map) = localize(
        m.as_ref(),
        &local,
        &global,
        prior,
        args.window,
        &search,
        &acceptance,
    )
    .with_context(|| format!("{}", args.local.display()))?;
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
            "{}: ({:.2}, {:.2}), score {:.3}, distinctiveness {:.3}{}{}, {} ({} candidates, {:.1} ms){}",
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
            error
                .map(|e| format!(", error {e:.2} m"))
                .unwrap_or_default()
        );
    }
    Ok(())
}
