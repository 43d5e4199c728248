//! # marsloc-core
//!
//! The part of marsloc a flight-software team embeds: elevation rasters, DEM
//! and point-cloud I/O, the matchers, the searches, acceptance, and the
//! onboard inference engine for trained networks. It has no
//! machine-learning framework dependency.
//!
//! The pipeline is terrain -> simulation -> matching -> search -> report. A
//! [`Raster`] is plain data (f32 cells, NaN for no data, a north-up
//! [`GeoTransform`]); each operation on it lives in its own module:
//!
//! - [`window`], [`resample`], [`gradient`], [`inpaint`]: sub-pixel windows
//!   (OpenCV `getRectSubPix` semantics), area resampling (`INTER_AREA`),
//!   Sobel gradients and slope, hole filling, all NaN-aware;
//! - [`io`]: one module per format (GeoTIFF, PDS3, PLY, NPY, rover logs),
//!   found by sniffing through one table;
//! - `sim` (feature `sim`): synthesized terrain, rover local maps, training
//!   pairs, traverses;
//! - [`matching`]: the [`matching::Matcher`] trait and every matcher (NCC,
//!   census, the dense matcher, the thesis's network);
//! - [`search`]: the strategies (full, coarse-to-fine, particles) and yaw;
//! - [`localize`]: one fix, with the one acceptance rule;
//! - [`eval`]: many fixes per matcher, summarized and reported;
//! - `calibration` (feature `sim`): the learned matchers' acceptance,
//!   chosen on simulated fixes;
//! - [`model`]: the model directory format and weight files;
//! - [`config`]: configs checked once ([`config::Valid`]);
//! - [`netconfig`], [`engine`]: the Siamese network's architecture and the
//!   onboard engine (the thesis's network and the dense branches);
//! - `plot`, `render` (feature `pictures`): charts, heatmaps and shaded
//!   relief as PNG.
//!
//! With `default-features = false` the crate builds without simulation and
//! pictures (no plotters, image or embedded font), for flight software.
#![deny(missing_docs)]

#[cfg(feature = "sim")]
pub mod calibration;
#[cfg(feature = "pictures")]
pub mod canvas;
pub mod config;
pub mod engine;
pub mod error;
pub mod eval;
pub mod gradient;
pub mod inpaint;
pub mod io;
pub mod localize;
pub mod matching;
pub mod model;
pub mod netconfig;
#[cfg(feature = "pictures")]
pub mod plot;
pub mod raster;
#[cfg(feature = "pictures")]
pub mod render;
pub mod resample;
pub mod search;
pub mod shard;
#[cfg(feature = "sim")]
pub mod sim;
mod simd;
pub mod window;

pub use error::{Error, Result};
pub use raster::{Crs, GeoTransform, Raster, Stats};
