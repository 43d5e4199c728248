//! Simulation: synthetic terrain, rover local maps (noise, warp, occlusion),
//! training pairs and rover-log datasets (thesis chapter 2).

pub mod distort;
pub mod occlusion;
pub mod pairs;
pub mod ranking;
pub mod stream;
pub mod terrain;
pub mod traverse;
