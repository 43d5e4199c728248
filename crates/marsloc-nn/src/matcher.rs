//! The network as a [`Matcher`]: the score of a candidate is
//! `1 - tanh(d / scale)` for the predicted distance `d` between the local
//! map and the orbital patch centred there.
//!
//! The local branch runs once per fix; the orbital patches of the
//! candidates run through the global branch in batches, and only the
//! comparison is per candidate. (The thesis ran the whole network per
//! candidate.)

use crate::config::ModelConfig;
use crate::embed::EmbeddingMap;
use crate::siamese::SiameseNet;
use burn::tensor::{Device, Tensor, TensorData};
use marsloc_core::Raster;
use marsloc_core::localize::Matcher;
use marsloc_core::matching::ScoreMap;
use marsloc_core::{Error, Result};

/// A trained network ready to score candidates.
pub struct NetMatcher {
    net: SiameseNet,
    config: ModelConfig,
    scale_m: f64,
    device: Device,
    cache: Option<EmbeddingMap>,
    /// Orbital patches per forward pass.
    pub batch: usize,
}

impl NetMatcher {
    /// Wraps a loaded network (in inference mode) with its score scale.
    pub fn new(net: SiameseNet, config: ModelConfig, scale_m: f64, device: Device) -> Self {
        Self {
            net,
            config,
            scale_m,
            device,
            cache: None,
            batch: 64,
        }
    }

    /// Uses precomputed global embeddings (`marsloc embed`) for candidates
    /// on their grid; refuses a cache made by a model of another config.
    pub fn with_cache(
        mut self,
        cache: EmbeddingMap,
        path: &std::path::Path,
    ) -> crate::Result<Self> {
        if cache.header.model != self.config {
            return Err(crate::Error::model(
                path,
                "the embeddings were made by a model with another config",
            ));
        }
        self.cache = Some(cache);
        Ok(self)
    }

    fn prepared_local(&self, local: &Raster) -> Result<Vec<f32>> {
        let n = self.config.local_cells;
        if local.width() != n || local.height() != n {
            return Err(Error::invalid(format!(
                "the local map is {} x {} cells; the network takes {n} x {n}",
                local.width(),
                local.height()
            )));
        }
        let mut l = local.clone();
        l.subtract_mean();
        Ok(l.data().to_vec())
    }

    fn global_patch(&self, global: &Raster, p: (f64, f64)) -> Result<Vec<f32>> {
        crate::embed::global_patch(global, p, self.config.global_cells)
    }
}

impl Matcher for NetMatcher {
    fn name(&self) -> &str {
        "nn"
    }

    fn score_map(
        &self,
        local: &Raster,
        global: &Raster,
        prior: (f64, f64),
        window_m: f64,
    ) -> Result<ScoreMap> {
        let step = global.resolution_m();
        let size = ((window_m / step).round() as usize).max(1);
        // Candidates on cell centres, like the correlation matchers' (and the cache's).
        let (c, r) = global.world_to_pixel(prior.0, prior.1);
        let off = if size.is_multiple_of(2) { 0.0 } else { 0.5 };
        let snapped = global.pixel_to_world((c - off).round() + off, (r - off).round() + off);
        let mut map = ScoreMap {
            size,
            step_m: step,
            prior: snapped,
            scores: Vec::new(),
        };
        let pts: Vec<(f64, f64)> = (0..size * size)
            .map(|k| map.position(k % size, k / size))
            .collect();
        map.scores = self.score_points(local, global, &pts)?;
        Ok(map)
    }

    fn score_points(
        &self,
        local: &Raster,
        global: &Raster,
        points: &[(f64, f64)],
    ) -> Result<Vec<f32>> {
        let (l, g) = (self.config.local_cells, self.config.global_cells);
        let lt = Tensor::<4>::from_data(
            TensorData::new(self.prepared_local(local)?, [1, 1, l, l]),
            &self.device,
        );
        let el = self.net.embed_local(lt);
        let dim = el.dims()[1];
        // Global embeddings: from the cache where the candidate is on its grid, else computed.
        let mut emb = vec![0f32; points.len() * dim];
        let mut missing = Vec::new();
        for (k, &(x, y)) in points.iter().enumerate() {
            match self.cache.as_ref().and_then(|c| c.at(x, y)) {
                Some(e) if e.len() == dim => emb[k * dim..(k + 1) * dim].copy_from_slice(e),
                _ => missing.push(k),
            }
        }
        for chunk in missing.chunks(self.batch.max(1)) {
            let mut data = Vec::with_capacity(chunk.len() * g * g);
            for &k in chunk {
                data.extend(self.global_patch(global, points[k])?);
            }
            let gt =
                Tensor::<4>::from_data(TensorData::new(data, [chunk.len(), 1, g, g]), &self.device);
            let eg = self
                .net
                .embed_global(gt)
                .into_data()
                .try_to_vec::<f32>()
                .map_err(|e| Error::invalid(format!("network output: {e:?}")))?;
            for (i, &k) in chunk.iter().enumerate() {
                emb[k * dim..(k + 1) * dim].copy_from_slice(&eg[i * dim..(i + 1) * dim]);
            }
        }
        if self.net.head.is_none() {
            // Euclidean comparison on the host: a pass over the embeddings,
            // no tensor of repeated local embeddings.
            let el: Vec<f32> = el
                .into_data()
                .try_to_vec::<f32>()
                .map_err(|e| Error::invalid(format!("network output: {e:?}")))?;
            return Ok(emb
                .chunks_exact(dim)
                .map(|eg| {
                    let d2: f32 = eg.iter().zip(&el).map(|(a, b)| (a - b) * (a - b)).sum();
                    let d = f64::from(d2.max(1e-7)).sqrt();
                    1.0 - (d / self.scale_m).tanh() as f32
                })
                .collect());
        }
        let mut out = Vec::with_capacity(points.len());
        for chunk in emb.chunks(4096 * dim) {
            let b = chunk.len() / dim;
            let eg =
                Tensor::<2>::from_data(TensorData::new(chunk.to_vec(), [b, dim]), &self.device);
            let d = self
                .net
                .compare(el.clone().repeat_dim(0, b), eg)
                .into_data()
                .try_to_vec::<f32>()
                .map_err(|e| Error::invalid(format!("network output: {e:?}")))?;
            out.extend(
                d.iter()
                    .map(|&d| 1.0 - (f64::from(d) / self.scale_m).tanh() as f32),
            );
        }
        Ok(out)
    }
}
