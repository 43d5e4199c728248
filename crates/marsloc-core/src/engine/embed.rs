//! The global-embedding cache: the global branch never sees the local map,
//! so the embedding of every candidate position of an orbital map can be
//! computed once (`marsloc embed`) and a fix becomes one local forward pass
//! plus distances.
//!
//! File format (`.emb`): the bytes `MLEMB1\n`, a little-endian u32 header
//! length, a JSON header ([`EmbeddingHeader`]), then `rows * cols * dim`
//! little-endian f32, row-major from the north-west candidate. The header
//! holds the model's config, so a cache made by another model is refused.

use super::{Engine, Side};
use crate::Raster;
use crate::engine::input::global_input;
use crate::error::{Error, Result};
use crate::io::framed;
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
        let cols = (dem.width() - 1) / stride + 1;
        let rows = (dem.height() - 1) / stride + 1;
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
            },
            data,
        })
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
