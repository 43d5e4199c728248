//! The shift-ranking test of a distance network: on simulated local maps of
//! a DEM, how often the network predicts a global patch shifted by a given
//! distance farther than the aligned one. A network that localizes must
//! pass it almost always; one at chance passes half the time. It needs no
//! search and no cache, so it tells in seconds whether a model has learned
//! terrain it never saw.

use crate::engine::{Engine, Side};
use crate::error::{Error, Result};
use crate::raster::Raster;
use crate::sim::pairs::{PairGenerator, SimConfig};
use serde::Serialize;

/// What [`shift_ranking`] measured.
#[derive(Debug, Clone, Serialize)]
pub struct ShiftRanking {
    /// Local maps tested.
    pub count: usize,
    /// Shift of the farther patch, metres on the DEM.
    pub shift_m: f64,
    /// The same in the DEM's cells.
    pub shift_cells: f64,
    /// Maps whose shifted patch was predicted strictly farther.
    pub ranked: usize,
    /// `ranked / count`.
    pub fraction: f64,
    /// Median predicted distance to the aligned patch, metres.
    pub median_aligned_m: f64,
    /// Median predicted distance to the shifted patch, metres.
    pub median_shifted_m: f64,
    /// Predicted distance to the aligned patch, per map.
    pub aligned_m: Vec<f32>,
    /// Predicted distance to the shifted patch, per map.
    pub shifted_m: Vec<f32>,
}

/// The simulation the test draws from: the default rover (noise, warp,
/// occlusion) at the DEM's own cell size, with the engine's patch sizes in
/// cells. A network trained at another cell size sees the DEM's cells as
/// its own, as `evaluate` sizes its windows in cells.
pub fn ranking_sim(engine: &Engine, dem: &Raster) -> SimConfig {
    let res = dem.resolution_m();
    SimConfig {
        resolution_m: res,
        map_length_m: engine.cells(Side::Local) as f64 * res,
        global_map_length_m: Some(engine.cells(Side::Global) as f64 * res),
        ..SimConfig::default()
    }
}

/// Maps simulated and embedded at a time: memory stays bounded (about
/// 40 MB at 80 x 80 cells) whatever the count.
const CHUNK: usize = 256;

/// Runs the test on `count` local maps of `dem` (map `i` is
/// [`PairGenerator::shift_set`] `i` of `seed`), the farther patch
/// `shift_cells` cells from the local map's centre in a random direction.
/// `progress` is called with the number of maps done after each chunk.
pub fn shift_ranking(
    engine: &mut Engine,
    dem: &Raster,
    seed: u64,
    count: usize,
    shift_cells: f64,
    mut progress: impl FnMut(usize),
) -> Result<ShiftRanking> {
    if count == 0 {
        return Err(Error::invalid(
            "the shift-ranking test needs at least one map",
        ));
    }
    if !(shift_cells.is_finite() && shift_cells > 0.0) {
        return Err(Error::invalid(
            "the shift must be a positive number of cells",
        ));
    }
    let (side, patch) = (
        dem.width().min(dem.height()),
        engine.cells(Side::Local).max(engine.cells(Side::Global)),
    );
    if shift_cells + patch as f64 > side as f64 {
        return Err(Error::invalid(format!(
            "a shift of {shift_cells} cells with {patch}-cell patches does not fit on a DEM of \
             {} x {} cells",
            dem.width(),
            dem.height()
        )));
    }
    let generator = PairGenerator::new(dem, ranking_sim(engine, dem))?;
    let shift_m = shift_cells * dem.resolution_m();
    let (ll, lg) = (
        engine.embedding_len(Side::Local),
        engine.embedding_len(Side::Global),
    );
    let (mut aligned_m, mut shifted_m) = (Vec::new(), Vec::new());
    let (mut locals, mut globals, mut el, mut eg) =
        (Vec::new(), Vec::new(), Vec::new(), Vec::new());
    for start in (0..count).step_by(CHUNK) {
        let n = CHUNK.min(count - start);
        locals.clear();
        globals.clear();
        for i in start..start + n {
            let set = generator.shift_set(seed, i as u64, &[0.0, shift_m])?;
            locals.extend_from_slice(&set[0].local);
            globals.extend_from_slice(&set[0].global);
            globals.extend_from_slice(&set[1].global);
        }
        el.resize(n * ll, 0.0);
        eg.resize(2 * n * lg, 0.0);
        engine.embed(Side::Local, &locals, &mut el)?;
        engine.embed(Side::Global, &globals, &mut eg)?;
        for (l, g) in el.chunks(ll).zip(eg.chunks(2 * lg)) {
            aligned_m.push(engine.compare(l, &g[..lg]));
            shifted_m.push(engine.compare(l, &g[lg..]));
        }
        progress(start + n);
    }
    let ranked = aligned_m
        .iter()
        .zip(&shifted_m)
        .filter(|(a, s)| s > a)
        .count();
    let median = |v: &[f32]| {
        let v: Vec<f64> = v.iter().map(|&x| f64::from(x)).collect();
        crate::eval::quantile(&v, 0.5)
    };
    Ok(ShiftRanking {
        count,
        shift_m,
        shift_cells,
        ranked,
        fraction: ranked as f64 / count as f64,
        median_aligned_m: median(&aligned_m),
        median_shifted_m: median(&shifted_m),
        aligned_m,
        shifted_m,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::netconfig::{InputMode, ModelConfig};
    use crate::sim::terrain::{TerrainConfig, synthesize};

    fn tiny() -> Engine {
        let config = ModelConfig {
            input: InputMode::Symconv,
            alpha: 0.35,
            local_cells: 32,
            global_cells: 32,
            ..ModelConfig::default()
        };
        Engine::random(config, 5).unwrap()
    }

    #[test]
    fn ranking_counts_maps_whose_shifted_patch_is_predicted_farther() {
        let dem = synthesize(&TerrainConfig {
            width: 160,
            height: 160,
            seed: 4,
            ..Default::default()
        })
        .unwrap();
        let mut engine = tiny();
        let mut done = 0;
        let r = shift_ranking(&mut engine, &dem, 3, 6, 10.0, |d| done = d).unwrap();
        assert_eq!(done, 6);
        assert_eq!((r.count, r.aligned_m.len(), r.shifted_m.len()), (6, 6, 6));
        let want = r
            .aligned_m
            .iter()
            .zip(&r.shifted_m)
            .filter(|(a, s)| s > a)
            .count();
        assert_eq!(r.ranked, want);
        assert!((r.fraction - want as f64 / 6.0).abs() < 1e-12);
        assert_eq!(r.shift_m, 10.0 * dem.resolution_m());
        // Map 0's aligned prediction is the engine's own on that pair.
        let set = PairGenerator::new(&dem, ranking_sim(&engine, &dem))
            .unwrap()
            .shift_set(3, 0, &[0.0, r.shift_m])
            .unwrap();
        let d = engine.predict(&set[0].local, &set[0].global).unwrap();
        assert!((d - r.aligned_m[0]).abs() < 1e-4 * d.max(1.0));
        assert!(shift_ranking(&mut engine, &dem, 3, 0, 10.0, |_| ()).is_err());
        assert!(shift_ranking(&mut engine, &dem, 3, 2, -1.0, |_| ()).is_err());
        let err = shift_ranking(&mut engine, &dem, 3, 2, 140.0, |_| ()).unwrap_err();
        assert!(
            err.to_string()
                .contains("does not fit on a DEM of 160 x 160"),
            "{err}"
        );
    }
}
