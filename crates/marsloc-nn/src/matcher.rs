//! The network as a localization matcher: see
//! [`marsloc_core::engine::matcher`], re-exported here.

pub use marsloc_core::engine::matcher::*;
