//! Hyperparameter search (thesis section 4.2, done there with Talos): every
//! combination, or a seeded random sample, of the list-valued fields of a
//! training config, each trained `repeats` times.
//!
//! A grid file is a training config in which any field may be a list:
//!
//! ```toml
//! repeats = 2            # runs per combination (thesis: 3)
//! sample = 0             # 0: every combination; N: a seeded sample of N
//! budget_minutes = 0     # 0: no limit; else no run starts after this
//! [model]
//! input = ["symconv", "conv"]
//! [train]
//! learning_rate = [1e-3, 1e-4]
//! ```
//!
//! (`data.train` is itself a list; give a list of lists to vary it.) Each
//! run is an ordinary run directory under `OUT/runs/`, so a killed search
//! resumes where it stopped: finished runs are read back, an interrupted one
//! resumes from its checkpoint, and the rest start fresh.

use crate::error::{Error, Result};
use crate::train::{EpochMetrics, TrainConfig, TrainOptions, train};
use marsloc_core::config::Valid;
use marsloc_core::io::write_atomic;
use marsloc_core::plot::{self, ChartStyle};
use marsloc_core::shard::Shard;
use rand::SeedableRng;
use rand::seq::SliceRandom;
use rand_chacha::ChaCha8Rng;
use std::path::{Path, PathBuf};
use std::time::Instant;

/// A parsed grid: the base config as TOML, the varied fields and the search settings.
#[derive(Debug, Clone)]
pub struct Grid {
    base: toml::Table,
    /// The varied fields: dotted path and its values.
    pub axes: Vec<(String, Vec<toml::Value>)>,
    /// Runs per combination.
    pub repeats: usize,
    /// 0 for every combination, else the size of a seeded random sample.
    pub sample: usize,
    /// Minutes after which no new run starts (0: none).
    pub budget_minutes: f64,
}

/// One run of a search and its result.
#[derive(Debug, Clone)]
pub struct TuneRun {
    /// Directory name under `runs/`.
    pub name: String,
    /// The value of each varied field, as written in TOML.
    pub values: Vec<String>,
    /// Repeat number, from 1.
    pub repeat: usize,
    /// Validation loss of the last epoch (the thesis's "final validation loss").
    pub final_val_loss: f64,
    /// Best validation loss.
    pub best_val_loss: f64,
    /// Epochs trained.
    pub epochs: usize,
    /// Training seconds.
    pub seconds: f64,
}

fn is_list_valued(path: &str, v: &toml::Value) -> bool {
    match v {
        toml::Value::Array(items) => {
            // data.train is naturally a list: only a list of lists varies it.
            path != "data.train" || items.iter().all(|i| i.is_array())
        }
        _ => false,
    }
}

fn collect_axes(prefix: &str, table: &toml::Table, out: &mut Vec<(String, Vec<toml::Value>)>) {
    for (k, v) in table {
        let path = if prefix.is_empty() {
            k.clone()
        } else {
            format!("{prefix}.{k}")
        };
        match v {
            toml::Value::Table(t) => collect_axes(&path, t, out),
            v if is_list_valued(&path, v) => {
                out.push((path, v.as_array().cloned().unwrap_or_default()))
            }
            _ => {}
        }
    }
}

fn set_path(table: &mut toml::Table, path: &str, value: toml::Value) {
    let mut parts: Vec<&str> = path.split('.').collect();
    let last = parts.pop().expect("non-empty path");
    let mut t = table;
    for p in parts {
        t = t
            .entry(p.to_string())
            .or_insert_with(|| toml::Value::Table(Default::default()))
            .as_table_mut()
            .expect("path through tables");
    }
    t.insert(last.to_string(), value);
}

impl Grid {
    /// Parses a grid file's text.
    pub fn from_toml(text: &str) -> Result<Self> {
        let mut base: toml::Table = text
            .parse()
            .map_err(|e: toml::de::Error| Error::Config(e.to_string()))?;
        let take = |t: &mut toml::Table, k: &str| t.remove(k);
        let repeats = match take(&mut base, "repeats") {
            Some(v) => v
                .as_integer()
                .filter(|&n| n >= 1)
                .ok_or_else(|| Error::Config("repeats must be an integer >= 1".into()))?
                as usize,
            None => 1,
        };
        let sample = match take(&mut base, "sample") {
            Some(v) => v
                .as_integer()
                .filter(|&n| n >= 0)
                .ok_or_else(|| Error::Config("sample must be an integer >= 0".into()))?
                as usize,
            None => 0,
        };
        let budget_minutes = match take(&mut base, "budget_minutes") {
            Some(v) => v
                .as_float()
                .or(v.as_integer().map(|i| i as f64))
                .filter(|&m| m >= 0.0)
                .ok_or_else(|| Error::Config("budget_minutes must be a number >= 0".into()))?,
            None => 0.0,
        };
        let mut axes = Vec::new();
        collect_axes("", &base, &mut axes);
        if let Some((p, _)) = axes.iter().find(|(_, v)| v.is_empty()) {
            return Err(Error::Config(format!("{p} is an empty list")));
        }
        let grid = Grid {
            base,
            axes,
            repeats,
            sample,
            budget_minutes,
        };
        // Every combination must be a valid training config; check the first now.
        grid.config_for(&vec![0; grid.axes.len()])?;
        Ok(grid)
    }

    /// All combinations as index vectors, in order (or the seeded sample).
    pub fn combinations(&self, seed: u64) -> Vec<Vec<usize>> {
        let mut all = vec![vec![]];
        for (_, values) in &self.axes {
            all = all
                .into_iter()
                .flat_map(|c: Vec<usize>| {
                    (0..values.len()).map(move |i| {
                        let mut c = c.clone();
                        c.push(i);
                        c
                    })
                })
                .collect();
        }
        if self.sample > 0 && self.sample < all.len() {
            let mut rng = ChaCha8Rng::seed_from_u64(seed);
            all.shuffle(&mut rng);
            all.truncate(self.sample);
            all.sort();
        }
        all
    }

    /// The training config of one combination.
    pub fn config_for(&self, combo: &[usize]) -> Result<Valid<TrainConfig>> {
        let mut t = self.base.clone();
        for ((path, values), &i) in self.axes.iter().zip(combo) {
            set_path(&mut t, path, values[i].clone());
        }
        let text = toml::to_string(&t).map_err(|e| Error::Config(e.to_string()))?;
        TrainConfig::from_toml(&text, None)
    }

    /// The values of a combination, as text.
    pub fn labels(&self, combo: &[usize]) -> Vec<String> {
        self.axes
            .iter()
            .zip(combo)
            .map(|((_, v), &i)| match &v[i] {
                toml::Value::String(s) => s.clone(),
                other => other.to_string(),
            })
            .collect()
    }
}

fn read_metrics(run: &Path) -> Vec<EpochMetrics> {
    let Ok(text) = std::fs::read_to_string(run.join("metrics.csv")) else {
        return Vec::new();
    };
    text.lines()
        .skip(1)
        .filter_map(|l| {
            let f: Vec<f64> = l.split(',').filter_map(|x| x.parse().ok()).collect();
            // Runs from before train_corr have 7 columns.
            (f.len() == 7 || f.len() == 8).then(|| EpochMetrics {
                epoch: f[0] as usize,
                train_loss: f[1],
                val_loss: f[2],
                val_mae_m: f[3],
                val_corr: f[4],
                pairs_per_s: f[5],
                seconds: f[6],
                train_corr: f.get(7).copied().unwrap_or(f64::NAN),
            })
        })
        .collect()
}

/// What a call of [`tune`] does.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum TuneMode {
    /// Trains this shard's runs (every run for [`Shard::WHOLE`]). A shard
    /// of several leaves `results.*` to the merge, so that shards running at
    /// once never write the same file.
    Train(Shard),
    /// Trains nothing: every run of the grid must have finished (written by
    /// the shards of one search); writes the results one unsharded search
    /// writes.
    Merge,
}

/// How a search ended.
#[derive(Debug, Clone)]
pub struct TuneOutcome {
    /// Finished runs of this call's share, in grid order.
    pub runs: Vec<TuneRun>,
    /// Runs not started because the budget ran out.
    pub skipped: usize,
    /// Runs read back from an earlier call instead of trained.
    pub reused: usize,
}

/// Runs a search into `out` (resumable), or this shard's share of it, or
/// merges the shards' runs ([`TuneMode`]); `progress` is told of each run.
///
/// A shard's share is a contiguous range of the grid's runs (combinations
/// in order, each repeated), each trained into its own `runs/NNN-rR`, so
/// shards never touch each other's files.
pub fn tune(
    grid: &Grid,
    out: &Path,
    seed: u64,
    opts: &TrainOptions,
    mode: TuneMode,
    mut progress: impl FnMut(&str),
) -> Result<TuneOutcome> {
    let runs_dir = out.join("runs");
    let started = Instant::now();
    let combos = grid.combinations(seed);
    let total = combos.len() * grid.repeats;
    let share = match mode {
        TuneMode::Train(shard) => shard.range(total),
        TuneMode::Merge => 0..total,
    };
    if share.is_empty() {
        return Err(Error::Core(marsloc_core::Error::invalid(format!(
            "the grid has {total} runs, so this shard would train none: use at most {total} shards"
        ))));
    }
    let name_of = |n: usize| format!("{:03}-r{}", n / grid.repeats + 1, n % grid.repeats + 1);
    if mode == TuneMode::Merge {
        let unfinished: Vec<String> = (0..total)
            .map(name_of)
            .filter(|name| !runs_dir.join(name).join("model/model.toml").exists())
            .collect();
        if !unfinished.is_empty() {
            return Err(Error::Core(marsloc_core::Error::invalid(format!(
                "{}: runs {} of {total} have not finished (their shards have not run, or failed); \
                 run those shards again, then merge",
                out.display(),
                unfinished.join(", ")
            ))));
        }
    }
    std::fs::create_dir_all(&runs_dir).map_err(|e| Error::io(&runs_dir, e))?;
    let mut runs = Vec::new();
    let (mut skipped, mut reused) = (0, 0);
    let mut n = 0;
    for combo in combos.iter() {
        for repeat in 1..=grid.repeats {
            n += 1;
            if !share.contains(&(n - 1)) {
                continue;
            }
            let name = name_of(n - 1);
            let dir: PathBuf = runs_dir.join(&name);
            let labels = grid.labels(combo);
            let finished = dir.join("model").join("model.toml").exists();
            if !finished {
                if grid.budget_minutes > 0.0
                    && started.elapsed().as_secs_f64() > 60.0 * grid.budget_minutes
                {
                    skipped += 1;
                    continue;
                }
                let mut cfg = grid.config_for(combo)?.into_inner();
                cfg.seed = cfg.seed.wrapping_add(1000 * repeat as u64);
                let cfg = Valid::new(cfg)?;
                let resume = dir.join("checkpoint.json").exists();
                progress(&format!(
                    "[{n}/{total}] {name}: {}{}",
                    grid.axes
                        .iter()
                        .zip(&labels)
                        .map(|((p, _), v)| format!("{p}={v}"))
                        .collect::<Vec<_>>()
                        .join(" "),
                    if resume { " (resuming)" } else { "" }
                ));
                let o = TrainOptions {
                    resume,
                    ..opts.clone()
                };
                let outcome = train(&cfg, &dir, &o)
                    .map_err(|e| Error::Training(format!("run {name}: {e}")))?;
                if outcome.interrupted {
                    return Err(Error::Training(format!(
                        "interrupted during run {name}; run the same command again to resume"
                    )));
                }
            } else {
                reused += 1;
            }
            let m = read_metrics(&dir);
            let last = m
                .last()
                .ok_or_else(|| Error::Training(format!("run {name} has no metrics")))?;
            runs.push(TuneRun {
                name,
                values: labels,
                repeat,
                final_val_loss: last.val_loss,
                best_val_loss: m.iter().map(|e| e.val_loss).fold(f64::INFINITY, f64::min),
                epochs: m.len(),
                seconds: m.iter().map(|e| e.seconds).sum(),
            });
        }
    }
    if !matches!(mode, TuneMode::Train(s) if !s.is_whole()) {
        write_results(grid, out, &runs)?;
    }
    Ok(TuneOutcome {
        runs,
        skipped,
        reused,
    })
}

/// Writes `results.csv`, `results.md` and one `boxplot_<field>.png` per varied field.
pub fn write_results(grid: &Grid, out: &Path, runs: &[TuneRun]) -> Result<()> {
    let names: Vec<&str> = grid.axes.iter().map(|(p, _)| p.as_str()).collect();
    let mut csv = format!(
        "run,{},repeat,final_val_loss,best_val_loss,epochs,seconds\n",
        names.join(",")
    );
    let mut md = format!(
        "| run | {} | repeat | final val loss | best val loss | epochs | seconds |\n|---|{}---|---|---|---|---|\n",
        names.join(" | "),
        "---|".repeat(names.len())
    );
    for r in runs {
        csv += &format!(
            "{},{},{},{:.6},{:.6},{},{:.1}\n",
            r.name,
            r.values
                .iter()
                .map(|v| v.replace(',', ";"))
                .collect::<Vec<_>>()
                .join(","),
            r.repeat,
            r.final_val_loss,
            r.best_val_loss,
            r.epochs,
            r.seconds
        );
        md += &format!(
            "| {} | {} | {} | {:.4} | {:.4} | {} | {:.0} |\n",
            r.name,
            r.values.join(" | "),
            r.repeat,
            r.final_val_loss,
            r.best_val_loss,
            r.epochs,
            r.seconds
        );
    }
    write_atomic(out.join("results.csv"), csv.as_bytes())?;
    write_atomic(out.join("results.md"), md.as_bytes())?;
    for (k, (path, values)) in grid.axes.iter().enumerate() {
        let groups: Vec<(String, Vec<f64>)> = values
            .iter()
            .enumerate()
            .map(|(i, _)| {
                let label = grid.labels(&{
                    let mut c = vec![0; grid.axes.len()];
                    c[k] = i;
                    c
                })[k]
                    .clone();
                let vals = runs
                    .iter()
                    .filter(|r| r.values[k] == label)
                    .map(|r| r.final_val_loss)
                    .collect();
                (label, vals)
            })
            .collect();
        let style = ChartStyle::new(
            format!("final validation loss by {path}"),
            path.as_str(),
            "final validation loss",
        );
        let img = plot::boxplot(&style, &groups)?;
        plot::save(
            &img,
            out.join(format!("boxplot_{}.png", path.replace('.', "_"))),
        )?;
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn grids_expand_and_sample() {
        let g = Grid::from_toml(
            "repeats = 2\n[model]\ninput = [\"symconv\", \"conv\"]\n[train]\nlearning_rate = [1e-3, 1e-4, 1e-5]\n[data]\ntrain = [\"synth:1\"]\n",
        )
        .unwrap();
        assert_eq!(g.repeats, 2);
        assert_eq!(g.axes.len(), 2, "{:?}", g.axes);
        let c = g.combinations(0);
        assert_eq!(c.len(), 6);
        let cfg = g.config_for(&c[5]).unwrap();
        assert_eq!(cfg.train.learning_rate, 1e-5);
        let labels = g.labels(&c[5]);
        assert_eq!(labels[0], "conv");
        assert_eq!(labels[1].parse::<f64>().unwrap(), 1e-5);
        let sampled = Grid {
            sample: 4,
            ..g.clone()
        }
        .combinations(3);
        assert_eq!(sampled.len(), 4);
        assert_eq!(sampled, Grid { sample: 4, ..g }.combinations(3));
        let e = Grid::from_toml("[model]\nalpha = [0.6]\n")
            .unwrap_err()
            .to_string();
        assert!(e.contains("alpha"), "{e}");
    }
}
