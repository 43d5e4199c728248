//! # marsloc-core
//!
//! The part of marsloc a flight-software team embeds: elevation rasters, DEM
//! and point-cloud I/O, and the terrain operations the localizers build on.
//! It has no machine-learning dependency.
//!
//! The pipeline is terrain -> simulation -> matching -> search -> report; this
//! crate holds the terrain layer. A [`Raster`] is plain data (f32 cells, NaN
//! for no data, a north-up [`GeoTransform`]); each operation on it lives in
//! its own module as a function over that data:
//!
//! - [`window`]: sub-pixel windows (OpenCV `getRectSubPix` semantics, NaN-aware),
//! - [`resample`]: area-averaging resample (OpenCV `INTER_AREA`, NaN-aware),
//! - [`gradient`]: Sobel gradients, gradient magnitude and slope,
//! - [`inpaint`]: smooth filling of no-data holes,
//! - [`io`]: GeoTIFF, PDS3, PLY and NPY readers and writers,
//! - [`render`]: shaded-relief PNG pictures,
//! - [`localize`]: the Matcher trait, search strategies, fixes and heatmaps,
//! - [`matching`]: the matchers (NCC, census, the learned dense matcher) and
//!   their correlation machinery,
//! - [`eval`]: simulated evaluation cases (local map, truth, prior),
//! - [`plot`]: charts (scatter, lines, box plots, CDFs) as PNG,
//! - [`netconfig`]: the Siamese network's architecture (the `[model]` table),
//! - [`engine`]: the onboard inference engine for trained networks (the
//!   thesis's Siamese network and the dense matcher's branches).
#![deny(missing_docs)]

pub mod engine;
pub mod error;
pub mod eval;
pub mod gradient;
pub mod inpaint;
pub mod io;
pub mod localize;
pub mod matching;
pub mod netconfig;
pub mod plot;
pub mod raster;
pub mod render;
pub mod resample;
pub mod sim;
pub mod window;

pub use error::{Error, Result};
pub use raster::{Crs, GeoTransform, Raster, Stats};
