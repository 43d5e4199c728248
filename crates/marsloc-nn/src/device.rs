//! Device selection by name, so a config or a `--device` flag picks where
//! the network runs: `flex` (CPU, default), `cuda` or `wgpu` when the crate
//! is built with those features.

use crate::error::{Error, Result};
use burn::tensor::Device;

/// The device a name stands for; an error says which names this build has.
pub fn select(name: &str) -> Result<Device> {
    match name {
        #[cfg(feature = "flex")]
        "flex" | "cpu" => Ok(Device::flex()),
        #[cfg(feature = "cuda")]
        "cuda" => Ok(Device::cuda(0)),
        #[cfg(feature = "wgpu")]
        "wgpu" => Ok(Device::wgpu(Default::default())),
        other => Err(Error::Config(format!(
            "device \"{other}\" is not available in this build; available: {}",
            available().join(", ")
        ))),
    }
}

/// The device names this build was compiled with.
pub fn available() -> Vec<&'static str> {
    let mut v = Vec::new();
    if cfg!(feature = "flex") {
        v.push("flex");
    }
    if cfg!(feature = "cuda") {
        v.push("cuda");
    }
    if cfg!(feature = "wgpu") {
        v.push("wgpu");
    }
    v
}
