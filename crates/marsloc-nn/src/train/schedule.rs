//! The learning rate over a run's steps (`[train] lr_schedule`), for both
//! trainers: a linear warm-up, then a constant rate or a cosine decay.
//!
//! The rate is a pure function of the step's number and the config, so a
//! resumed run takes the same steps as an uninterrupted one. The decay's
//! length is its own setting (`cosine_epochs`), not `train.epochs`: a run
//! extended with more epochs keeps the rate it would have had, and past the
//! decay the rate stays at `final_rate`.
//!
//! Why a warm-up: a stage that starts from trained weights starts Adam with
//! empty moments, and its first steps at the full rate are about
//! `learning_rate` per weight in the gradient's sign, which moved the thesis
//! network off its optimum (`experiments/shipped_stage6/README.md`).

use crate::error::{Error, Result};
use serde::{Deserialize, Serialize};

/// How the learning rate moves over the steps; the default keeps it at
/// `train.learning_rate` throughout.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, Default)]
#[serde(default, deny_unknown_fields)]
pub struct LrSchedule {
    /// Step `k < warmup_steps` (counted from the run's first step) uses
    /// `(k + 1) / warmup_steps` of the rate; 0: no warm-up.
    pub warmup_steps: usize,
    /// The rate falls from `learning_rate` to `final_rate` along half a
    /// cosine over this many epochs, then stays there; 0: constant.
    pub cosine_epochs: usize,
    /// The rate at the end of the cosine decay.
    pub final_rate: f64,
}

impl LrSchedule {
    /// The rate of global step `step` (0-based) for a base rate `base`
    /// and `steps_per_epoch` steps per epoch. Without warm-up or decay it
    /// is `base` exactly, so a run without a schedule is unchanged.
    pub fn rate(&self, base: f64, step: usize, steps_per_epoch: usize) -> f64 {
        let decayed = if self.cosine_epochs == 0 {
            base
        } else {
            let horizon = self.cosine_epochs.saturating_mul(steps_per_epoch).max(1);
            let progress = step.min(horizon) as f64 / horizon as f64;
            let cosine = 0.5 * (1.0 + (std::f64::consts::PI * progress).cos());
            self.final_rate + (base - self.final_rate) * cosine
        };
        if step < self.warmup_steps {
            decayed * (step + 1) as f64 / self.warmup_steps as f64
        } else {
            decayed
        }
    }

    /// `", lr R"` with the rate of the last step of epoch `epoch` (1-based)
    /// for an epoch's log line, or nothing for a constant rate, whose lines
    /// stay as they were.
    pub fn log_suffix(&self, base: f64, epoch: usize, steps_per_epoch: usize) -> String {
        if self.warmup_steps == 0 && self.cosine_epochs == 0 {
            return String::new();
        }
        let last = epoch.saturating_mul(steps_per_epoch).saturating_sub(1);
        format!(", lr {:.2e}", self.rate(base, last, steps_per_epoch))
    }

    /// Checks the schedule against the base rate it scales: a final rate
    /// in `[0, base]`, and none without a decay to reach it (it would be
    /// ignored).
    pub fn check(&self, base: f64) -> Result<()> {
        let f = self.final_rate;
        if !(f.is_finite() && f >= 0.0 && f <= base) {
            return Err(Error::Config(format!(
                "train.lr_schedule.final_rate = {f} must be between 0 and train.learning_rate = {base}"
            )));
        }
        if f > 0.0 && self.cosine_epochs == 0 {
            return Err(Error::Config(format!(
                "train.lr_schedule.final_rate = {f} needs cosine_epochs of at least 1 to decay over"
            )));
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_default_is_the_base_rate_exactly() {
        let s = LrSchedule::default();
        for step in [0, 1, 99, 10_000] {
            assert_eq!(s.rate(3e-4, step, 100), 3e-4);
        }
    }

    #[test]
    fn warm_up_ramps_then_cosine_falls_to_the_final_rate_and_stays() {
        let s = LrSchedule {
            warmup_steps: 4,
            cosine_epochs: 2,
            final_rate: 1e-6,
        };
        let r = |k| s.rate(1e-4, k, 10);
        // The ramp: a quarter of the (not yet decayed) base rate first.
        assert!((r(0) - 0.25e-4).abs() < 1e-15);
        assert!(r(0) < r(1) && r(1) < r(2) && r(2) < r(3));
        // Halfway, the mean of the two ends; at and past the end, the final rate.
        assert!((r(10) - 0.5 * (1e-4 + 1e-6)).abs() < 1e-12);
        assert!((r(20) - 1e-6).abs() < 1e-15);
        assert_eq!(r(20), r(500));
        // Monotone after the warm-up.
        assert!((4..20).all(|k| r(k + 1) < r(k)));
    }

    #[test]
    fn the_log_names_the_rate_only_for_a_schedule() {
        assert_eq!(LrSchedule::default().log_suffix(1e-4, 3, 10), "");
        let s = LrSchedule {
            cosine_epochs: 2,
            final_rate: 1e-6,
            ..LrSchedule::default()
        };
        // Epoch 2's last step is the decay's last but one.
        assert_eq!(
            s.log_suffix(1e-4, 2, 10),
            format!(", lr {:.2e}", s.rate(1e-4, 19, 10))
        );
        assert_eq!(s.log_suffix(1e-4, 5, 10), ", lr 1.00e-6");
    }

    #[test]
    fn a_final_rate_above_the_base_or_negative_is_refused() {
        for f in [-1e-6, 2e-4, f64::NAN] {
            let s = LrSchedule {
                cosine_epochs: 5,
                final_rate: f,
                ..LrSchedule::default()
            };
            let e = s.check(1e-4).unwrap_err().to_string();
            assert!(e.contains("train.lr_schedule.final_rate"), "{e}");
        }
        // A final rate with no decay to reach it.
        let s = LrSchedule {
            final_rate: 1e-6,
            ..LrSchedule::default()
        };
        let e = s.check(1e-4).unwrap_err().to_string();
        assert!(e.contains("needs cosine_epochs"), "{e}");
    }

    #[test]
    fn a_decay_too_long_to_count_stays_at_the_base_rate() {
        let s = LrSchedule {
            warmup_steps: 0,
            cosine_epochs: usize::MAX,
            final_rate: 0.0,
        };
        assert!(s.check(1e-4).is_ok());
        for step in [0, 1_000_000, usize::MAX] {
            let r = s.rate(1e-4, step, 100);
            assert!(
                r.is_finite() && r <= 1e-4 && (step > 1_000_000 || r > 0.999e-4),
                "{step}: {r}"
            );
        }
        assert!(s.log_suffix(1e-4, usize::MAX, 100).starts_with(", lr "));
    }
}
