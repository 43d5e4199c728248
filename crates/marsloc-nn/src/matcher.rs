//! The network as a [`Matcher`]: the score of a candidate is
//! `1 - tanh(d / scale)` for the predicted distance `d` between the local
//! map and the orbital patch centred there.
//!
//! The local branch runs once per fix; the orbital patches of the
//! candidates run through the global branch in batches, and only the
//! comparison is per candidate. (The thesis ran the whole network per
//! candidate.)

use crate::config::ModelConfig;
use crate::siamese::SiameseNet;
use burn::tensor::{Device, Tensor, TensorData};
use marsloc_core::Raster;
use marsloc_core::inpaint::inpaint;
use marsloc_core::localize::Matcher;
use marsloc_core::matching::ScoreMap;
use marsloc_core::window::window_at_world;
use marsloc_core::{Error, Result};

/// A trained network ready to score candidates.
pub struct NetMatcher {
    net: SiameseNet,
    config: ModelConfig,
    scale_m: f64,
    device: Device,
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
            batch: 64,
        }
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
        let n = self.config.global_cells;
        let mut g = window_at_world(global, p.0, p.1, n, n)?;
        if g.stats().valid == 0 {
            return Ok(vec![0.0; n * n]);
        }
        if g.nan_fraction() > 0.0 {
            g = inpaint(&g)?;
        }
        g.subtract_mean();
        Ok(g.data().to_vec())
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
        let mut map = ScoreMap {
            size,
            step_m: step,
            prior,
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
        let mut out = Vec::with_capacity(points.len());
        for chunk in points.chunks(self.batch.max(1)) {
            let mut data = Vec::with_capacity(chunk.len() * g * g);
            for &p in chunk {
                data.extend(self.global_patch(global, p)?);
            }
            let gt =
                Tensor::<4>::from_data(TensorData::new(data, [chunk.len(), 1, g, g]), &self.device);
            let eg = self.net.embed_global(gt);
            let elr = el.clone().repeat_dim(0, chunk.len());
            let d = self
                .net
                .compare(elr, eg)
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
