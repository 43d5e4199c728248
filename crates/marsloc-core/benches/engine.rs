//! Latency and throughput of the onboard engine on one Siamese branch
//! (MobileNetV2, avg pooling; 80 x 80), 1 thread, with the thesis's symconv
//! input and with the plain input (the raw elevation, NaN as 0, in three
//! channels).
//!
//! Each row runs in f32 and in int8 arithmetic (the pointwise layers of a
//! model with int8 weights, `engine::quant`).
//!
//! `cargo bench -p marsloc-core --bench engine [-- REPEATS]` prints a
//! Markdown table and writes the simulated local maps it timed to
//! `target/engine-bench-input.f32`, which `bench/engine.sh` hands to
//! TensorFlow Lite so that both run on the same input.

use marsloc_core::engine::{Arithmetic, Engine, Side};
use marsloc_core::netconfig::{InputMode, ModelConfig};
use marsloc_core::sim::pairs::{PairGenerator, SimConfig};
use marsloc_core::sim::terrain::{TerrainConfig, synthesize};
use std::time::Instant;

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}

fn main() {
    let repeats: usize = std::env::args()
        .skip(1)
        .find_map(|a| a.parse().ok())
        .unwrap_or(200);
    let dem = synthesize(&TerrainConfig {
        width: 512,
        height: 512,
        seed: 5,
        ..TerrainConfig::default()
    })
    .expect("terrain");
    let generator = PairGenerator::new(&dem, SimConfig::default()).expect("generator");
    let pairs = generator.batch(3, 0, 16).expect("pairs");
    let one: Vec<f32> = pairs.iter().flat_map(|p| p.local.iter().copied()).collect();
    let path = std::path::Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("../../target/engine-bench-input.f32");
    let bytes: Vec<u8> = one.iter().flat_map(|v| v.to_le_bytes()).collect();
    std::fs::write(&path, bytes).expect("bench input");
    let hw = 80 * 80;
    println!("| path | input | alpha | batch | median ms | embeddings/s |");
    println!("|---|---|---|---|---|---|");
    for (input, name) in [(InputMode::Symconv, "symconv"), (InputMode::Raw, "plain")] {
        for alpha in [0.35, 1.0] {
            let cfg = ModelConfig {
                alpha,
                input,
                ..ModelConfig::default()
            };
            for (batch, arithmetic) in [1usize, 256]
                .into_iter()
                .flat_map(|b| [(b, Arithmetic::F32), (b, Arithmetic::Int8)])
            {
                // ENGINE_BENCH_ONLY=INPUT:ALPHA:BATCH times one f32 row,
                // INPUT:ALPHA:BATCH:int8 its int8 row (for profiling and
                // bench/engine.sh).
                let key = match arithmetic {
                    Arithmetic::F32 => format!("{name}:{alpha}:{batch}"),
                    Arithmetic::Int8 => format!("{name}:{alpha}:{batch}:int8"),
                };
                if let Ok(only) = std::env::var("ENGINE_BENCH_ONLY")
                    && only != key
                {
                    continue;
                }
                let mut engine = Engine::random(cfg.clone(), 1)
                    .expect("engine")
                    .with_arithmetic(arithmetic);
                if let Some(c) = std::env::var("ENGINE_BENCH_CHUNK")
                    .ok()
                    .and_then(|c| c.parse().ok())
                {
                    engine = engine.with_chunk(c);
                }
                let maps: Vec<f32> = one.iter().copied().cycle().take(batch * hw).collect();
                let mut out = vec![0.0; batch * engine.embedding_len(Side::Local)];
                engine.embed(Side::Local, &maps, &mut out).expect("embed");
                let n = if batch == 1 {
                    repeats
                } else {
                    (repeats / 40).max(3)
                };
                let times: Vec<f64> = (0..n)
                    .map(|_| {
                        let t0 = Instant::now();
                        engine.embed(Side::Local, &maps, &mut out).expect("embed");
                        t0.elapsed().as_secs_f64()
                    })
                    .collect();
                let ms = median(times) * 1e3;
                let path = match arithmetic {
                    Arithmetic::F32 => "marsloc engine, 1 thread",
                    Arithmetic::Int8 => "marsloc engine int8, 1 thread",
                };
                println!(
                    "| {path} | {name} | {alpha} | {batch} | {ms:.3} | {:.0} |",
                    batch as f64 / ms * 1e3
                );
            }
        }
    }
}
