//! The shipped model (`models/shipped/`) re-encoded as f16 and int8: the
//! files are smaller and the onboard engine's predictions stay close to the
//! f32 model's on simulated rover pairs. Measured on the trained model on
//! purpose: a random network amplifies rounding far more than a trained one.

use marsloc_core::engine::Engine;
use marsloc_core::model::weights::read_safetensors;
use marsloc_core::model::weights::{WeightFormat, encode};
use marsloc_core::sim::pairs::{PairGenerator, SimConfig};
use marsloc_core::sim::terrain::{TerrainConfig, synthesize};
use std::path::PathBuf;

fn shipped() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../models/shipped")
}

#[test]
fn f16_and_int8_copies_of_the_shipped_model_predict_nearly_the_same() {
    let dir = shipped();
    let mut f32_engine = Engine::load(&dir).unwrap();
    let tensors = read_safetensors(&dir.join("model.safetensors")).unwrap();
    // The tensors' bytes, without the header of names and shapes (which
    // every format keeps whole, and which is 13 % of the shipped file).
    let payload = |bytes: &[u8]| {
        let header = u64::from_le_bytes(bytes[..8].try_into().unwrap()) as usize;
        (bytes.len() - 8 - header) as f64
    };
    let f32_len = payload(&std::fs::read(dir.join("model.safetensors")).unwrap());
    let terrain = synthesize(&TerrainConfig {
        width: 400,
        height: 400,
        seed: 77,
        ..TerrainConfig::default()
    })
    .unwrap();
    let pairs = PairGenerator::new(&terrain, SimConfig::default())
        .unwrap()
        .batch(3, 0, 24)
        .unwrap();
    let want: Vec<f32> = pairs
        .iter()
        .map(|p| f32_engine.predict(&p.local, &p.global).unwrap())
        .collect();
    let mean = want.iter().sum::<f32>() / want.len() as f32;
    // (format, at least this many times smaller, largest error over the mean)
    for (format, smaller, tolerance) in [
        (WeightFormat::F16, 1.95, 0.01),
        // int8 codes the 1 x 1 layers; the rest stays f32 (depthwise,
        // batch norm, the stem: about a quarter of the bytes of the shipped
        // six-block branches).
        (WeightFormat::Int8, 2.0, 0.08),
    ] {
        let out = tempfile::tempdir().unwrap();
        let bytes = encode(&tensors, format).unwrap();
        std::fs::write(out.path().join("model.safetensors"), &bytes).unwrap();
        std::fs::copy(dir.join("model.toml"), out.path().join("model.toml")).unwrap();
        let ratio = f32_len / payload(&bytes);
        assert!(ratio >= smaller, "{format}: only {ratio:.2}x smaller");
        let mut engine = Engine::load(out.path()).unwrap();
        let worst = pairs
            .iter()
            .zip(&want)
            .map(|(p, w)| (engine.predict(&p.local, &p.global).unwrap() - w).abs())
            .fold(0.0f32, f32::max);
        eprintln!("{format}: {ratio:.2}x smaller, worst error {worst:.3} m (mean {mean:.1} m)");
        assert!(worst > 0.0, "{format}: the copy should not be exact");
        assert!(
            worst <= tolerance * mean,
            "{format}: off by {worst} m, mean {mean} m"
        );
    }
}

#[test]
fn the_shipped_network_accepts_only_fixes_it_predicts_within_its_calibrated_distance() {
    use marsloc_core::localize::{Acceptance, localize};
    use marsloc_core::matching::Matcher;
    use marsloc_core::matching::net::{MAX_PREDICTED_DISTANCE_M, NetMatcher, distance_score};
    use marsloc_core::search::Search;
    use marsloc_core::window::window_at_world;
    let engine = Engine::load(&shipped()).unwrap();
    let bar = engine
        .calibration()
        .expect("the shipped model is calibrated")
        .max_distance_m;
    // Calibration never sets the bar above the cap (it may reach it).
    assert!(bar > 0.0 && bar <= MAX_PREDICTED_DISTANCE_M, "{bar}");
    let matcher = NetMatcher::new(engine);
    let floor = matcher.min_score_floor();
    assert!(
        (floor - (1.0 - (bar / 15.0).tanh()) as f32).abs() < 1e-6,
        "{floor}"
    );
    assert_eq!(floor, distance_score(bar, 15.0));
    let terrain = synthesize(&TerrainConfig {
        width: 320,
        height: 320,
        seed: 8,
        ..TerrainConfig::default()
    })
    .unwrap();
    let truth = (160.0, 160.0);
    let local = window_at_world(&terrain, truth.0, truth.1, 80, 80).unwrap();
    // A lenient base threshold: the network's own floor still applies.
    let lenient = Acceptance {
        min_score: 0.0,
        ..Acceptance::default()
    };
    let (fix, _) = localize(
        &matcher,
        &local,
        &terrain,
        (truth.0 + 12.0, truth.1 - 9.0),
        100.0,
        &Search::FULL,
        &lenient,
    )
    .unwrap();
    let error = (fix.x - truth.0).hypot(fix.y - truth.1);
    if fix.score < floor {
        assert!(!fix.accepted);
        let reason = fix.reason.unwrap().to_string();
        assert!(
            reason.contains(&format!("threshold {floor:.3}")),
            "{reason}"
        );
    } else {
        assert!(fix.accepted || fix.distinctiveness < lenient.min_distinctiveness);
    }
    assert!(!fix.accepted || error < 5.0, "accepted {error:.1} m off");
}
