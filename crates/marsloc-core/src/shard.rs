//! Splitting ground-segment work over the array jobs of a cluster
//! scheduler research groups already run (a Slurm job array, a Kubernetes
//! indexed job), instead of a scheduler of our own.
//!
//! A verb that takes `--shard I/N` does the `I`-th of `N` equal parts of
//! its work and writes a part file; a merge step assembles the parts into
//! what one unsharded run writes. Without the flag the shard comes from the
//! scheduler's environment ([`Shard::resolve`]).

use crate::error::{Error, Result};
use std::ops::Range;

/// The `index`-th (from 0) of `count` parts of a job.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Shard {
    /// Which part, `0..count`.
    pub index: usize,
    /// How many parts.
    pub count: usize,
}

/// Most shards a job may be split into.
pub const MAX_SHARDS: usize = 100_000;

impl Shard {
    /// The whole job, unsplit.
    pub const WHOLE: Shard = Shard { index: 0, count: 1 };

    /// Parses `I/N` (`0 <= I < N`); the error names `--shard`.
    pub fn parse(text: &str) -> Result<Self> {
        let bad = || {
            Error::invalid(format!(
                "--shard {text:?}: give I/N, the I-th (from 0) of N parts, e.g. 0/4"
            ))
        };
        let (i, n) = text.split_once('/').ok_or_else(bad)?;
        let index: usize = i.trim().parse().map_err(|_| bad())?;
        let count: usize = n.trim().parse().map_err(|_| bad())?;
        Self::new(index, count).map_err(|e| Error::invalid(format!("--shard {text:?}: {e}")))
    }

    /// Checks `index < count <= MAX_SHARDS`.
    pub fn new(index: usize, count: usize) -> Result<Self> {
        if count == 0 || count > MAX_SHARDS {
            return Err(Error::invalid(format!(
                "the shard count must be 1..{MAX_SHARDS}, not {count}"
            )));
        }
        if index >= count {
            return Err(Error::invalid(format!(
                "shard index {index} is not below the count {count} (indices start at 0)"
            )));
        }
        Ok(Self { index, count })
    }

    /// The shard a verb runs as: `given` (`--shard`) when present, else
    /// the scheduler's, else [`Shard::WHOLE`]. With the shard, a sentence
    /// saying where it came from.
    ///
    /// - Slurm job array: `SLURM_ARRAY_TASK_ID` less `SLURM_ARRAY_TASK_MIN`
    ///   (so `--array=1-8` works as well as `0-7`), of
    ///   `SLURM_ARRAY_TASK_COUNT`.
    /// - Kubernetes indexed job: `JOB_COMPLETION_INDEX`, of `count`
    ///   (`--shards`, the job's completions: Kubernetes does not export it).
    pub fn resolve(given: Option<&str>, count: Option<usize>) -> Result<(Self, Option<String>)> {
        Self::resolve_with(given, count, |k| std::env::var(k).ok())
    }

    /// [`Shard::resolve`] with the environment as a function (for tests).
    pub fn resolve_with(
        given: Option<&str>,
        count: Option<usize>,
        env: impl Fn(&str) -> Option<String>,
    ) -> Result<(Self, Option<String>)> {
        if let Some(text) = given {
            let s = Self::parse(text)?;
            if count.is_some_and(|c| c != s.count) {
                return Err(Error::invalid(format!(
                    "--shard {text} and --shards {} disagree on the count",
                    count.unwrap_or(0)
                )));
            }
            return Ok((s, None));
        }
        let number = |name: &str| -> Result<Option<usize>> {
            env(name)
                .map(|v| {
                    v.trim()
                        .parse::<usize>()
                        .map_err(|_| Error::invalid(format!("{name}={v:?} is not a whole number")))
                })
                .transpose()
        };
        if let Some(id) = number("SLURM_ARRAY_TASK_ID")? {
            let min = number("SLURM_ARRAY_TASK_MIN")?.unwrap_or(0);
            let n = match (count, number("SLURM_ARRAY_TASK_COUNT")?) {
                (Some(c), _) | (None, Some(c)) => c,
                (None, None) => {
                    return Err(Error::invalid(
                        "SLURM_ARRAY_TASK_ID is set but SLURM_ARRAY_TASK_COUNT is not: pass --shards N",
                    ));
                }
            };
            let index = id.checked_sub(min).ok_or_else(|| {
                Error::invalid(format!(
                    "SLURM_ARRAY_TASK_ID {id} is below SLURM_ARRAY_TASK_MIN {min}"
                ))
            })?;
            let s = Self::new(index, n)
                .map_err(|e| Error::invalid(format!("the Slurm array task: {e}")))?;
            return Ok((
                s,
                Some(format!(
                    "shard {}/{} from the Slurm array (SLURM_ARRAY_TASK_ID {id})",
                    s.index, s.count
                )),
            ));
        }
        if let Some(index) = number("JOB_COMPLETION_INDEX")? {
            let n = count.ok_or_else(|| {
                Error::invalid(
                    "JOB_COMPLETION_INDEX is set (a Kubernetes indexed job) but not the shard count: \
                     pass --shards N, the job's completions",
                )
            })?;
            let s = Self::new(index, n)
                .map_err(|e| Error::invalid(format!("the Kubernetes job index: {e}")))?;
            return Ok((
                s,
                Some(format!(
                    "shard {}/{} from the Kubernetes indexed job (JOB_COMPLETION_INDEX)",
                    s.index, s.count
                )),
            ));
        }
        match count {
            Some(n) if n > 1 => Err(Error::invalid(
                "--shards N needs --shard I/N, a Slurm array or a Kubernetes indexed job to say which shard",
            )),
            _ => Ok((Self::WHOLE, None)),
        }
    }

    /// True for the unsplit job.
    pub fn is_whole(&self) -> bool {
        self.count == 1
    }

    /// This shard's items of `total`: contiguous, the first `total % count`
    /// shards one longer, so the parts cover `0..total` in order.
    pub fn range(&self, total: usize) -> Range<usize> {
        let (q, r) = (total / self.count, total % self.count);
        let start = self.index * q + self.index.min(r);
        let len = q + usize::from(self.index < r);
        start..start + len
    }

    /// The part file's name: `{stem}-I-of-N.json`.
    pub fn part_name(&self, stem: &str) -> String {
        format!("{stem}-{}-of-{}.json", self.index, self.count)
    }

    /// The part file of a binary output `file` (a cache): beside it, named
    /// `{file name}.part-I-of-N`.
    pub fn part_path(&self, file: &std::path::Path) -> std::path::PathBuf {
        let mut name = file.file_name().unwrap_or_default().to_os_string();
        name.push(format!(".part-{}-of-{}", self.index, self.count));
        file.with_file_name(name)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn parts_cover_the_items_in_order_once() {
        for total in [0, 1, 5, 100, 101] {
            for count in [1, 2, 3, 7, 200] {
                let mut next = 0;
                for index in 0..count {
                    let r = Shard { index, count }.range(total);
                    assert_eq!(r.start, next, "total {total} count {count}");
                    assert!(r.len() <= total / count + 1);
                    next = r.end;
                }
                assert_eq!(next, total);
            }
        }
    }

    #[test]
    fn the_shard_comes_from_the_flag_then_the_scheduler() {
        let none = |_: &str| None;
        assert_eq!(
            Shard::resolve_with(None, None, none).unwrap().0,
            Shard::WHOLE
        );
        assert_eq!(
            Shard::resolve_with(Some("2/5"), None, none).unwrap().0,
            Shard { index: 2, count: 5 }
        );
        for bad in ["5/5", "x/2", "1", "0/0", "-1/3"] {
            let e = Shard::resolve_with(Some(bad), None, none).unwrap_err();
            assert!(e.to_string().contains("--shard"), "{bad}: {e}");
        }
        let slurm = |k: &str| match k {
            "SLURM_ARRAY_TASK_ID" => Some("3".to_string()),
            "SLURM_ARRAY_TASK_MIN" => Some("1".to_string()),
            "SLURM_ARRAY_TASK_COUNT" => Some("4".to_string()),
            _ => None,
        };
        let (s, said) = Shard::resolve_with(None, None, slurm).unwrap();
        assert_eq!(s, Shard { index: 2, count: 4 });
        assert!(said.unwrap().contains("Slurm"));
        // The flag wins over the environment.
        assert_eq!(
            Shard::resolve_with(Some("0/1"), None, slurm).unwrap().0,
            Shard::WHOLE
        );
        let k8s = |k: &str| (k == "JOB_COMPLETION_INDEX").then(|| "6".to_string());
        assert_eq!(
            Shard::resolve_with(None, Some(8), k8s).unwrap().0,
            Shard { index: 6, count: 8 }
        );
        let e = Shard::resolve_with(None, None, k8s).unwrap_err();
        assert!(e.to_string().contains("--shards"), "{e}");
        let e = Shard::resolve_with(None, Some(4), k8s).unwrap_err();
        assert!(e.to_string().contains("not below"), "{e}");
        let e = Shard::resolve_with(None, Some(3), none).unwrap_err();
        assert!(e.to_string().contains("--shards"), "{e}");
    }
}
