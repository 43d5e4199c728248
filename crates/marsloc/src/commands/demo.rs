//! `marsloc demo`: the main job on embedded defaults. Synthesize terrain,
//! simulate a rover, localize it with every method (the shipped networks
//! are built into the binary), picture the score maps and the fixes on the
//! terrain, and evaluate.
//!
//! The thesis network scores each candidate with a forward pass of both
//! branches (10,000 of them for a full search, about 15 s), so the demo
//! gives it the coarse-to-fine search for its one fix and leaves it out of
//! the evaluation; `marsloc evaluate --methods nn` runs it in full. Every
//! stage prints a line, and the evaluation a progress bar.

use super::evaluate::evaluate_methods;
use super::methods::{Method, Models, matcher};
use anyhow::{Context, Result};
use clap::Args;
use marsloc_core::eval::simulate_cases;
use marsloc_core::eval::simulated_description;
use marsloc_core::io::write_atomic;
use marsloc_core::localize::Fix;
use marsloc_core::localize::{Acceptance, localize};
use marsloc_core::model::{CONFIG_FILE, WEIGHTS_FILE};
use marsloc_core::plot::fix_heatmap;
use marsloc_core::render::{
    Mark, Overlay, RenderOptions, draw_marks, draw_overlays, render_dem_placed,
};
use marsloc_core::search::{DEFAULT_COARSE_STEP, Search, Strategy};
use marsloc_core::sim::pairs::SimConfig;
use marsloc_core::sim::terrain::{TerrainConfig, synthesize};
use marsloc_core::window::window_at_world;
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
    /// Local maps to evaluate after the single fix (every method but the
    /// thesis network, which `marsloc evaluate --methods nn` evaluates).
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

/// The search window's side in the demo, metres.
const WINDOW_M: f64 = 100.0;

/// Colours of the methods' marks and rings, in the order they run.
const METHOD_COLOURS: [[u8; 3]; 4] = [[228, 26, 28], [152, 78, 163], [55, 126, 184], [77, 175, 74]];

/// One method's fix of the demo's rover.
struct DemoFix {
    method: Method,
    fix: Fix,
    search: Search,
    error_m: f64,
    heatmap: Option<String>,
}

/// The search the demo gives `method`: every cell, but coarse-to-fine
/// for the thesis network (see the module doc).
fn demo_search(method: Method) -> Search {
    match method {
        Method::Nn => Search::new(Strategy::CoarseToFine {
            step_cells: DEFAULT_COARSE_STEP,
        }),
        _ => Search::FULL,
    }
}

/// `marsloc demo`.
pub fn run_demo(args: DemoArgs) -> Result<()> {
    let out = &args.output;
    let started = std::time::Instant::now();
    let stage = |what: String| eprintln!("[{:5.1} s] {what}", started.elapsed().as_secs_f64());
    std::fs::create_dir_all(out).with_context(|| format!("{}", out.display()))?;
    stage(format!(
        "synthesizing 600 x 600 m of Mars-like terrain (seed {})",
        args.seed
    ));
    let dem = synthesize(&TerrainConfig {
        width: 600,
        height: 600,
        seed: args.seed,
        ..TerrainConfig::default()
    })?;
    stage("simulating the rover's local map and a drifted prior".into());
    let sim = SimConfig::default();
    let case = simulate_cases(&dem, &sim, 1, WINDOW_M, args.seed)?.remove(0);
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
    let mut fixes = Vec::new();
    for &method in &methods {
        let name = method.name();
        let search = demo_search(method);
        stage(format!(
            "localizing with {name} ({} search of the {WINDOW_M:.0} m window)",
            search.describe()
        ));
        let m = matcher(method, &models, &dem)?;
        let (fix, map) = localize(
            m.as_ref(),
            &case.local,
            &dem,
            case.prior,
            WINDOW_M,
            &search,
            &Acceptance::default(),
        )?;
        let error_m = (fix.x - case.truth.0).hypot(fix.y - case.truth.1);
        println!(
            "{name:>6}: found ({:.1}, {:.1}), error {error_m:.2} m, score {:.3}, {}, {:.1} ms",
            fix.x,
            fix.y,
            fix.score,
            if fix.accepted { "accepted" } else { "rejected" },
            fix.search_ms
        );
        let heatmap = match map {
            Some(map) => {
                let file = format!("heatmap_{name}.png");
                fix_heatmap(&map, &fix, Some(case.truth), &format!("{name} score map"))?
                    .save_png(out.join(&file))?;
                Some(file)
            }
            None => None,
        };
        fixes.push(DemoFix {
            method,
            fix,
            search,
            error_m,
            heatmap,
        });
    }
    stage("drawing the rover, the prior and every fix on terrain.png and window.png".into());
    let marks = fix_marks(&case.truth, &case.prior, &fixes);
    fix_picture(
        &dem,
        "synthesized terrain: the rover, its prior and the fixes",
        400,
        &case.prior,
        &marks,
        &out.join("terrain.png"),
    )?;
    // The window and the rover's map around it, enlarged.
    let side = (WINDOW_M + 40.0).round() as usize;
    let around = window_at_world(&dem, case.prior.0, case.prior.1, side, side)?;
    fix_picture(
        &around,
        &format!("the {WINDOW_M:.0} m search window around the prior"),
        560,
        &case.prior,
        &marks,
        &out.join("window.png"),
    )?;
    let evaluated: Vec<Method> = methods
        .iter()
        .copied()
        .filter(|&m| m != Method::Nn)
        .collect();
    let count = args.count.max(1);
    stage(format!(
        "evaluating {} on {count} more local maps",
        evaluated
            .iter()
            .map(|m| m.name())
            .collect::<Vec<_>>()
            .join(", ")
    ));
    let cases = simulate_cases(&dem, &sim, count, WINDOW_M, args.seed + 1)?;
    let md = evaluate_methods(
        &dem,
        "synthesized terrain",
        &cases,
        &simulated_description(&sim, count),
        Some(&sim),
        &evaluated,
        &models,
        &Search::FULL,
        &Acceptance::default(),
        WINDOW_M,
        args.seed + 1,
        marsloc_core::shard::Shard::WHOLE,
        out,
    )?;
    let report = demo_report(
        &case.truth,
        &case.prior,
        &fixes,
        &md,
        methods.contains(&Method::Nn),
    );
    write_atomic(out.join("report.md"), report.as_bytes())?;
    println!("\n{md}");
    stage(format!(
        "done: pictures and report.md in {}/",
        out.display()
    ));
    Ok(())
}

/// The rover's true position, the prior and each method's fix as marks.
fn fix_marks(truth: &(f64, f64), prior: &(f64, f64), fixes: &[DemoFix]) -> Vec<Mark> {
    let mut marks = vec![
        Mark {
            x: truth.0,
            y: truth.1,
            radius: 4,
            color: [255, 255, 255],
            label: "rover (true)".into(),
        },
        Mark {
            x: prior.0,
            y: prior.1,
            radius: 6,
            color: [255, 165, 0],
            label: format!("prior, {WINDOW_M:.0} m window"),
        },
    ];
    for (k, f) in fixes.iter().enumerate() {
        marks.push(Mark {
            x: f.fix.x,
            y: f.fix.y,
            radius: 8 + 3 * k as u32,
            color: METHOD_COLOURS[k % METHOD_COLOURS.len()],
            label: format!(
                "{} fix, {:.1} m off{}",
                f.method.name(),
                f.error_m,
                if f.fix.accepted { "" } else { " (rejected)" }
            ),
        });
    }
    marks
}

/// `map` in shaded relief (enlarged to at least `min_px`) with the search
/// window around `prior` and `marks`.
fn fix_picture(
    map: &marsloc_core::Raster,
    title: &str,
    min_px: usize,
    prior: &(f64, f64),
    marks: &[Mark],
    path: &Path,
) -> Result<()> {
    let (mut img, place) = render_dem_placed(
        map,
        &RenderOptions {
            title: title.into(),
            min_size_px: min_px,
            ..Default::default()
        },
    )?;
    draw_overlays(
        &mut img,
        &place,
        &[Overlay::square(*prior, WINDOW_M / 2.0, [255, 165, 0], 1)],
    )?;
    draw_marks(&mut img, &place, marks)?;
    img.save_png(path)?;
    Ok(())
}

/// `report.md`: the single fix with its pictures, then the evaluation.
fn demo_report(
    truth: &(f64, f64),
    prior: &(f64, f64),
    fixes: &[DemoFix],
    evaluation: &str,
    nn_left_out: bool,
) -> String {
    let mut md = String::from("# marsloc demo\n\n## One fix\n\n");
    md += &format!(
        "The rover is at ({:.1}, {:.1}); its prior is ({:.1}, {:.1}), {:.1} m off. \
         Each method searches the {WINDOW_M:.0} m window around the prior.\n\n",
        truth.0,
        truth.1,
        prior.0,
        prior.1,
        (truth.0 - prior.0).hypot(truth.1 - prior.1)
    );
    md += "![the terrain with the rover, the prior and each fix](terrain.png)\n\n![the search window enlarged](window.png)\n\n";
    md += "| method | search | found | error (m) | score | decision | ms | score map |\n|---|---|---|---|---|---|---|---|\n";
    for f in fixes {
        let decision = match &f.fix.reason {
            None => "accepted".to_string(),
            Some(r) => format!("rejected: {r}"),
        };
        md += &format!(
            "| {} | {} | ({:.1}, {:.1}) | {:.2} | {:.3} | {decision} | {:.1} | {} |\n",
            f.method.name(),
            f.search.describe(),
            f.fix.x,
            f.fix.y,
            f.error_m,
            f.fix.score,
            f.fix.search_ms,
            f.heatmap
                .as_ref()
                .map_or("(coarse search: no full map)".to_string(), |h| format!(
                    "[{h}]({h})"
                )),
        );
    }
    if nn_left_out {
        md += "\nThe thesis network (nn) runs a forward pass per candidate, so it gets the coarse-to-fine \
               search here and is left out of the evaluation below; \
               `marsloc evaluate --methods nn --count N` evaluates it with the full search.\n";
    }
    md += "\n";
    // The evaluation's own report, one heading level down.
    for line in evaluation.lines() {
        if line.starts_with('#') {
            md.push('#');
        }
        md += line;
        md.push('\n');
    }
    md
}
