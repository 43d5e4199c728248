//! Resource analysis (thesis section 4.4): parameters (Table 4.1), model
//! file size (Table 4.2, also with f16 and int8 weights) and latency of one
//! prediction (Table 4.3) for each width multiplier and dense-layer size.
//!
//! Sizes are of real files: the f32 safetensors the trainer writes, and the
//! files `marsloc export` writes from it with f16 or int8 weights (int8:
//! symmetric, one f32 scale per output channel, batch norm and biases f32).
//! Latency is the median wall time of one prediction (both branches and the
//! comparison, batch 1) on the fastest inference path the project has, the
//! onboard engine ([`marsloc_core::engine`], single-threaded), and for
//! comparison on burn's forward pass (as many threads as the caller's rayon
//! pool has; the CLI uses 1), and on the engine in int8 arithmetic (what
//! it runs for a model exported with int8 weights).

use crate::error::{Error, Result};
use crate::params::branch_param_count;
use crate::siamese::SiameseNet;
use crate::store;
use burn::tensor::{Device, Tensor, TensorData};
use marsloc_core::engine::{Arithmetic, Engine, Side};
use marsloc_core::model::weights::WeightFormat;
use marsloc_core::netconfig::ModelConfig;
use std::time::Instant;

/// One row of the resource tables.
#[derive(Debug, Clone, PartialEq)]
pub struct ResourceRow {
    /// Width multiplier.
    pub alpha: f64,
    /// Dense layer size (0: none).
    pub layer_size: usize,
    /// Parameters of one branch.
    pub params: usize,
    /// Weights file size, MB (f32).
    pub size_mb_f32: f64,
    /// Weights file size, MB (f16).
    pub size_mb_f16: f64,
    /// Weights file size, MB (int8 with per-channel scales).
    pub size_mb_int8: f64,
    /// Median latency of one prediction on the onboard engine, ms.
    pub latency_ms: f64,
    /// Median latency of one prediction on burn's forward pass, ms.
    pub latency_burn_ms: f64,
    /// Median latency of one prediction on the onboard engine in int8
    /// arithmetic, ms.
    pub latency_int8_ms: f64,
}

/// The size in bytes of a network's weights file in `format`: the file
/// `marsloc export` writes (int8: per-output-channel scales, see
/// [`marsloc_core::model::weights`]).
pub fn encoded_size(net: &SiameseNet, format: WeightFormat) -> Result<usize> {
    let bytes = store::weights_bytes(net)?;
    let tensors = marsloc_core::model::weights::parse_safetensors(&bytes)
        .map_err(|e| Error::Training(format!("cannot re-read the weights: {e}")))?;
    let encoded = marsloc_core::model::weights::encode(&tensors, format)
        .map_err(|e| Error::Training(format!("cannot encode the weights as {format}: {e}")))?;
    Ok(encoded.len())
}

fn inputs(cfg: &ModelConfig) -> (Vec<f32>, Vec<f32>) {
    let (l, g) = (cfg.local_cells, cfg.global_cells);
    let local: Vec<f32> = (0..l * l)
        .map(|i| ((i * 7919) % 97) as f32 * 0.05)
        .collect();
    let global: Vec<f32> = (0..g * g)
        .map(|i| ((i * 104_729) % 89) as f32 * 0.05)
        .collect();
    (local, global)
}

fn median_ms(repeats: usize, mut run: impl FnMut()) -> f64 {
    for _ in 0..3 {
        run();
    }
    let mut times: Vec<f64> = (0..repeats.max(1))
        .map(|_| {
            let t = Instant::now();
            run();
            t.elapsed().as_secs_f64() * 1e3
        })
        .collect();
    times.sort_by(f64::total_cmp);
    times[times.len() / 2]
}

/// Median latency, ms, of one prediction (both branches and the
/// comparison) on the onboard engine in `arithmetic` with random weights
/// of `cfg`'s architecture.
pub fn engine_latency_ms(cfg: &ModelConfig, repeats: usize, arithmetic: Arithmetic) -> Result<f64> {
    let mut engine = Engine::random(cfg.clone(), 1)?.with_arithmetic(arithmetic);
    let (local, global) = inputs(cfg);
    let mut el = vec![0.0; engine.embedding_len(Side::Local)];
    let mut eg = vec![0.0; engine.embedding_len(Side::Global)];
    let mut failed = None;
    let ms = median_ms(repeats, || {
        let r = engine
            .embed(Side::Local, &local, &mut el)
            .and_then(|_| engine.embed(Side::Global, &global, &mut eg));
        if let Err(e) = r {
            failed = Some(e);
        }
        std::hint::black_box(engine.compare(&el, &eg));
    });
    match failed {
        Some(e) => Err(e.into()),
        None => Ok(ms),
    }
}

/// Median latency, ms, of one prediction of `net` on burn's forward pass.
pub fn latency_ms(net: &SiameseNet, cfg: &ModelConfig, repeats: usize, device: &Device) -> f64 {
    let (l, g) = (cfg.local_cells, cfg.global_cells);
    let (local, global) = inputs(cfg);
    let run = || {
        let lt = Tensor::<4>::from_data(TensorData::new(local.clone(), [1, 1, l, l]), device);
        let gt = Tensor::<4>::from_data(TensorData::new(global.clone(), [1, 1, g, g]), device);
        let _ = net.forward(lt, gt).into_data();
    };
    median_ms(repeats, run)
}

/// Measures every (alpha, layer size) pair: one branch's parameters and
/// file sizes, and a shared-weight network's prediction latency.
pub fn measure(
    alphas: &[f64],
    layer_sizes: &[usize],
    cells: usize,
    repeats: usize,
    device: &Device,
    mut progress: impl FnMut(usize, usize),
) -> Result<Vec<ResourceRow>> {
    let mut rows = Vec::new();
    let total = alphas.len() * layer_sizes.len();
    for &alpha in alphas {
        for &layer_size in layer_sizes {
            let cfg = ModelConfig {
                alpha,
                dense1: layer_size,
                shared: true,
                local_cells: cells,
                global_cells: cells,
                ..ModelConfig::default()
            };
            cfg.validate()?;
            let net = SiameseNet::new(&cfg, device);
            let mb = |b: usize| b as f64 / 1e6;
            rows.push(ResourceRow {
                alpha,
                layer_size,
                params: branch_param_count(&cfg, cells),
                size_mb_f32: mb(store::weights_bytes(&net)?.len()),
                size_mb_f16: mb(encoded_size(&net, WeightFormat::F16)?),
                size_mb_int8: mb(encoded_size(&net, WeightFormat::Int8)?),
                latency_ms: engine_latency_ms(&cfg, repeats, Arithmetic::F32)?,
                latency_burn_ms: latency_ms(&net, &cfg, repeats, device),
                latency_int8_ms: engine_latency_ms(&cfg, repeats, Arithmetic::Int8)?,
            });
            progress(rows.len(), total);
        }
    }
    Ok(rows)
}

/// The three tables as Markdown (rows: alpha, columns: layer size).
pub fn markdown(rows: &[ResourceRow], alphas: &[f64], layer_sizes: &[usize]) -> String {
    let table = |title: &str, f: &dyn Fn(&ResourceRow) -> String| {
        let mut s = format!("### {title}\n\n| alpha \\ layer size | ");
        s += &layer_sizes
            .iter()
            .map(|l| l.to_string())
            .collect::<Vec<_>>()
            .join(" | ");
        s += " |\n|---|";
        s += &"---|".repeat(layer_sizes.len());
        s += "\n";
        for &a in alphas {
            s += &format!("| {a} |");
            for &l in layer_sizes {
                let cell = rows
                    .iter()
                    .find(|r| r.alpha == a && r.layer_size == l)
                    .map(f)
                    .unwrap_or_default();
                s += &format!(" {cell} |");
            }
            s += "\n";
        }
        s + "\n"
    };
    let mut s = table("Table 4.1: parameters of one branch, millions", &|r| {
        format!("{:.2}", r.params as f64 / 1e6)
    });
    s += &table("Table 4.2: weights file size, MB (f32)", &|r| {
        format!("{:.2}", r.size_mb_f32)
    });
    s += &table("Table 4.2b: weights file size, MB (f16)", &|r| {
        format!("{:.2}", r.size_mb_f16)
    });
    s += &table("Table 4.2c: weights file size, MB (int8)", &|r| {
        format!("{:.2}", r.size_mb_int8)
    });
    s += &table(
        "Table 4.3: latency of one prediction, ms (median, onboard engine, 1 thread)",
        &|r| format!("{:.2}", r.latency_ms),
    );
    s += &table("Table 4.3b: the same on burn-flex, ms (median)", &|r| {
        format!("{:.2}", r.latency_burn_ms)
    });
    s += &table(
        "Table 4.3c: the same on the onboard engine in int8 arithmetic (int8 weights), ms (median)",
        &|r| format!("{:.2}", r.latency_int8_ms),
    );
    s
}

/// The rows as CSV.
pub fn csv(rows: &[ResourceRow]) -> String {
    let mut s = String::from(
        "alpha,layer_size,params,size_mb_f32,size_mb_f16,size_mb_int8,latency_ms,latency_burn_ms,\
         latency_int8_ms\n",
    );
    for r in rows {
        s += &format!(
            "{},{},{},{:.3},{:.3},{:.3},{:.3},{:.3},{:.3}\n",
            r.alpha,
            r.layer_size,
            r.params,
            r.size_mb_f32,
            r.size_mb_f16,
            r.size_mb_int8,
            r.latency_ms,
            r.latency_burn_ms,
            r.latency_int8_ms
        );
    }
    s
}
