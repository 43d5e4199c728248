//! The `marsloc` verbs.

pub mod dataset;
pub mod dem;
pub mod demo;
pub mod embed;
pub mod evaluate;
pub mod localize;
pub mod methods;
pub mod sim;
pub mod train;
pub mod traverse;
pub mod tune;

/// An error and its causes on one line, without repeating a cause the
/// message already contains.
pub fn one_line(e: &anyhow::Error) -> String {
    let mut out = e.to_string();
    for cause in e.chain().skip(1) {
        let c = cause.to_string();
        if !out.contains(&c) {
            out.push_str(": ");
            out.push_str(&c);
        }
    }
    out.replace('\n', " ")
}

/// Ctrl-C and SIGTERM, one handler for every verb. A verb that stops
/// cleanly by itself (`train`, `tune`: a checkpoint after the current step)
/// asks for [`interrupt::flag`]; the first interrupt then only sets it. In
/// every other case, and at a second interrupt, the partial outputs are
/// removed ([`marsloc_core::io::remove_partial_outputs`]) and the process
/// exits with code 130.
pub mod interrupt {
    use std::sync::Arc;
    use std::sync::LazyLock;
    use std::sync::atomic::{AtomicBool, Ordering};

    static FLAG: LazyLock<Arc<AtomicBool>> = LazyLock::new(|| Arc::new(AtomicBool::new(false)));
    static POLLED: AtomicBool = AtomicBool::new(false);

    /// Installs the handler (once, from `main`).
    pub fn install() {
        let _ = ctrlc::set_handler(|| {
            if POLLED.load(Ordering::SeqCst) && !FLAG.swap(true, Ordering::SeqCst) {
                eprintln!(
                    "\ninterrupt: finishing the step and saving a checkpoint (Ctrl-C again to quit now)"
                );
                return;
            }
            marsloc_core::io::remove_partial_outputs();
            std::process::exit(130);
        });
    }

    /// The flag the first interrupt sets, for a verb that checks it and
    /// stops cleanly; from this call on, an interrupt no longer exits at once.
    pub fn flag() -> Arc<AtomicBool> {
        POLLED.store(true, Ordering::SeqCst);
        FLAG.clone()
    }
}

/// Sets the worker thread count of the global rayon pool (the matchers,
/// pair generation and burn-flex) from `--threads`; `None` leaves rayon's
/// default (all cores, or `RAYON_NUM_THREADS`).
pub fn set_threads(threads: Option<usize>) -> anyhow::Result<()> {
    use anyhow::{Context, bail};
    if let Some(n) = threads {
        if n == 0 {
            bail!("--threads must be at least 1");
        }
        rayon::ThreadPoolBuilder::new()
            .num_threads(n)
            .build_global()
            .context("cannot set the thread count")?;
    }
    Ok(())
}

/// An output path given as `-o/--output` or, the old spelling kept for one
/// release, as a second positional argument.
#[derive(Debug, clap::Args)]
pub struct OutputArg {
    /// The file to write.
    #[arg(
        short,
        long = "output",
        value_name = "OUT",
        required_unless_present = "output_positional"
    )]
    output: Option<std::path::PathBuf>,
    /// The old spelling: OUT after the input.
    #[arg(hide = true, value_name = "OUT", conflicts_with = "output")]
    output_positional: Option<std::path::PathBuf>,
}

impl OutputArg {
    /// The path, however it was given (clap requires one).
    pub fn path(self) -> std::path::PathBuf {
        self.output
            .or(self.output_positional)
            .expect("clap requires -o/--output or OUT")
    }
}

/// A config read from a TOML file, or its defaults when no file is given;
/// errors name the file.
pub fn read_toml_or_default<T: serde::de::DeserializeOwned + Default>(
    path: Option<&std::path::Path>,
) -> anyhow::Result<T> {
    use anyhow::Context;
    match path {
        Some(p) => {
            let text = std::fs::read_to_string(p).with_context(|| format!("{}", p.display()))?;
            toml::from_str(&text).with_context(|| format!("{}", p.display()))
        }
        None => Ok(T::default()),
    }
}
