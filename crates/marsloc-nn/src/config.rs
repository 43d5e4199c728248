//! The network's configuration: the `[model]` table of a TOML file, one
//! field per choice the thesis tests.
//!
//! The types live in [`marsloc_core::netconfig`], so that the onboard
//! engine (no burn) reads the same `model.toml`; they are re-exported here.

pub use marsloc_core::netconfig::{
    ALPHAS, Activation, Comparison, InputMode, ModelConfig, Pooling,
};
