//! The global-embedding cache (`marsloc embed`): see
//! [`marsloc_core::engine::embed`], re-exported here.

pub use marsloc_core::engine::embed::*;
