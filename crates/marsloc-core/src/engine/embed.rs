//! The global-embedding cache: the global branch never sees the local map,
//! so the embedding of every candidate position of an orbital map can be
//! computed once (`marsloc embed`) and a fix becomes one local forward pass
//! plus distances.
//!
//! File format (`.emb`): the bytes `MLEMB1\n`, a little-endian u32 header
//! length, a JSON header ([`EmbeddingHeader`]), then the body, all
//! little-endian:
//! - with a projection (`dims` set): its mean (`dim` f32) and basis
//!   (`dims` rows of `dim` f32), then per candidate `dims + 1` values, the
//!   projected embedding and the squared norm of what the projection drops;
//! - without one: per candidate its `dim` values.
//!
//! Candidates are row-major from the north-west one, stored as f32 (caches
//! from before `precision`) or f16 (`precision = "f16"`). The header holds
//! the model's config and the fingerprints of its weights and of the
//! orbital map, so a cache made by another model, or of another map with
//! the same placement (a flipped copy), is refused.
//!
//! The projection ([`Projection`]) is the principal subspace of the map's
//! own embeddings, fitted when the cache is built, by subspace iteration on
//! their covariance: the few dozen vectors it needs are cheaper to iterate
//! for than a full eigendecomposition of a 1,280-square matrix, which would
//! bring a linear-algebra crate into flight software for one call.

use super::descriptors::Precision;
use super::kernels::matmul;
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
    /// How candidates' values are stored: f16, or f32 when absent.
    #[serde(default)]
    pub precision: Option<Precision>,
    /// The length of a projected embedding ([`Projection`]); absent: not projected.
    #[serde(default)]
    pub dims: Option<usize>,
}

impl EmbeddingHeader {
    /// Refuses a cache made by another model than `engine` (its config or
    /// the fingerprint of its weights); `path` names it in the error. The
    /// part of [`EmbeddingMap::check`] that needs no orbital map.
    pub fn check_model(&self, engine: &Engine, path: &Path) -> Result<()> {
        if self.model != *engine.config()
            || self.model_fingerprint != format!("{:016x}", engine.fingerprint())
        {
            return Err(Error::format(
                path,
                "embedding file",
                format!(
                    "made by another model (weights {}), not this one ({:016x}); run marsloc embed again",
                    if self.model_fingerprint.is_empty() {
                        "unrecorded"
                    } else {
                        &self.model_fingerprint
                    },
                    engine.fingerprint()
                ),
            ));
        }
        Ok(())
    }
}

/// A linear projection of global embeddings onto their principal subspace,
/// with the squared norm of what it drops kept beside: the Euclidean
/// distance of two embeddings is then estimated as
/// `sqrt(|z_a - z_b|^2 + r_a + r_b)` (the dropped parts taken as
/// uncorrelated), from `dims + 1` values instead of `dim`.
#[derive(Debug, Clone, PartialEq)]
pub struct Projection {
    /// The embeddings' mean, `dim` values.
    pub mean: Vec<f32>,
    /// `dims` orthonormal rows of `dim` values.
    pub basis: Vec<f32>,
    /// Projected length.
    pub dims: usize,
}

impl Projection {
    /// Fits the `dims`-dimensional principal subspace of `rows` (each `dim`
    /// values) by subspace iteration on their covariance; deterministic.
    pub fn fit(rows: &[f32], dim: usize, dims: usize) -> Result<Self> {
        use rand::{RngExt, SeedableRng};
        let n = rows.len() / dim.max(1);
        if dims == 0 || dims >= dim {
            return Err(Error::invalid(format!(
                "--dims must be within 1..{dim} (the embedding's length)"
            )));
        }
        if n < 2 {
            return Err(Error::invalid("a projection needs at least two embeddings"));
        }
        let mut mean = vec![0f64; dim];
        for r in rows.chunks_exact(dim) {
            mean.iter_mut()
                .zip(r)
                .for_each(|(m, &v)| *m += f64::from(v));
        }
        let mean: Vec<f32> = mean.iter().map(|m| (m / n as f64) as f32).collect();
        // Covariance of the centred rows: one GEMM of their transpose by them.
        let x: Vec<f32> = rows
            .chunks_exact(dim)
            .flat_map(|r| r.iter().zip(&mean).map(|(v, m)| v - m))
            .collect();
        let mut xt = vec![0f32; dim * n];
        for (i, r) in x.chunks_exact(dim).enumerate() {
            for (j, &v) in r.iter().enumerate() {
                xt[j * n + i] = v;
            }
        }
        let mut cov = vec![0f32; dim * dim];
        matmul(dim, dim, n, &xt, &x, &mut cov, false);
        // Q (dim x dims), columns orthonormalised after every product.
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(0x9ca);
        let mut q: Vec<f32> = (0..dim * dims)
            .map(|_| rng.random_range(-1.0..1.0))
            .collect();
        orthonormalise_columns(&mut q, dim, dims);
        let mut y = vec![0f32; dim * dims];
        for _ in 0..60 {
            matmul(dim, dims, dim, &cov, &q, &mut y, false);
            std::mem::swap(&mut q, &mut y);
            orthonormalise_columns(&mut q, dim, dims);
        }
        let mut basis = vec![0f32; dims * dim];
        for j in 0..dim {
            for k in 0..dims {
                basis[k * dim + j] = q[j * dims + k];
            }
        }
        Ok(Self { mean, basis, dims })
    }

    /// Projects `v` (`dim` values) into `out` (`dims` values) and returns
    /// the squared norm of the part the projection drops.
    pub fn project(&self, v: &[f32], out: &mut [f32]) -> f32 {
        let dim = self.mean.len();
        let mut total = 0f64;
        let c: Vec<f32> = v
            .iter()
            .zip(&self.mean)
            .map(|(a, m)| {
                let d = a - m;
                total += f64::from(d * d);
                d
            })
            .collect();
        let mut kept = 0f64;
        for (k, o) in out.iter_mut().enumerate() {
            *o = c
                .iter()
                .zip(&self.basis[k * dim..(k + 1) * dim])
                .map(|(a, b)| a * b)
                .sum();
            kept += f64::from(*o * *o);
        }
        (total - kept).max(0.0) as f32
    }

    /// The estimated Euclidean distance of two projected embeddings, each
    /// `dims` values and its dropped squared norm.
    pub fn distance(a: &[f32], ra: f32, b: &[f32], rb: f32) -> f32 {
        (super::squared_distance(a, b) + ra + rb).max(1e-7).sqrt()
    }

    /// Projects embeddings (`rows`, each `dim` values) into `dims + 1`
    /// values each: the projection and the dropped squared norm.
    fn project_all(&self, rows: &[f32]) -> Vec<f32> {
        let dim = self.mean.len();
        let n = rows.len() / dim;
        let mut centred: Vec<f32> = rows
            .chunks_exact(dim)
            .flat_map(|r| r.iter().zip(&self.mean).map(|(v, m)| v - m))
            .collect();
        let mut bt = vec![0f32; dim * self.dims];
        for k in 0..self.dims {
            for j in 0..dim {
                bt[j * self.dims + k] = self.basis[k * dim + j];
            }
        }
        let mut z = vec![0f32; n * self.dims];
        matmul(n, self.dims, dim, &centred, &bt, &mut z, false);
        let mut out = Vec::with_capacity(n * (self.dims + 1));
        for (c, zi) in centred.chunks_exact_mut(dim).zip(z.chunks_exact(self.dims)) {
            let total: f64 = c.iter().map(|v| f64::from(v * v)).sum();
            let kept: f64 = zi.iter().map(|v| f64::from(v * v)).sum();
            out.extend_from_slice(zi);
            out.push((total - kept).max(0.0) as f32);
        }
        out
    }
}

/// Modified Gram-Schmidt on the `cols` columns of a row-major `rows x cols`
/// matrix, in f64; a column that vanishes (data of lower rank) is replaced
/// by a unit vector, made orthogonal to the columns before it.
fn orthonormalise_columns(q: &mut [f32], rows: usize, cols: usize) {
    let mut c: Vec<Vec<f64>> = (0..cols)
        .map(|k| (0..rows).map(|j| f64::from(q[j * cols + k])).collect())
        .collect();
    for k in 0..cols {
        let (done, rest) = c.split_at_mut(k);
        let col = &mut rest[0];
        let mut norm = orthogonalise(col, done);
        let mut axis = k;
        while norm <= 1e-20 && axis < k + rows {
            col.iter_mut().for_each(|v| *v = 0.0);
            col[axis % rows] = 1.0;
            norm = orthogonalise(col, done);
            axis += 1;
        }
        col.iter_mut().for_each(|v| *v /= norm.max(1e-300));
    }
    for (k, col) in c.iter().enumerate() {
        for (j, v) in col.iter().enumerate() {
            q[j * cols + k] = *v as f32;
        }
    }
}

/// Removes from `col` its components along the orthonormal `basis`, and
/// returns the norm of what is left.
fn orthogonalise(col: &mut [f64], basis: &[Vec<f64>]) -> f64 {
    for b in basis {
        let d: f64 = col.iter().zip(b).map(|(a, b)| a * b).sum();
        col.iter_mut().zip(b).for_each(|(a, b)| *a -= d * b);
    }
    col.iter().map(|v| v * v).sum::<f64>().sqrt()
}

/// Global embeddings on a regular grid of candidate positions.
#[derive(Debug, Clone)]
pub struct EmbeddingMap {
    /// Placement and provenance.
    pub header: EmbeddingHeader,
    /// `rows * cols` candidates of [`Self::width`] values.
    pub data: Vec<f32>,
    /// The projection of a projected cache.
    pub projection: Option<Projection>,
}

/// At most this many candidates, evenly spread, fit a projection.
const FIT_SAMPLE: usize = 8192;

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
                precision: None,
                dims: None,
            },
            data,
            projection: None,
        })
    }

    /// The same cache stored as `precision` (f16; int8 is for dense
    /// descriptors only) and, with `dims`, projected onto the principal
    /// subspace of its own embeddings (fitted on at most [`FIT_SAMPLE`]
    /// candidates spread evenly). A projection estimates Euclidean
    /// distances, so a model with a learned comparison head is refused.
    pub fn compacted(
        mut self,
        precision: Precision,
        dims: Option<usize>,
        model: &ModelConfig,
    ) -> Result<Self> {
        if precision != Precision::F16 {
            return Err(Error::invalid(
                "--precision: a Siamese model's cache is stored as f16 (i8 is for dense models)",
            ));
        }
        if self.projection.is_some() || self.header.dims.is_some() {
            return Err(Error::invalid("the cache is already projected"));
        }
        if let Some(dims) = dims {
            if model.comparison != crate::netconfig::Comparison::Euclidean {
                return Err(Error::invalid(format!(
                    "--dims: the model compares embeddings {}, so a projection \
                     (which keeps Euclidean distances) does not apply",
                    model.comparison.how()
                )));
            }
            let dim = self.header.dim;
            let n = self.data.len() / dim.max(1);
            let step = n.div_ceil(FIT_SAMPLE).max(1);
            let sample: Vec<f32> = self
                .data
                .chunks_exact(dim)
                .step_by(step)
                .flatten()
                .copied()
                .collect();
            let p = Projection::fit(&sample, dim, dims)?;
            self.data = p.project_all(&self.data);
            self.projection = Some(p);
            self.header.dims = Some(dims);
        }
        // Values as f16 now, so the cache in memory scores as the file will.
        for v in &mut self.data {
            *v = half::f16::from_f32(*v).to_f32();
        }
        self.header.precision = Some(precision);
        Ok(self)
    }

    /// Values per candidate: `dim`, or `dims + 1` when projected.
    pub fn width(&self) -> usize {
        self.header.dims.map_or(self.header.dim, |d| d + 1)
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
        let w = self.width();
        let k = (ri * h.cols + ci) * w;
        Some(&self.data[k..k + w])
    }

    /// Refuses this cache for `engine` and the orbital map `global` unless
    /// both made it, and unless it holds a candidate per orbital cell (the
    /// candidates a search scores); `path` names it in the error.
    pub fn check(&self, engine: &Engine, global: &Raster, path: &Path) -> Result<()> {
        let bad = |r: String| Err(Error::format(path, "embedding file", r));
        let h = &self.header;
        h.check_model(engine, path)?;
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
        let mut body = Vec::new();
        if let Some(p) = &self.projection {
            body.extend(p.mean.iter().chain(&p.basis).flat_map(|v| v.to_le_bytes()));
        }
        match self.header.precision {
            None => body.extend(self.data.iter().flat_map(|v| v.to_le_bytes())),
            Some(_) => body.extend(
                self.data
                    .iter()
                    .flat_map(|v| half::f16::from_f32(*v).to_le_bytes()),
            ),
        }
        framed::write(path, MAGIC, &self.header, &body)
    }

    /// Reads only a file's header (the body may be hundreds of megabytes),
    /// so that a cache can be refused before any other input is read.
    pub fn read_header(path: &Path) -> Result<EmbeddingHeader> {
        let mut f = std::fs::File::open(path).map_err(|e| Error::io(path, e))?;
        Ok(framed::read_head(path, &mut f, MAGIC, "embedding file")?.0)
    }

    /// Reads a file; the error names it and what is wrong.
    pub fn load(path: &Path) -> Result<Self> {
        let (header, body): (EmbeddingHeader, _) = framed::read(path, MAGIC, "embedding file")?;
        let bad = |r: &str| Error::format(path, "embedding file", r);
        let dim = header.dim as u128;
        let (width, lead) = match header.dims {
            Some(d) if d == 0 || d as u128 >= dim => return Err(bad("dims must be within 1..dim")),
            Some(d) => (d as u128 + 1, 4 * dim * (d as u128 + 1)),
            None => (dim, 0),
        };
        let size = match header.precision {
            None => 4,
            Some(Precision::F16) => 2,
            Some(Precision::I8) => return Err(bad("int8 embeddings are not a Siamese cache")),
        };
        let want = header.rows as u128 * header.cols as u128 * width * size + lead;
        if body.len() as u128 != want {
            return Err(bad(&format!(
                "holds {} bytes after its header, the header says {want}",
                body.len()
            )));
        }
        let f32s = |b: &[u8]| -> Vec<f32> {
            b.chunks_exact(4)
                .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
                .collect()
        };
        let (lead, values) = body.split_at(lead as usize);
        let projection = header.dims.map(|dims| {
            let all = f32s(lead);
            let (mean, basis) = all.split_at(header.dim);
            Projection {
                mean: mean.to_vec(),
                basis: basis.to_vec(),
                dims,
            }
        });
        let data = match header.precision {
            None => f32s(values),
            Some(_) => values
                .chunks_exact(2)
                .map(|c| half::f16::from_le_bytes([c[0], c[1]]).to_f32())
                .collect(),
        };
        Ok(Self {
            header,
            data,
            projection,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::raster::GeoTransform;

    /// A small random network (32-cell patches) and a 40 x 40-cell map.
    fn small() -> (ModelConfig, Engine, Raster) {
        let cfg = ModelConfig {
            alpha: 0.35,
            local_cells: 32,
            global_cells: 32,
            ..ModelConfig::default()
        };
        let engine = Engine::random(cfg.clone(), 1).unwrap();
        let gt = GeoTransform::new(100.0, 200.0, 1.0, 1.0).unwrap();
        let dem = Raster::from_fn(40, 40, gt, |c, r| ((c * 7 + r * 3) % 11) as f32).unwrap();
        (cfg, engine, dem)
    }

    #[test]
    fn a_cache_of_another_model_or_map_or_a_sparse_grid_is_refused() {
        let (cfg, mut engine, dem) = small();
        let gt = *dem.transform();
        let other = Engine::random(cfg, 2).unwrap();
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

    /// Every pair of the projection's directions is orthonormal.
    fn assert_orthonormal(p: &Projection, dim: usize, what: &str) {
        for a in 0..p.dims {
            for b in 0..p.dims {
                let d: f32 = (0..dim)
                    .map(|j| p.basis[a * dim + j] * p.basis[b * dim + j])
                    .sum();
                assert!(
                    (d - f32::from(u8::from(a == b))).abs() < 1e-4,
                    "{what} {a}.{b}: {d}"
                );
            }
        }
    }

    #[test]
    fn a_projection_keeps_distances_in_the_subspace_and_estimates_the_rest() {
        use rand::{RngExt, SeedableRng};
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(3);
        // 400 embeddings of 24 values in a 3-dimensional subspace, plus a
        // little isotropic noise.
        let (dim, n) = (24, 400);
        let axes: Vec<f32> = (0..3 * dim).map(|_| rng.random_range(-1.0..1.0)).collect();
        let rows: Vec<f32> = (0..n)
            .flat_map(|_| {
                let c: Vec<f32> = (0..3).map(|_| rng.random_range(-5.0..5.0)).collect();
                let noise: Vec<f32> = (0..dim).map(|_| rng.random_range(-0.01..0.01)).collect();
                (0..dim)
                    .map(|j| 1.0 + (0..3).map(|k| c[k] * axes[k * dim + j]).sum::<f32>() + noise[j])
                    .collect::<Vec<_>>()
            })
            .collect();
        let p = Projection::fit(&rows, dim, 3).unwrap();
        assert_orthonormal(&p, dim, "basis");
        let projected = p.project_all(&rows);
        for (i, j) in [(0, 1), (5, 300), (42, 399)] {
            let (a, b) = (&rows[i * dim..][..dim], &rows[j * dim..][..dim]);
            let (za, zb) = (&projected[i * 4..][..4], &projected[j * 4..][..4]);
            let exact = crate::engine::squared_distance(a, b).sqrt();
            let estimate = Projection::distance(&za[..3], za[3], &zb[..3], zb[3]);
            assert!(
                (exact - estimate).abs() < 0.05,
                "{i}-{j}: {exact} against {estimate}"
            );
            // One projection for a single vector and for many.
            let mut z = [0.0; 3];
            let r = p.project(a, &mut z);
            assert!((z[0] - za[0]).abs() < 1e-3 && (r - za[3]).abs() < 1e-3);
        }
        // With too few dimensions the dropped part is estimated, not lost.
        let p1 = Projection::fit(&rows, dim, 1).unwrap();
        let z = p1.project_all(&rows);
        let exact = crate::engine::squared_distance(&rows[..dim], &rows[dim..2 * dim]).sqrt();
        let estimate = Projection::distance(&z[..1], z[1], &z[2..3], z[3]);
        assert!(
            estimate > 0.3 * exact && estimate < 3.0 * exact,
            "{exact} {estimate}"
        );
        assert!(Projection::fit(&rows, dim, 24).is_err());
        assert!(Projection::fit(&rows, dim, 0).is_err());
        // Embeddings on one line ask for more directions than they have:
        // the basis stays orthonormal.
        let line: Vec<f32> = (0..50)
            .flat_map(|i| (0..dim).map(move |j| i as f32 * (j as f32 + 1.0) / dim as f32))
            .collect();
        let p3 = Projection::fit(&line, dim, 3).unwrap();
        assert_orthonormal(&p3, dim, "line basis");
    }

    #[test]
    fn a_compact_cache_is_written_and_read_back_as_it_scores() {
        let (cfg, mut engine, dem) = small();
        let full = EmbeddingMap::compute(&mut engine, &dem, "d.tif", 4, |_, _| {}).unwrap();
        let dir = tempfile::tempdir().unwrap();
        for dims in [None, Some(8)] {
            let map = full.clone().compacted(Precision::F16, dims, &cfg).unwrap();
            assert_eq!(map.width(), dims.map_or(full.header.dim, |d| d + 1));
            let path = dir.path().join("c.emb");
            map.save(&path).unwrap();
            let back = EmbeddingMap::load(&path).unwrap();
            assert_eq!(back.header, map.header);
            assert_eq!(back.data, map.data, "f16 in memory is what the file holds");
            assert_eq!(back.projection, map.projection);
            let bytes = std::fs::metadata(&path).unwrap().len() as usize;
            let values = full.data.len() / full.header.dim * map.width();
            assert!(
                bytes < values * 2 + 4 * full.header.dim * 9 + 4096,
                "{bytes}"
            );
            // Truncated by one value: refused by name.
            let cut = std::fs::read(&path).unwrap();
            std::fs::write(&path, &cut[..cut.len() - 2]).unwrap();
            let e = EmbeddingMap::load(&path).unwrap_err().to_string();
            assert!(e.contains("c.emb") && e.contains("bytes"), "{e}");
        }
        // f16 keeps each value to about 3 digits.
        let f16 = full.clone().compacted(Precision::F16, None, &cfg).unwrap();
        for (a, b) in full.data.iter().zip(&f16.data) {
            assert!((a - b).abs() <= a.abs() / 1024.0 + 1e-7, "{a} {b}");
        }
        assert!(full.clone().compacted(Precision::I8, None, &cfg).is_err());
        let learned = ModelConfig {
            comparison: crate::netconfig::Comparison::Learned,
            ..cfg
        };
        let e = full
            .compacted(Precision::F16, Some(8), &learned)
            .unwrap_err();
        assert!(e.to_string().contains("learned head"), "{e}");
    }
}
