//! How much an untrained network's predicted distance already says about
//! the true shift, for each shaping of a fresh `[train] start`: the
//! measurement behind `blur_depthwise` (see `models/shipped.toml`).
//!
//! 256 pairs from synthesized terrain (clean: no noise, warp or occlusion,
//! so that only the network's own response to a shift is measured), one
//! network per start, shared branches (a shifted copy of the same terrain
//! through the same weights). Prints the correlation of the predicted
//! distance with the true one, in training mode (batch statistics) and in
//! inference mode (running statistics calibrated on the last batch), and
//! the mean prediction by shift.
//!
//! ```sh
//! cargo run --release -p marsloc-nn --example init_sensitivity [-- noisy]
//! ```

use burn::module::Module;
use burn::tensor::Device;
use marsloc_core::netconfig::{InputMode, ModelConfig, Pooling};
use marsloc_core::sim::pairs::{PairGenerator, SimConfig};
use marsloc_nn::SiameseNet;
use marsloc_nn::train::{
    DataConfig, batch_tensors, blur_depthwise, correlation, load_dem, predict_pairs,
    zero_residual_gammas,
};

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let noisy = std::env::args().any(|a| a == "noisy");
    let data = DataConfig {
        synth_cells: 1024,
        ..Default::default()
    };
    let dem = load_dem("synth:11", &data)?;
    let mut sim = SimConfig::default();
    if !noisy {
        sim.noise_m = 0.0;
        sim.perspective_scale = 0.0;
        sim.occlusion = false;
    }
    let pairs = PairGenerator::new(&dem, sim)?.batch(5, 0, 256)?;
    let truth: Vec<f32> = pairs.iter().map(|p| p.distance_m as f32).collect();
    let cfg = ModelConfig {
        input: InputMode::Symconv,
        alpha: 0.35,
        pooling: Pooling::Avg,
        shared: true,
        // Keras momentum 0: the running statistics become the last batch's.
        bn_momentum: 0.0,
        ..ModelConfig::default()
    };
    let bins = [0.0, 2.0, 5.0, 10.0, 20.0, 40.0, 100.0];
    println!(
        "{} pairs, shift std 15 m{}",
        pairs.len(),
        if noisy {
            ", noise and occlusion"
        } else {
            ", clean"
        }
    );
    println!(
        "{:<22} {:>8} {:>8}   mean predicted distance by true distance (inference mode)",
        "start", "r train", "r infer"
    );
    let header: Vec<String> = bins
        .windows(2)
        .map(|w| format!("{}-{}", w[0], w[1]))
        .collect();
    println!("{:<40}   {}", "", header.join("  "));
    for (name, blur, zero) in [
        ("plain random", false, false),
        ("identity_residuals", false, true),
        ("blur_depthwise", true, false),
        ("blur_depthwise+identity_residuals", true, true),
    ] {
        let ad = Device::flex().autodiff();
        ad.seed(1);
        let mut net = SiameseNet::new(&cfg, &ad);
        if zero {
            zero_residual_gammas(&mut net, cfg.alpha)?;
        }
        if blur {
            blur_depthwise(&mut net, 3)?;
        }
        let mut train_mode = Vec::with_capacity(pairs.len());
        for chunk in pairs.chunks(32) {
            let (l, g, _) = batch_tensors(chunk, &cfg, &ad);
            let p = net.forward(l, g).into_data().try_to_vec::<f32>();
            train_mode.extend(p.map_err(|e| format!("{e:?}"))?);
        }
        let infer = predict_pairs(&net.valid(), &pairs, &cfg, 32, &Device::flex())?;
        let means: Vec<String> = bins
            .windows(2)
            .map(|w| {
                let sel: Vec<f32> = (0..truth.len())
                    .filter(|&i| truth[i] >= w[0] as f32 && truth[i] < w[1] as f32)
                    .map(|i| infer[i])
                    .collect();
                if sel.is_empty() {
                    "-".to_string()
                } else {
                    format!("{:.1}", sel.iter().sum::<f32>() / sel.len() as f32)
                }
            })
            .collect();
        println!(
            "{name:<22} {:>8.3} {:>8.3}   {}",
            correlation(&train_mode, &truth),
            correlation(&infer, &truth),
            means.join("  ")
        );
    }
    Ok(())
}
