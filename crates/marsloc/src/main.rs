//! `marsloc`: global localization for planetary rovers, from the command line.
//!
//! Each verb lives in its own module under `commands`; this file only parses
//! the command line and turns errors into one line on stderr and exit code 1
//! (clap uses 2 for usage errors).

mod commands;

use clap::{Parser, Subcommand};

/// Tells a planetary rover where it is by matching its local elevation map
/// against an orbital DEM.
#[derive(Debug, Parser)]
#[command(
    name = "marsloc",
    version,
    about,
    long_about = None,
    propagate_version = true,
    after_help = "Exit codes: 0 success; 1 error (one line on stderr naming the file or flag); \
                  2 usage error; 130 interrupted (Ctrl-C or SIGTERM: partial outputs are removed, \
                  train checkpoints first, and tune resumes from its runs' checkpoints)."
)]
struct Cli {
    /// Worker threads for every verb (default: all cores; `resources`: 1,
    /// the thesis's one core). Given before or after the verb.
    #[arg(long, global = true, value_name = "N")]
    threads: Option<usize>,
    #[command(subcommand)]
    command: Command,
}

#[derive(Debug, Subcommand)]
enum Command {
    /// The main job on embedded defaults: synthesize terrain, simulate a rover, localize it, report.
    Demo(commands::demo::DemoArgs),
    /// Find the rover on the orbital map from its local map and a prior position.
    Localize(commands::localize::LocalizeArgs),
    /// Precompute the global branch's embedding of every candidate of an orbital map.
    Embed(commands::embed::EmbedArgs),
    /// Localize many simulated local maps per method; errors, plots and a report.
    Evaluate(commands::evaluate::EvaluateArgs),
    /// Inspect, convert and picture DEMs and point clouds.
    #[command(subcommand)]
    Dem(commands::dem::DemCommand),
    /// Synthesize terrain, simulate occlusion and rover traverses.
    #[command(subcommand)]
    Sim(commands::sim::SimCommand),
    /// Preview and export training pairs.
    #[command(subcommand)]
    Dataset(commands::dataset::DatasetCommand),
    /// Train the Siamese network (thesis chapter 3), or the dense matcher with a config holding kind = "dense", into a run directory.
    Train(commands::train::TrainArgs),
    /// Predict the distance between a local map and a global patch with a trained model.
    Predict(commands::train::PredictArgs),
    /// How often a Siamese model predicts a shifted orbital patch farther than the aligned one, on a DEM.
    Rank(commands::train::RankArgs),
    /// Choose a trained model's acceptance on simulated fixes of terrain it never saw (dense: its confidence threshold; Siamese: the largest predicted distance it accepts and, where that lets more through, the lowest distinctiveness).
    Calibrate(commands::train::CalibrateArgs),
    /// Re-encode a trained model's weights (f16, bf16, int8 with per-channel scales) for a rover.
    Export(commands::train::ExportArgs),
    /// Hyperparameter search over list-valued fields of a training config (thesis 4.2).
    Tune(commands::tune::TuneArgs),
    /// Parameters, model size and latency by width and layer size (thesis Tables 4.1-4.3).
    Resources(commands::tune::ResourcesArgs),
}

/// `cmd` and every subcommand below it taking negative numbers as values
/// (`--min-score -1`, `--prior -5,3`), not as unknown flags.
fn negative_numbers(cmd: clap::Command) -> clap::Command {
    cmd.allow_negative_numbers(true)
        .mut_subcommands(negative_numbers)
}

/// Gives SIGPIPE its default action back (Rust's runtime ignores it), so
/// that `marsloc ... --json | head` ends quietly when the reader closes the
/// pipe, as a Unix filter does, instead of panicking in `println!`.
#[cfg(unix)]
fn default_sigpipe() {
    // SAFETY: `signal` is called once, at the start of `main`, before any
    // other thread exists, with a valid signal number and the default
    // disposition: nothing can race it, no handler runs Rust code, and no
    // invariant of the standard library depends on SIGPIPE being ignored
    // (writes to a closed pipe then end the process instead of returning
    // EPIPE; marsloc opens no sockets, and files are unaffected).
    unsafe {
        libc::signal(libc::SIGPIPE, libc::SIG_DFL);
    }
}

#[cfg(not(unix))]
fn default_sigpipe() {}

fn main() {
    use clap::{CommandFactory, FromArgMatches};
    default_sigpipe();
    let matches = negative_numbers(Cli::command()).get_matches();
    let cli = Cli::from_arg_matches(&matches).unwrap_or_else(|e| e.exit());
    if matches!(cli.command, Command::Train(_) | Command::Tune(_)) {
        // SAFETY: no other thread exists yet: parsing starts none, and the
        // interrupt handler and the worker pool start below.
        unsafe { marsloc_nn::allocator::keep_freed_memory() };
    }
    commands::interrupt::install();
    let threads = cli.threads;
    let result = match cli.command {
        Command::Resources(args) => commands::tune::run_resources(args, threads),
        command => commands::set_threads(threads).and_then(|()| run(command)),
    };
    if let Err(e) = result {
        // What a failed verb had begun goes too: temporary files are
        // already gone with their writers, a new output directory still
        // empty is removed.
        marsloc_core::io::remove_partial_outputs();
        eprintln!("error: {}", commands::one_line(&e));
        std::process::exit(1);
    }
}

/// Runs one verb (all but `resources`, which sets its own thread count).
fn run(command: Command) -> anyhow::Result<()> {
    match command {
        Command::Demo(args) => commands::demo::run_demo(args),
        Command::Localize(args) => commands::localize::run_localize(args),
        Command::Evaluate(args) => commands::evaluate::run_evaluate(args),
        Command::Embed(args) => commands::embed::run_embed(args),
        Command::Dem(cmd) => commands::dem::run(cmd),
        Command::Sim(cmd) => commands::sim::run(cmd),
        Command::Dataset(cmd) => commands::dataset::run(cmd),
        Command::Train(args) => commands::train::run_train(args),
        Command::Predict(args) => commands::train::run_predict(args),
        Command::Rank(args) => commands::train::run_rank(args),
        Command::Calibrate(args) => commands::train::run_calibrate(args),
        Command::Export(args) => commands::train::run_export(args),
        Command::Tune(args) => commands::tune::run_tune(args),
        Command::Resources(args) => commands::tune::run_resources(args, None),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use clap::CommandFactory;

    /// The marsloc command lines of `examples/`: each Kubernetes job's
    /// `command:` list, and every `marsloc ...` a comment tells the user to
    /// run (the merge steps, inside `--wrap "..."` or alone).
    fn example_commands() -> Vec<(String, Vec<String>)> {
        let root = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../../examples");
        let mut out = Vec::new();
        for sub in ["kubernetes", "slurm"] {
            let mut files: Vec<_> = std::fs::read_dir(root.join(sub))
                .unwrap()
                .map(|e| e.unwrap().path())
                .collect();
            files.sort();
            for path in files {
                let text = std::fs::read_to_string(&path).unwrap();
                let name = path.file_name().unwrap().to_string_lossy().to_string();
                let mut list: Option<Vec<String>> = None;
                for line in text.lines() {
                    let t = line.trim();
                    if let Some(items) = list.as_mut() {
                        match t.strip_prefix("- ") {
                            Some(item) => items.push(item.to_string()),
                            None => out.push((name.clone(), list.take().unwrap())),
                        }
                    } else if t == "command:" {
                        list = Some(Vec::new());
                    }
                    if let Some(c) = t.strip_prefix('#') {
                        let c = c.split("--wrap \"").nth(1).unwrap_or(c).trim();
                        if c.starts_with("marsloc ") {
                            let c = c.split("  #").next().unwrap().trim_end_matches('"');
                            out.push((
                                name.clone(),
                                c.split_whitespace().map(String::from).collect(),
                            ));
                        }
                    }
                }
            }
        }
        out
    }

    #[test]
    fn every_example_command_line_parses() {
        let commands = example_commands();
        for job in ["embed-job.yaml", "tune-job.yaml", "evaluate-job.yaml"] {
            assert!(
                commands.iter().filter(|(f, _)| f == job).count() >= 2,
                "{job}: its job and its merge step"
            );
        }
        for (file, args) in commands {
            negative_numbers(Cli::command())
                .try_get_matches_from(&args)
                .unwrap_or_else(|e| panic!("{file}: {args:?}: {e}"));
        }
    }
}
