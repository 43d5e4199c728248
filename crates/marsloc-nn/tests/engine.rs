//! The onboard engine (`marsloc_core::engine`, no burn) against burn's
//! forward pass, option by option, on random weights and inputs.
//!
//! An untrained MobileNetV2 with default batch-norm statistics maps every
//! input to nearly the same embedding, which would make any comparison
//! vacuous. So each network first runs one training-mode batch with Keras
//! momentum 0 (the running statistics become that batch's statistics, so
//! every layer carries a signal of order 1), then every batch-norm scale,
//! shift, mean and variance is perturbed at random. The test also checks
//! that the embeddings of different inputs really differ.

use burn::module::Module;
use burn::tensor::{Device, Tensor, TensorData};
use marsloc_core::engine::{Engine, Side};
use marsloc_core::model::{MODEL_FORMAT, ModelFile};
use marsloc_core::netconfig::{Activation, Comparison, InputMode, ModelConfig, Pooling};
use marsloc_nn::SiameseNet;
use marsloc_nn::store;
use rand::{RngExt, SeedableRng};
use rand_chacha::ChaCha8Rng;

fn maps(rng: &mut ChaCha8Rng, n: usize, cells: usize) -> Vec<f32> {
    (0..n * cells * cells)
        .map(|i| {
            if i % 23 == 5 {
                f32::NAN
            } else {
                rng.random_range(-4.0f32..4.0)
            }
        })
        .collect()
}

fn tensor(v: &[f32], n: usize, cells: usize, device: &Device) -> Tensor<4> {
    Tensor::from_data(TensorData::new(v.to_vec(), [n, 1, cells, cells]), device)
}

fn to_vec<const D: usize>(t: Tensor<D>) -> Vec<f32> {
    t.into_data().try_to_vec::<f32>().unwrap()
}

/// A network with well-scaled, randomised batch-norm statistics.
fn random_net(cfg: &ModelConfig, seed: u64) -> SiameseNet {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let ad = Device::flex().autodiff();
    ad.seed(seed);
    let calib = ModelConfig {
        bn_momentum: 0.0,
        ..cfg.clone()
    };
    let mut net = SiameseNet::new(&calib, &ad);
    deterministic_weights(&mut net, &mut rng);
    let n = 6;
    let l = maps(&mut rng, n, cfg.local_cells);
    let g = maps(&mut rng, n, cfg.global_cells);
    let _ = net.forward(
        tensor(&l, n, cfg.local_cells, &ad),
        tensor(&g, n, cfg.global_cells, &ad),
    );
    let plain = net.valid();
    let bytes = store::weights_bytes(&plain).unwrap();
    let st = safetensors::SafeTensors::deserialize(&bytes).unwrap();
    let mut owned: Vec<(String, Vec<usize>, Vec<f32>)> = Vec::new();
    for (name, view) in st.tensors() {
        let mut v: Vec<f32> = view
            .data()
            .chunks_exact(4)
            .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
            .collect();
        for x in v.iter_mut() {
            if name.ends_with("bn.gamma") {
                *x *= rng.random_range(0.6f32..1.4);
            } else if name.ends_with("bn.beta") {
                *x += rng.random_range(-0.3f32..0.3);
            } else if name.ends_with("running_mean") {
                *x += rng.random_range(-0.1f32..0.1);
            } else if name.ends_with("running_var") {
                *x *= rng.random_range(0.7f32..1.3);
            } else if name.ends_with("input.sym")
                || name.contains("dense")
                || name.contains("head.")
            {
                *x += rng.random_range(-0.05f32..0.05);
            }
        }
        owned.push((name.to_string(), view.shape().to_vec(), v));
    }
    let bytes: Vec<Vec<u8>> = owned
        .iter()
        .map(|(_, _, v)| v.iter().flat_map(|x| x.to_le_bytes()).collect())
        .collect();
    let views: Vec<(String, safetensors::tensor::TensorView)> = owned
        .iter()
        .zip(&bytes)
        .map(|((name, shape, _), b)| {
            (
                name.clone(),
                safetensors::tensor::TensorView::new(safetensors::Dtype::F32, shape.clone(), b)
                    .unwrap(),
            )
        })
        .collect();
    let packed = safetensors::serialize(views, None).unwrap();
    let mut out = SiameseNet::new(cfg, &Device::flex());
    store::load_weights_bytes(&mut out, packed, std::path::Path::new("random")).unwrap();
    out
}

/// Replaces every convolution and dense weight and bias by Glorot-uniform
/// values from `rng`. burn draws its initial weights from one process-wide
/// generator, which tests running in parallel threads share, so without
/// this a test's network would depend on the interleaving.
fn deterministic_weights(net: &mut SiameseNet, rng: &mut ChaCha8Rng) {
    let bytes = store::weights_bytes(net).unwrap();
    let st = safetensors::SafeTensors::deserialize(&bytes).unwrap();
    let mut owned: Vec<(String, Vec<usize>, Vec<u8>)> = Vec::new();
    for (name, view) in st.tensors() {
        let shape = view.shape().to_vec();
        let n: usize = shape.iter().product();
        let (fan_in, fan_out) = match shape.as_slice() {
            [o, i, kh, kw] => (i * kh * kw, o * kh * kw),
            [i, o] => (*i, *o),
            [o] => (*o, *o),
            _ => (n, n),
        };
        let is_bn = name.contains(".bn.");
        let values: Vec<f32> = if !is_bn && name.ends_with("weight") {
            let b = (6.0 / (fan_in + fan_out) as f64).sqrt() as f32;
            (0..n).map(|_| rng.random_range(-b..b)).collect()
        } else if !is_bn && name.ends_with("bias") {
            (0..n).map(|_| rng.random_range(-0.05f32..0.05)).collect()
        } else {
            continue;
        };
        owned.push((
            name.to_string(),
            shape,
            values.iter().flat_map(|x| x.to_le_bytes()).collect(),
        ));
    }
    let views: Vec<(String, safetensors::tensor::TensorView)> = owned
        .iter()
        .map(|(name, shape, b)| {
            let v = safetensors::tensor::TensorView::new(safetensors::Dtype::F32, shape.clone(), b);
            (name.clone(), v.unwrap())
        })
        .collect();
    let packed = safetensors::serialize(views, None).unwrap();
    let mut store = burn::store::SafetensorsStore::from_bytes(Some(packed)).allow_partial(true);
    use burn::store::ModuleSnapshot;
    net.load_from(&mut store).unwrap();
}

/// A model directory (as training writes it) holding `net`.
fn saved(net: &SiameseNet, cfg: &ModelConfig) -> tempfile::TempDir {
    let dir = tempfile::tempdir().unwrap();
    let file = ModelFile {
        format: MODEL_FORMAT.into(),
        model: cfg.clone(),
        scale_m: 15.0,
        resolution: None,
        training: Default::default(),
        calibration: None,
    };
    store::save(dir.path(), net, &file).unwrap();
    dir
}

fn max_rel(a: &[f32], b: &[f32]) -> f64 {
    let scale = b
        .iter()
        .fold(0.0f64, |m, v| m.max(v.abs() as f64))
        .max(1e-12);
    a.iter()
        .zip(b)
        .map(|(x, y)| (x - y).abs() as f64 / scale)
        .fold(0.0, f64::max)
}

fn check(name: &str, cfg: ModelConfig, seed: u64) {
    cfg.validate().unwrap();
    let net = random_net(&cfg, seed);
    let dir = saved(&net, &cfg);
    let mut engine = Engine::load(dir.path()).unwrap();
    let device = Device::flex();
    let mut rng = ChaCha8Rng::seed_from_u64(seed + 100);
    let n = 3;
    let l = maps(&mut rng, n, cfg.local_cells);
    let g = maps(&mut rng, n, cfg.global_cells);
    let bl = to_vec(net.embed_local(tensor(&l, n, cfg.local_cells, &device)));
    let bg = to_vec(net.embed_global(tensor(&g, n, cfg.global_cells, &device)));
    let mut el = vec![0.0; n * engine.embedding_len(Side::Local)];
    let mut eg = vec![0.0; n * engine.embedding_len(Side::Global)];
    engine.embed(Side::Local, &l, &mut el).unwrap();
    engine.embed(Side::Global, &g, &mut eg).unwrap();
    assert_eq!(el.len(), bl.len(), "{name}");
    let (rl, rg) = (max_rel(&el, &bl), max_rel(&eg, &bg));
    assert!(
        rl <= 1e-4 && rg <= 1e-4,
        "{name}: local {rl:e}, global {rg:e}"
    );
    // The comparison means something only if embeddings differ by input.
    let len = el.len() / n;
    let spread = max_rel(&bl[..len], &bl[len..2 * len]);
    assert!(
        spread > 1e-2,
        "{name}: embeddings barely depend on the input ({spread:e})"
    );
    let pred = to_vec(net.forward(
        tensor(&l, n, cfg.local_cells, &device),
        tensor(&g, n, cfg.global_cells, &device),
    ));
    let lg = engine.embedding_len(Side::Global);
    for i in 0..n {
        let (local, global) = (&el[i * len..][..len], &eg[i * lg..][..lg]);
        let p = engine.compare(local, global);
        // A search's path, the local side prepared once, gives the same.
        let prepared = engine.compare_prepared(&engine.prepare_local(local), global);
        assert_eq!(p, prepared, "{name}: prepared local side");
        // Metres: relative above 1 m, and below it 0.1 mm absolute (a
        // learned head's output is a sum of thousands of terms that largely
        // cancel, so f32 rounding alone is of that order near 0).
        let rel = ((p - pred[i]).abs() / pred[i].abs().max(1.0)) as f64;
        assert!(
            rel <= 1e-4,
            "{name}: prediction {p} against burn's {}",
            pred[i]
        );
    }
}

fn base(input: InputMode) -> ModelConfig {
    ModelConfig {
        input,
        alpha: 0.35,
        local_cells: 40,
        global_cells: 40,
        ..ModelConfig::default()
    }
}

#[test]
fn every_input_mode_equals_burn() {
    for (i, mode) in [
        InputMode::Raw,
        InputMode::Rawmask,
        InputMode::Conv,
        InputMode::Pconv,
        InputMode::Sobel,
        InputMode::Symconv,
    ]
    .into_iter()
    .enumerate()
    {
        check(&format!("{mode:?}"), base(mode), i as u64 + 1);
    }
}

#[test]
fn pooling_dense_sharing_and_heads_equal_burn() {
    let s = InputMode::Symconv;
    let cases = [
        (
            "max pooling",
            ModelConfig {
                pooling: Pooling::Max,
                ..base(s)
            },
        ),
        (
            "no pooling",
            ModelConfig {
                pooling: Pooling::None,
                ..base(s)
            },
        ),
        (
            "dense relu",
            ModelConfig {
                dense1: 24,
                dense2: 12,
                ..base(s)
            },
        ),
        (
            "dense linear, shared",
            ModelConfig {
                dense1: 16,
                activation: Activation::None,
                shared: true,
                ..base(s)
            },
        ),
        (
            "learned head",
            ModelConfig {
                comparison: Comparison::Learned,
                learn_size: 8,
                ..base(s)
            },
        ),
        (
            "learned head without hidden layer, other global size",
            ModelConfig {
                comparison: Comparison::Learned,
                global_cells: 56,
                ..base(s)
            },
        ),
        (
            "cut after 3 blocks, correlation",
            ModelConfig {
                depth: 3,
                pooling: Pooling::None,
                comparison: Comparison::Correlation,
                ..base(s)
            },
        ),
        (
            "cut after 6 blocks, average pooling, odd size",
            ModelConfig {
                depth: 6,
                local_cells: 37,
                global_cells: 37,
                ..base(s)
            },
        ),
        (
            "alpha 1.0, odd size",
            ModelConfig {
                alpha: 1.0,
                local_cells: 37,
                global_cells: 37,
                ..base(s)
            },
        ),
    ];
    for (i, (name, cfg)) in cases.into_iter().enumerate() {
        check(name, cfg, 50 + i as u64);
    }
}

#[test]
fn batches_threads_and_chunks_give_the_same_embeddings() {
    let cfg = base(InputMode::Symconv);
    let net = random_net(&cfg, 9);
    let dir = saved(&net, &cfg);
    let mut rng = ChaCha8Rng::seed_from_u64(3);
    let n = 7;
    let l = maps(&mut rng, n, 40);
    let len = 1280;
    let mut one = vec![0.0; n * len];
    let mut e = Engine::load(dir.path()).unwrap();
    for i in 0..n {
        e.embed(
            Side::Local,
            &l[i * 1600..][..1600],
            &mut one[i * len..][..len],
        )
        .unwrap();
    }
    let mut batched = vec![0.0; n * len];
    let mut e = Engine::load(dir.path())
        .unwrap()
        .with_chunk(3)
        .with_threads(2);
    e.embed(Side::Local, &l, &mut batched).unwrap();
    assert!(max_rel(&batched, &one) < 1e-5);
    // A wrong-sized input is an error, not a panic.
    assert!(e.embed(Side::Local, &l[..100], &mut batched).is_err());
}

/// The worst error of `a` against `b` relative to `b`'s root mean square
/// (an embedding's scale; single near-zero values make a per-value ratio
/// meaningless).
fn rel_rms(a: &[f32], b: &[f32]) -> f64 {
    let rms = (b.iter().map(|v| (*v as f64).powi(2)).sum::<f64>() / b.len() as f64).sqrt();
    let err = (a
        .iter()
        .zip(b)
        .map(|(x, y)| ((x - y) as f64).powi(2))
        .sum::<f64>()
        / a.len() as f64)
        .sqrt();
    err / rms.max(1e-12)
}

#[test]
fn an_int8_file_runs_int8_arithmetic_within_its_rounding_of_f32() {
    use marsloc_core::engine::Arithmetic;
    use marsloc_core::model::weights::{WeightFormat, encode, read_safetensors};
    let cfg = base(InputMode::Symconv);
    let net = random_net(&cfg, 21);
    let dir = saved(&net, &cfg);
    // The same model with int8 weights, as `marsloc export --weights int8`
    // writes it.
    let int8 = tempfile::tempdir().unwrap();
    let tensors = read_safetensors(&dir.path().join("model.safetensors")).unwrap();
    std::fs::write(
        int8.path().join("model.safetensors"),
        encode(&tensors, WeightFormat::Int8).unwrap(),
    )
    .unwrap();
    std::fs::copy(
        dir.path().join("model.toml"),
        int8.path().join("model.toml"),
    )
    .unwrap();

    let mut f32_engine = Engine::load(dir.path()).unwrap();
    let mut q = Engine::load(int8.path()).unwrap();
    assert_eq!(f32_engine.arithmetic(), Arithmetic::F32);
    assert_eq!(q.arithmetic(), Arithmetic::Int8);
    // The int8 file's weights in f32 arithmetic: the activations' rounding
    // is all that separates it from the int8 engine.
    let mut widened = Engine::load(int8.path())
        .unwrap()
        .with_arithmetic(Arithmetic::F32);
    let mut rng = ChaCha8Rng::seed_from_u64(5);
    let n = 4;
    let l = maps(&mut rng, n, 40);
    let g = maps(&mut rng, n, 40);
    let len = q.embedding_len(Side::Local);
    let run = |e: &mut Engine| {
        let (mut el, mut eg) = (vec![0.0; n * len], vec![0.0; n * len]);
        e.embed(Side::Local, &l, &mut el).unwrap();
        e.embed(Side::Global, &g, &mut eg).unwrap();
        (el, eg)
    };
    let (fl, fg) = run(&mut f32_engine);
    let (ql, qg) = run(&mut q);
    let (wl, wg) = run(&mut widened);
    let (act_l, act_g) = (rel_rms(&ql, &wl), rel_rms(&qg, &wg));
    let (all_l, all_g) = (rel_rms(&ql, &fl), rel_rms(&qg, &fg));
    // These random networks on white noise (batch norm perturbed at
    // random) amplify rounding far more than a trained one (11-15 %
    // here; the test below holds models/shipped to 2 %), so this only
    // bounds it loosely.
    assert!(
        act_l > 0.0 && act_g > 0.0,
        "int8 arithmetic changed nothing"
    );
    assert!(act_l < 0.25 && act_g < 0.25, "{act_l} {act_g}");
    assert!(all_l < 0.25 && all_g < 0.25, "{all_l} {all_g}");
    // int8 -> f32 -> int8 gives the file's codes back: the same outputs.
    let mut back = Engine::load(int8.path())
        .unwrap()
        .with_arithmetic(Arithmetic::F32)
        .with_arithmetic(Arithmetic::Int8);
    let (bl, bg) = run(&mut back);
    assert!(max_rel(&bl, &ql) < 1e-5 && max_rel(&bg, &qg) < 1e-5);
}

#[test]
fn the_shipped_model_in_int8_arithmetic_stays_within_two_percent_on_gale() {
    use marsloc_core::engine::Arithmetic;
    let root = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../..");
    let mut f = Engine::load(&root.join("models/shipped")).unwrap();
    let mut q = Engine::load(&root.join("models/shipped"))
        .unwrap()
        .with_arithmetic(Arithmetic::Int8);
    let dem = marsloc_core::io::read_dem(
        root.join("../shared/data/gale_hirise_1m.tif"),
        &Default::default(),
    )
    .unwrap()
    .raster;
    let n = 12;
    for side in [Side::Local, Side::Global] {
        let cells = f.cells(side);
        let mut maps = vec![0.0f32; n * cells * cells];
        for (i, m) in maps.chunks_exact_mut(cells * cells).enumerate() {
            for (at, v) in m.iter_mut().enumerate() {
                *v = dem.get(20 + 17 * i + at % cells, 30 + 11 * i + at / cells);
            }
        }
        let len = f.embedding_len(side);
        let (mut a, mut b) = (vec![0.0; n * len], vec![0.0; n * len]);
        f.embed(side, &maps, &mut a).unwrap();
        q.embed(side, &maps, &mut b).unwrap();
        let err = rel_rms(&b, &a);
        assert!(err > 0.0 && err < 0.02, "{side:?}: {err}");
        // Distances between neighbouring places (20 m apart, within what
        // the network was trained to tell) move by well under a metre.
        for i in 1..n {
            let d = f.compare(&a[(i - 1) * len..][..len], &a[i * len..][..len]);
            let dq = q.compare(&b[(i - 1) * len..][..len], &b[i * len..][..len]);
            assert!((d - dq).abs() < 0.5, "{side:?} {i}: {d} m, int8 {dq} m");
        }
    }
}
