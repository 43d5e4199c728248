//! # marsloc-nn
//!
//! The learned matcher of marsloc: the Siamese network of the thesis
//! ("Improving Global Localization Algorithms for Mars Rovers with Neural
//! Networks", chapter 3) on burn 0.22, its losses, training on pairs made on
//! the fly, and models on disk (safetensors + `model.toml`).
//!
//! burn 0.22 picks the backend at run time through its [`burn::tensor::Device`]
//! (tensors carry their device, modules have no backend parameter): the
//! `flex` feature (default) gives the pure-Rust CPU backend, `cuda` and
//! `wgpu` add GPUs. Flight software depends on `marsloc-core` alone: it
//! localizes with NCC, census, or a trained network through the onboard
//! engine (`marsloc_core::engine`); this crate, which pulls in burn, is for
//! training.
#![deny(missing_docs)]

pub mod allocator;
pub mod dense;
pub mod device;
pub mod error;
pub mod input;
pub mod loss;
pub mod mobilenet;
#[cfg(feature = "flex")]
pub mod ops;
pub mod params;
pub mod resources;
pub mod siamese;
pub mod store;
pub mod train;
pub mod tune;

pub use error::{Error, Result};
pub use marsloc_core::netconfig::ModelConfig;
pub use siamese::SiameseNet;
