//! The global-embedding cache: the global branch never sees the local map,
//! so the embedding of every candidate position of an orbital map can be
//! computed once (`marsloc embed`) and a fix becomes one local forward pass
//! plus distances.
//!
//! File format (`.emb`): the bytes `MLEMB1\n`, a little-endian u32 header
//! length, a JSON header ([`EmbeddingHeader`]), then `rows * cols * dim`
//! little-endian f32, row-major from the north-west candidate. The header
//! holds the model's config and the fingerprints of its weights and of the
//! orbital map, so a cache made by another model, or of another map with
//! the same placement (a flipped copy), is refused.

use super::{Engine, Side};
use crate::Raster;
use crate::engine::input::global_input;
use crate::error::{Error, Result};
use crate::io::framed;
use crate::model::dem_fingerprint;
use crate::netconfig::ModelConfig;
use crate::window::window_at_world;
use serde::{Deserialize, Serialize};
use std::path::Path;

const MAGIC: &[u8] = b"MLEMB1\n";

/// What an embedding file says about itself.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EmbeddingHeader {
    /// World x of the north-west candidate.
    pub origin_x: f64,
    /// World y of the north-west candidate.
    pub origin_y: f64,
    /// Distance between candidates, metres.
    pub stride_m: f64,
    /// Candidates per row.
    pub cols: usize,
    /// Rows of candidates.
    pub rows: usize,
    /// Length of one embedding.
    pub dim: usize,
    /// The model that made it.
    pub model: ModelConfig,
    /// The orbital map it was made from (file name).
    pub dem: String,
    /// [`Engine::fingerprint`] of the model that made it, 16 hex digits
    /// (empty in caches from before fingerprints, which are refused).
    #[serde(default)]
    pub model_fingerprint: String,
    /// [`dem_fingerprint`] of the orbital map (empty likewise).
    #[serde(default)]
    pub dem_fingerprint: String,
}

/// Global embeddings on a regular grid of candidate positions.
#[derive(Debug, Clone)]
pub struct EmbeddingMap {
    /// Placement and provenance.
    pub header: EmbeddingHeader,
    /// `rows * cols * dim` values.
    pub data: Vec<f32>,
}

/// The orbital patch the global branch sees at `p`: `n` x `n` cells
/// prepared by [`global_input`]; a patch wholly past the map's edge is all
/// zeros (flat), so that every candidate of a window gets a score.
pub fn global_patch(global: &Raster, p: (f64, f64), n: usize) -> Result<Vec<f32>> {
    let g = window_at_world(global, p.0, p.1, n, n)?;
    if g.stats().valid == 0 {
        return Ok(vec![0.0; n * n]);
    }
    global_input(&g)
}

impl EmbeddingMap {
    /// Embeds a candidate at every `stride`-th cell centre of `dem` (patches
    /// reaching past the edge are inpainted, as the localizer does);
    /// `progress(done, total)` is called per row.
    pub fn compute(
        engine: &mut Engine,
        dem: &Raster,
        dem_name: &str,
        stride: usize,
        mut progress: impl FnMut(usize, usize),
    ) -> Result<Self> {
        if stride == 0 {
            return Err(Error::invalid("--stride must be at least 1"));
        }
        if let Some(r) = engine.resolution() {
            r.local_on(dem.resolution_m())
                .map_err(|e| Error::invalid(format!("{dem_name}: {e}")))?;
        }
        let n = engine.cells(Side::Global);
        if dem.width() < n || dem.height() < n {
            return Err(Error::invalid(format!(
                "{dem_name}: the DEM is {} x {} cells, smaller than the model's {n} x {n} global \
                 patch, so every candidate would lie mostly off the map",
                dem.width(),
                dem.height()
            )));
        }
        let dim = engine.embedding_len(Side::Global);
        let res = dem.resolution_m();
        let (x0, _, _, y1) = dem.extent();
        let stride_m = stride as f64 * res;
        // Every `stride`-th cell centre: the candidates the localizer scores.
        let first_x = x0 + res / 2.0;
        let first_y = y1 - res / 2.0;
        let (cols, rows) = Self::grid(dem, stride);
        let mut data = vec![0.0; rows * cols * dim];
        for (r, out) in data.chunks_mut(cols * dim).enumerate() {
            let mut batch = Vec::with_capacity(cols * n * n);
            for c in 0..cols {
                batch.extend(global_patch(
                    dem,
                    (first_x + c as f64 * stride_m, first_y - r as f64 * stride_m),
                    n,
                )?);
            }
            engine.embed(Side::Global, &batch, out)?;
            progress(r + 1, rows);
        }
        Ok(Self {
            header: EmbeddingHeader {
                origin_x: first_x,
                origin_y: first_y,
                stride_m,
                cols,
                rows,
                dim,
                model: engine.config().clone(),
                dem: dem_name.to_string(),
                model_fingerprint: format!("{:016x}", engine.fingerprint()),
                dem_fingerprint: dem_fingerprint(dem),
            },
            data,
        })
    }

    /// Candidates per row and rows of candidates of a cache of `dem` every
    /// `stride` cells (at least 1): what [`EmbeddingMap::compute`] makes.
    pub fn grid(dem: &Raster, stride: usize) -> (usize, usize) {
        let stride = stride.max(1);
        (
            (dem.width().max(1) - 1) / stride + 1,
            (dem.height().max(1) - 1) / stride + 1,
        )
    }

    /// The embedding at a world position when it is a candidate of the grid.
    pub fn at(&self, x: f64, y: f64) -> Option<&[f32]> {
        let h = &self.header;
        let c = (x - h.origin_x) / h.stride_m;
        let r = (h.origin_y - y) / h.stride_m;
        let (ci, ri) = (c.round(), r.round());
        if (c - ci).abs() > 1e-3 || (r - ri).abs() > 1e-3 || ci < 0.0 || ri < 0.0 {
            return None;
        }
        let (ci, ri) = (ci as usize, ri as usize);
        if ci >= h.cols || ri >= h.rows {
            return None;
        }
        let k = (ri * h.cols + ci) * h.dim;
        Some(&self.data[k..k + h.dim])
    }

    /// Refuses this cache for `engine` and the orbital map `global` unless
    /// both made it, and unless it holds a candidate per orbital cell (the
    /// candidates a search scores); `path` names it in the error.
    pub fn check(&self, engine: &Engine, global: &Raster, path: &Path) -> Result<()> {
        let bad = |r: String| Err(Error::format(path, "embedding file", r));
        let h = &self.header;
        if h.model != *engine.config()
            || h.model_fingerprint != format!("{:016x}", engine.fingerprint())
        {
            return bad(format!(
                "made by another model (weights {}), not this one ({:016x}); run marsloc embed again",
                if h.model_fingerprint.is_empty() {
                    "unrecorded"
                } else {
                    &h.model_fingerprint
                },
                engine.fingerprint()
            ));
        }
        if h.dem_fingerprint != dem_fingerprint(global) {
            return bad(format!(
                "made from another orbital map ({}), or an earlier version of this one; run marsloc embed again",
                h.dem
            ));
        }
        let res = global.resolution_m();
        if (h.stride_m - res).abs() > 1e-6 * res {
            return bad(format!(
                "holds a candidate every {} m, but the search scores every {res} m cell, so it would \
                 save nothing: make it with --stride 1",
                h.stride_m
            ));
        }
        Ok(())
    }

    /// Writes the file (atomically).
    pub fn save(&self, path: &Path) -> Result<()> {
        let body: Vec<u8> = self.data.iter().flat_map(|v| v.to_le_bytes()).collect();
        framed::write(path, MAGIC, &self.header, &body)
    }

    /// Reads a file; the error names it and what is wrong.
    pub fn load(path: &Path) -> Result<Self> {
        let (header, body): (EmbeddingHeader, _) = framed::read(path, MAGIC, "embedding file")?;
        let bad = |r: &str| Error::format(path, "embedding file", r);
        let n = header
            .rows
            .checked_mul(header.cols)
            .and_then(|v| v.checked_mul(header.dim))
            .ok_or_else(|| bad("header sizes overflow"))?;
        if body.len() as u128 != 4 * n as u128 {
            return Err(bad(&format!(
                "holds {} bytes of embeddings, the header says {}",
                body.len(),
                4 * n as u128
            )));
        }
        let data = body
            .chunks_exact(4)
            .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
            .collect();
        Ok(Self { header, data })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::raster::GeoTransform;

    #[test]
    fn a_cache_of_another_model_or_map_or_a_sparse_grid_is_refused() {
        let cfg = ModelConfig {
            alpha: 0.35,
            local_cells: 32,
            global_cells: 32,
            ..ModelConfig::default()
        };
        let mut engine = Engine::random(cfg.clone(), 1).unwrap();
        let other = Engine::random(cfg, 2).unwrap();
        let gt = GeoTransform::new(100.0, 200.0, 1.0, 1.0).unwrap();
        let dem = Raster::from_fn(40, 40, gt, |c, r| ((c * 7 + r * 3) % 11) as f32).unwrap();
        let mut map = EmbeddingMap::compute(&mut engine, &dem, "d.tif", 8, |_, _| {}).unwrap();
        let path = Path::new("d.emb");
        let refused = |map: &EmbeddingMap, e: &Engine, d: &Raster| {
            map.check(e, d, path).unwrap_err().to_string()
        };
        // Every 8 m: it would save nothing for a search at every cell.
        assert!(refused(&map, &engine, &dem).contains("make it with --stride 1"));
        map.header.stride_m = 1.0;
        map.check(&engine, &dem, path).unwrap();
        assert!(refused(&map, &other, &dem).contains("made by another model"));
        // The same placement, the terrain flipped.
        let mut cells = dem.data().to_vec();
        cells.reverse();
        let flipped = dem.with_data(cells).unwrap();
        assert!(refused(&map, &engine, &flipped).contains("another orbital map"));
        // A cache from before fingerprints.
        map.header.model_fingerprint.clear();
        assert!(refused(&map, &engine, &dem).contains("unrecorded"));
        // Too small a DEM for the patch is refused before any work.
        let small = Raster::from_fn(20, 20, gt, |_, _| 0.0).unwrap();
        let e = EmbeddingMap::compute(&mut engine, &small, "s.tif", 1, |_, _| {}).unwrap_err();
        assert!(
            e.to_string().contains("smaller than the model's 32 x 32"),
            "{e}"
        );
    }
}
