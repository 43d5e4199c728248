//! Training throughput of the Siamese network on burn-flex: pairs per
//! second of full training steps (forward, WMSE, backward, Adam), for the
//! thesis's chosen model at alpha 0.35 and 1.0, 80 x 80, batch 32: with
//! the crate's own layer formulations (`marsloc_nn::ops`: depthwise
//! convolution, 1 x 1 layers as matrix products, batch norm with ReLU6,
//! the stem's full convolution; what training uses) and, in the same run, with them replaced one by one
//! by burn's own layers.
//!
//! `cargo bench -p marsloc-nn --bench train_throughput [-- STEPS]` prints a
//! Markdown table (`--alpha A` keeps one width, `--own-only` the first row); `bench/train.sh` runs it beside Keras on TensorFlow.
//! Inputs are real pairs from the simulation (synthesized terrain), made
//! before timing so the table is the network's cost alone.

use burn::optim::{AdamConfig, GradientsParams};
use burn::tensor::Device;
use marsloc_core::netconfig::ModelConfig;
use marsloc_core::sim::pairs::{PairGenerator, SimConfig};
use marsloc_core::sim::terrain::{TerrainConfig, synthesize};
use marsloc_nn::SiameseNet;
use marsloc_nn::loss::Loss;
use marsloc_nn::train::batch_tensors;
use std::time::Instant;

fn main() {
    // SAFETY: first thing in `main`, before any other thread exists. As
    // `marsloc train` does, so the table measures its path.
    unsafe { marsloc_nn::allocator::keep_freed_memory() };
    // `train_throughput [STEPS] [--alpha A] [--own-only]`: the two flags
    // keep one width or the own-operations row alone, for paired runs.
    let args: Vec<String> = std::env::args().skip(1).collect();
    let flag = |name: &str| args.iter().position(|a| a == name);
    const WIDTHS: [f64; 2] = [0.35, 1.0];
    let alpha_only: Option<f64> =
        flag("--alpha").map(|i| match args.get(i + 1).and_then(|a| a.parse().ok()) {
            Some(a) if WIDTHS.contains(&a) => a,
            _ => {
                eprintln!(
                    "train_throughput: --alpha takes one of the benchmark's widths, 0.35 or 1.0"
                );
                std::process::exit(2);
            }
        });
    let own_only = flag("--own-only").is_some();
    let steps: usize = (0..args.len())
        .filter(|&i| i == 0 || args[i - 1] != "--alpha")
        .find_map(|i| args[i].parse().ok())
        .unwrap_or(8);
    let batch = 32;
    let dem = synthesize(&TerrainConfig {
        width: 512,
        height: 512,
        seed: 1,
        ..TerrainConfig::default()
    })
    .expect("terrain");
    let generator = PairGenerator::new(&dem, SimConfig::default()).expect("generator");
    let pairs = generator.batch(1, 0, batch).expect("pairs");
    let threads = rayon::current_num_threads();
    println!("| model | threads | batch | pairs/s | ms/step |");
    println!("|---|---|---|---|---|");
    use marsloc_nn::ops::OwnOps;
    let variants = [
        (OwnOps::ALL, "own ops"),
        (
            OwnOps {
                norm: false,
                full: false,
                ..OwnOps::ALL
            },
            "own depthwise and 1x1, burn's batch norm and stem",
        ),
        (
            OwnOps {
                norm: false,
                pointwise: false,
                full: false,
                ..OwnOps::ALL
            },
            "own depthwise only",
        ),
        (OwnOps::NONE, "burn's layers"),
    ];
    let alphas = WIDTHS
        .into_iter()
        .filter(|a| alpha_only.is_none_or(|o| o == *a));
    for alpha in alphas {
        for (ops, layers) in variants
            .into_iter()
            .take(if own_only { 1 } else { variants.len() })
        {
            marsloc_nn::ops::set_own_ops(ops);
            let cfg = ModelConfig {
                alpha,
                ..ModelConfig::default()
            };
            let ad = Device::flex().autodiff();
            let mut net = SiameseNet::new(&cfg, &ad);
            let mut optim = AdamConfig::new().with_epsilon(1e-7).init();
            let loss = Loss::Wmse { scale_m: 15.0 };
            let mut step = |net: SiameseNet| {
                let (l, g, t) = batch_tensors(&pairs, &cfg, &ad);
                let value = loss.forward(net.forward(l, g), t);
                let grads = GradientsParams::from_grads(value.backward(), &net);
                optim.step(1e-3, net, grads)
            };
            net = step(net); // warm-up: allocations, kernel selection
            let t0 = Instant::now();
            for _ in 0..steps {
                net = step(net);
            }
            let secs = t0.elapsed().as_secs_f64();
            println!(
                "| marsloc burn-flex ({layers}), alpha {alpha} | {threads} | {batch} | {:.1} | {:.0} |",
                (steps * batch) as f64 / secs,
                1e3 * secs / steps as f64
            );
            drop(net);
        }
    }
}
