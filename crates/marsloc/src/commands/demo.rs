//! `marsloc demo`: the main job on embedded defaults. Synthesize terrain,
//! simulate a rover, localize it with every method (the shipped networks
//! are built into the binary), picture the score maps and evaluate.

use super::evaluate::evaluate_methods;
use super::methods::{Method, Models, matcher};
use anyhow::{Context, Result};
use clap::Args;
use marsloc_core::eval::simulate_cases;
use marsloc_core::eval::simulated_description;
use marsloc_core::io::write_atomic;
use marsloc_core::localize::{Acceptance, localize};
use marsloc_core::model::{CONFIG_FILE, WEIGHTS_FILE};
use marsloc_core::plot::fix_heatmap;
use marsloc_core::search::Search;
use marsloc_core::sim::pairs::SimConfig;
use marsloc_core::sim::terrain::{TerrainConfig, synthesize};
use std::path::{Path, PathBuf};

/// Arguments of `marsloc demo`.
#[derive(Debug, Args)]
pub struct DemoArgs {
    /// Output directory.
    #[arg(short, long, default_value = "marsloc-demo")]
    pub output: PathBuf,
    /// Seed of the terrain and the rover's pose.
    #[arg(long, default_value_t = 7)]
    pub seed: u64,
    /// Local maps to evaluate after the single fix.
    #[arg(long, default_value_t = 20)]
    pub count: usize,
    /// A trained model for the network (default: the shipped model, built
    /// into the binary and written to OUTPUT/model/).
    #[arg(long)]
    pub model: Option<PathBuf>,
    /// A dense model for the dense matcher (default: the shipped one, built
    /// into the binary and written to OUTPUT/dense-model/).
    #[arg(long)]
    pub dense_model: Option<PathBuf>,
    /// Leave the networks out (NCC and census only).
    #[arg(long, conflicts_with_all = ["model", "dense_model"])]
    pub no_network: bool,
}

/// The shipped network (`models/shipped/`, see its README section), built
/// into the binary so that `marsloc demo` runs with no files.
const SHIPPED_MODEL_TOML: &str = include_str!("../../../../models/shipped/model.toml");
/// The shipped network's weights.
const SHIPPED_MODEL_WEIGHTS: &[u8] = include_bytes!("../../../../models/shipped/model.safetensors");

/// The shipped dense matcher (`models/dense/`), built into the binary.
const SHIPPED_DENSE_TOML: &str = include_str!("../../../../models/dense/model.toml");
/// The shipped dense matcher's weights.
const SHIPPED_DENSE_WEIGHTS: &[u8] = include_bytes!("../../../../models/dense/model.safetensors");

/// Writes a built-in model into `dir` (a model directory that
/// `localize --model` and `evaluate --model` also read).
fn write_builtin_model(dir: &Path, toml: &str, weights: &[u8]) -> Result<()> {
    std::fs::create_dir_all(dir).with_context(|| format!("cannot create {}", dir.display()))?;
    write_atomic(dir.join(WEIGHTS_FILE), weights)?;
    write_atomic(dir.join(CONFIG_FILE), toml.as_bytes())?;
    Ok(())
}

/// `marsloc demo`.
pub fn run_demo(args: DemoArgs) -> Result<()> {
    let out = &args.output;
    std::fs::create_dir_all(out).with_context(|| format!("{}", out.display()))?;
    eprintln!(
        "synthesizing 600 x 600 m of Mars-like terrain (seed {})",
        args.seed
    );
    let dem = synthesize(&TerrainConfig {
        width: 600,
        height: 600,
        seed: args.seed,
        ..TerrainConfig::default()
    })?;
    marsloc_core::render::render_dem(
        &dem,
        &marsloc_core::render::RenderOptions {
            title: "synthesized terrain".into(),
            ..Default::default()
        },
    )?
    .save_png(out.join("terrain.png"))?;
    let sim = SimConfig::default();
    let case = simulate_cases(&dem, &sim, 1, 100.0, args.seed)?.remove(0);
    let mut methods = vec![Method::Ncc, Method::Census];
    let builtin = |given: &Option<PathBuf>,
                   name: &str,
                   toml: &str,
                   weights: &[u8]|
     -> Result<Option<PathBuf>> {
        Ok(match (given, args.no_network) {
            (_, true) => None,
            (Some(m), false) => Some(m.clone()),
            (None, false) => {
                let dir = out.join(name);
                write_builtin_model(&dir, toml, weights)?;
                Some(dir)
            }
        })
    };
    let model = builtin(
        &args.model,
        "model",
        SHIPPED_MODEL_TOML,
        SHIPPED_MODEL_WEIGHTS,
    )?;
    let dense = builtin(
        &args.dense_model,
        "dense-model",
        SHIPPED_DENSE_TOML,
        SHIPPED_DENSE_WEIGHTS,
    )?;
    if model.is_some() {
        methods.insert(0, Method::Nn);
    }
    if dense.is_some() {
        methods.insert(0, Method::Dense);
    }
    let models = Models::of(model.as_deref(), dense.as_deref(), None);
    println!(
        "rover at ({:.1}, {:.1}); prior ({:.1}, {:.1}), {:.1} m off",
        case.truth.0,
        case.truth.1,
        case.prior.0,
        case.prior.1,
        (case.truth.0 - case.prior.0).hypot(case.truth.1 - case.prior.1)
    );
    for &method in &methods {
        let name = method.name();
        let m = matcher(method, &models, &dem)?;
        let (fix, map) = localize(
            m.as_ref(),
            &case.local,
            &dem,
            case.prior,
            100.0,
            &Search::FULL,
            &Acceptance::default(),
        )?;
        let e = (fix.x - case.truth.0).hypot(fix.y - case.truth.1);
        println!(
            "{name:>6}: found ({:.1}, {:.1}), error {e:.2} m, score {:.3}, {}, {:.1} ms",
            fix.x,
            fix.y,
            fix.score,
            if fix.accepted { "accepted" } else { "rejected" },
            fix.search_ms
        );
        if let Some(map) = map {
            fix_heatmap(&map, &fix, Some(case.truth), &format!("{name} score map"))?
                .save_png(out.join(format!("heatmap_{name}.png")))?;
        }
    }
    let cases = simulate_cases(&dem, &sim, args.count.max(1), 100.0, args.seed + 1)?;
    let md = evaluate_methods(
        &dem,
        "synthesized terrain",
        &cases,
        &simulated_description(&sim, args.count.max(1)),
        Some(&sim),
        &methods,
        &models,
        &Search::FULL,
        100.0,
        args.seed + 1,
        out,
    )?;
    println!("\n{md}");
    println!("pictures and report in {}/", out.display());
    Ok(())
}
