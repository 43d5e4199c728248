//! The network's promises: Keras's parameter counts, NaN kept out of the
//! backbone, elevation-offset blindness of `symconv`, correct gradients of
//! the partial convolutions, a loss that falls, and models on disk that
//! refuse weights of another config.

use burn::module::{Module, Param};
use burn::optim::{AdamConfig, GradientsParams};
use burn::tensor::{Device, Tensor, TensorData};
use marsloc_core::netconfig::{Comparison, InputMode, ModelConfig, Pooling};
use marsloc_nn::SiameseNet;
use marsloc_nn::input::InputLayer;
use marsloc_nn::loss::{Loss, LossKind};
use marsloc_nn::mobilenet::keras_param_count;
use marsloc_nn::params::{branch_param_count, thesis_table_4_1};
use marsloc_nn::store;
use rand::{RngExt, SeedableRng};
use rand_chacha::ChaCha8Rng;

fn device() -> Device {
    Device::flex()
}

fn tensor4(values: Vec<f32>, shape: [usize; 4], device: &Device) -> Tensor<4> {
    Tensor::from_data(TensorData::new(values, shape), device)
}

fn values(t: Tensor<4>) -> Vec<f32> {
    t.into_data().try_to_vec::<f32>().unwrap()
}

/// A bumpy map with a few NaN holes, values on a 1/64 grid (exact in f32).
fn map(rng: &mut ChaCha8Rng, n: usize, holes: bool) -> Vec<f32> {
    (0..n * n)
        .map(|i| {
            if holes && i % 17 == 3 {
                f32::NAN
            } else {
                (rng.random_range(-3200i32..3200) as f32) / 64.0
            }
        })
        .collect()
}

fn small(input: InputMode) -> ModelConfig {
    ModelConfig {
        input,
        alpha: 0.35,
        local_cells: 32,
        global_cells: 32,
        ..ModelConfig::default()
    }
}

#[test]
fn parameter_counts_equal_keras_and_thesis_table_4_1() {
    let d = device();
    for alpha in [0.35, 1.0] {
        let cfg = ModelConfig {
            alpha,
            shared: true,
            input: InputMode::Raw,
            ..ModelConfig::default()
        };
        let net = SiameseNet::new(&cfg, &d);
        // A shared, raw-input, undensed network is exactly one backbone.
        assert_eq!(
            store::value_count(&net),
            keras_param_count(alpha),
            "alpha {alpha}"
        );
    }
    assert_eq!(keras_param_count(1.0), 2_257_984);
    assert_eq!(keras_param_count(0.35), 410_208);
    // Thesis Table 4.1, millions of parameters, to two decimals.
    let thesis = [
        (1.4, [6.16, 5.26, 4.54, 4.45, 4.36]),
        (1.0, [3.54, 2.90, 2.39, 2.32, 2.26]),
        (0.75, [2.66, 2.02, 1.51, 1.45, 1.38]),
        (0.5, [1.99, 1.35, 0.83, 0.77, 0.71]),
        (0.35, [1.69, 1.05, 0.54, 0.47, 0.41]),
    ];
    let table = thesis_table_4_1();
    for (alpha, row) in thesis {
        for (j, size) in [1000, 500, 100, 50, 0].into_iter().enumerate() {
            let m = table
                .iter()
                .find(|c| c.alpha == alpha && c.layer_size == size)
                .unwrap()
                .params;
            assert_eq!(
                format!("{:.2}", m as f64 / 1e6),
                format!("{:.2}", row[j]),
                "alpha {alpha} size {size}"
            );
        }
    }
    // The architecture count agrees with an instantiated symconv branch with a dense layer.
    let cfg = ModelConfig {
        alpha: 0.5,
        dense1: 100,
        shared: true,
        ..ModelConfig::default()
    };
    assert_eq!(
        store::value_count(&SiameseNet::new(&cfg, &d)),
        branch_param_count(&cfg, 80)
    );
    // And with a cut backbone and the correlation head's two scalars.
    let cut = ModelConfig {
        alpha: 0.35,
        depth: 6,
        pooling: Pooling::None,
        comparison: Comparison::Correlation,
        ..ModelConfig::default()
    };
    assert_eq!(
        store::value_count(&SiameseNet::new(&cut, &d)),
        marsloc_nn::params::network_param_count(&cut)
    );
}

#[test]
fn nan_never_reaches_the_backbone() {
    let d = device();
    let mut rng = ChaCha8Rng::seed_from_u64(1);
    let mut m = map(&mut rng, 16, true);
    m[0] = f32::NAN;
    m[255] = f32::NAN;
    for mode in [
        InputMode::Raw,
        InputMode::Rawmask,
        InputMode::Conv,
        InputMode::Pconv,
        InputMode::Sobel,
        InputMode::Symconv,
    ] {
        let layer = InputLayer::new(mode, &d);
        let out = values(layer.forward(tensor4(m.clone(), [1, 1, 16, 16], &d)));
        assert_eq!(out.len(), 3 * 256);
        assert!(
            out.iter().all(|v| v.is_finite()),
            "{mode:?} let a NaN through"
        );
        if matches!(
            mode,
            InputMode::Pconv | InputMode::Sobel | InputMode::Symconv
        ) {
            // The window around a hole is zeroed in every channel, and so is the border.
            for c in 0..3 {
                assert_eq!(out[c * 256 + 3 + 1], 0.0, "{mode:?}"); // next to the hole at 3
                assert_eq!(out[c * 256 + 16 * 5 + 15], 0.0, "{mode:?}"); // right border
            }
            assert!(out.iter().any(|&v| v != 0.0));
        }
    }
    // A whole network on an all-NaN local map: finite prediction and gradients.
    let ad = d.autodiff();
    let net = SiameseNet::new(&small(InputMode::Symconv), &ad);
    let local = tensor4(vec![f32::NAN; 2 * 32 * 32], [2, 1, 32, 32], &ad);
    let global = tensor4(map(&mut rng, 32, false).repeat(2), [2, 1, 32, 32], &ad);
    let pred = net.forward(local, global);
    let loss =
        Loss::Wmse { scale_m: 15.0 }.forward(pred.clone(), Tensor::from_data([3.0f32, 9.0], &ad));
    let grads = loss.backward();
    let p: Vec<f32> = pred.into_data().try_to_vec::<f32>().unwrap();
    assert!(p.iter().all(|v| v.is_finite()), "{p:?}");
    let g = net
        .local
        .input
        .sym
        .as_ref()
        .unwrap()
        .val()
        .grad(&grads)
        .unwrap();
    assert!(
        g.into_data()
            .try_to_vec::<f32>()
            .unwrap()
            .iter()
            .all(|v| v.is_finite())
    );
}

#[test]
fn symconv_is_blind_to_an_elevation_offset() {
    let d = device();
    let mut rng = ChaCha8Rng::seed_from_u64(2);
    let m = map(&mut rng, 32, true);
    let shifted: Vec<f32> = m.iter().map(|v| v + 1024.0).collect();
    let layer = InputLayer::new(InputMode::Symconv, &d);
    let a = values(layer.forward(tensor4(m.clone(), [1, 1, 32, 32], &d)));
    let b = values(layer.forward(tensor4(shifted.clone(), [1, 1, 32, 32], &d)));
    assert_eq!(a, b, "the input layer saw the offset");
    // And so the whole network's prediction, bit for bit.
    let net = SiameseNet::new(&small(InputMode::Symconv), &d);
    let g = map(&mut rng, 32, false);
    let p = |l: Vec<f32>| {
        net.forward(
            tensor4(l, [1, 1, 32, 32], &d),
            tensor4(g.clone(), [1, 1, 32, 32], &d),
        )
        .into_data()
        .try_to_vec::<f32>()
        .unwrap()
    };
    assert_eq!(p(m.clone()), p(shifted));
    // A plain convolution does see it (so the test could fail).
    let conv = InputLayer::new(InputMode::Conv, &d);
    let a = values(conv.forward(tensor4(m.clone(), [1, 1, 32, 32], &d)));
    let b = values(conv.forward(tensor4(
        m.iter().map(|v| v + 1024.0).collect(),
        [1, 1, 32, 32],
        &d,
    )));
    assert_ne!(a, b);
}

/// Sum of the layer's output weighted by fixed random numbers.
fn weighted_sum(layer: &InputLayer, x: Tensor<4>, r: &[f32]) -> Tensor<1> {
    let out = layer.forward(x);
    let dims = out.dims();
    let w = tensor4(r.to_vec(), dims, &out.device());
    (out * w).sum()
}

fn scalar(t: Tensor<1>) -> f64 {
    t.into_data().try_to_vec::<f32>().unwrap()[0] as f64
}

#[test]
fn partial_convolution_gradients_match_finite_differences() {
    let d = device();
    let ad = d.clone().autodiff();
    let mut rng = ChaCha8Rng::seed_from_u64(3);
    let n = 12;
    let x = map(&mut rng, n, true);
    let r: Vec<f32> = (0..3 * n * n)
        .map(|_| rng.random_range(-1.0f32..1.0))
        .collect();
    for mode in [InputMode::Pconv, InputMode::Symconv] {
        let layer = InputLayer::new(mode, &ad);
        let xt = tensor4(x.clone(), [1, 1, n, n], &ad).require_grad();
        let loss = weighted_sum(&layer, xt.clone(), &r);
        let grads = loss.backward();
        let (weights, analytic): (Vec<f32>, Vec<f32>) = match mode {
            InputMode::Pconv => {
                let w = layer.conv.as_ref().unwrap().weight.val();
                (
                    w.to_data().try_to_vec::<f32>().unwrap(),
                    w.grad(&grads)
                        .unwrap()
                        .into_data()
                        .try_to_vec::<f32>()
                        .unwrap(),
                )
            }
            _ => {
                let w = layer.sym.as_ref().unwrap().val();
                (
                    w.to_data().try_to_vec::<f32>().unwrap(),
                    w.grad(&grads)
                        .unwrap()
                        .into_data()
                        .try_to_vec::<f32>()
                        .unwrap(),
                )
            }
        };
        let plain = layer.valid();
        let eps = 1e-2f32;
        let scale = analytic.iter().fold(1e-3f32, |m, v| m.max(v.abs())) as f64;
        for i in 0..weights.len() {
            let eval = |delta: f32| {
                let mut w = weights.clone();
                w[i] += delta;
                let mut l = plain.clone();
                match mode {
                    InputMode::Pconv => {
                        let c = l.conv.as_mut().unwrap();
                        c.weight = Param::from_tensor(tensor4(w, [3, 1, 3, 3], &d));
                    }
                    _ => {
                        l.sym = Some(Param::from_tensor(Tensor::from_data(
                            TensorData::new(w, [3, 4]),
                            &d,
                        )));
                    }
                }
                scalar(weighted_sum(&l, tensor4(x.clone(), [1, 1, n, n], &d), &r))
            };
            let fd = (eval(eps) - eval(-eps)) / (2.0 * eps as f64);
            let err = (fd - analytic[i] as f64).abs() / scale;
            assert!(
                err < 1e-3,
                "{mode:?} weight {i}: fd {fd} analytic {}",
                analytic[i]
            );
        }
        // Gradient with respect to the input, on valid cells.
        let gx: Vec<f32> = xt
            .grad(&grads)
            .unwrap()
            .into_data()
            .try_to_vec::<f32>()
            .unwrap();
        let gscale = gx.iter().fold(1e-3f32, |m, v| m.max(v.abs())) as f64;
        // The layers are linear in a valid cell's value (or nearly, for
        // symconv's rectified differences between cells 1/64 m apart), so a
        // wider step loses nothing, and it keeps the f32 rounding of the
        // summed loss (whose order burn's threads choose) under the
        // tolerance.
        let eps = 0.05f32;
        for i in (0..n * n).filter(|&i| x[i].is_finite()).step_by(7) {
            let eval = |delta: f32| {
                let mut v = x.clone();
                v[i] += delta;
                scalar(weighted_sum(&plain, tensor4(v, [1, 1, n, n], &d), &r))
            };
            let fd = (eval(eps) - eval(-eps)) / (2.0 * eps as f64);
            let err = (fd - gx[i] as f64).abs() / gscale;
            assert!(err < 1e-3, "{mode:?} input {i}: fd {fd} analytic {}", gx[i]);
        }
    }
}

#[test]
fn a_tiny_model_learns_a_fixed_batch() {
    learns_a_fixed_batch(ModelConfig {
        dropout: 0.0,
        ..small(InputMode::Symconv)
    });
}

#[test]
fn a_cut_correlation_model_learns_a_fixed_batch() {
    // Its gradient reaches the branches and the head's two scalars.
    learns_a_fixed_batch(ModelConfig {
        depth: 3,
        pooling: Pooling::None,
        comparison: Comparison::Correlation,
        ..small(InputMode::Symconv)
    });
}

fn learns_a_fixed_batch(cfg: ModelConfig) {
    cfg.validate().unwrap();
    let ad = device().autodiff();
    ad.seed(7);
    let mut rng = ChaCha8Rng::seed_from_u64(4);
    let b = 8;
    let local: Vec<f32> = (0..b).flat_map(|_| map(&mut rng, 32, true)).collect();
    let global: Vec<f32> = (0..b).flat_map(|_| map(&mut rng, 32, false)).collect();
    let truth: Vec<f32> = (0..b).map(|i| 2.0 + 3.0 * i as f32).collect();
    let mut net = SiameseNet::new(&cfg, &ad);
    let mut optim = AdamConfig::new().init();
    let loss_fn = Loss::new(LossKind::Mse, 15.0, 5.0);
    let mut losses = Vec::new();
    for _ in 0..40 {
        let pred = net.forward(
            tensor4(local.clone(), [b, 1, 32, 32], &ad),
            tensor4(global.clone(), [b, 1, 32, 32], &ad),
        );
        let loss = loss_fn.forward(
            pred,
            Tensor::from_data(TensorData::new(truth.clone(), [b]), &ad),
        );
        losses.push(scalar(loss.clone()));
        let grads = GradientsParams::from_grads(loss.backward(), &net);
        net = optim.step(3e-3, net, grads);
    }
    let first = losses[0];
    let last = losses[losses.len() - 3..].iter().sum::<f64>() / 3.0;
    assert!(
        last < 0.3 * first,
        "loss went {first} -> {last}: {losses:?}"
    );
}

#[test]
fn group_comparison_scores_every_local_against_every_global_of_its_group() {
    let d = device();
    let mut rng = ChaCha8Rng::seed_from_u64(9);
    for comparison in [
        Comparison::Euclidean,
        Comparison::Learned,
        Comparison::Correlation,
    ] {
        let cut = comparison == Comparison::Correlation;
        let cfg = ModelConfig {
            comparison,
            learn_size: 4,
            depth: if cut { 3 } else { 17 },
            pooling: if cut { Pooling::None } else { Pooling::Avg },
            ..small(InputMode::Symconv)
        };
        let net = SiameseNet::new(&cfg, &d);
        let (groups, k) = (2, 3);
        let b = groups * k;
        let local: Vec<f32> = (0..b).flat_map(|_| map(&mut rng, 32, true)).collect();
        let global: Vec<f32> = (0..b).flat_map(|_| map(&mut rng, 32, false)).collect();
        let el = net.embed_local(tensor4(local.clone(), [b, 1, 32, 32], &d));
        let eg = net.embed_global(tensor4(global.clone(), [b, 1, 32, 32], &d));
        let all = net
            .compare_groups(el, eg, k)
            .into_data()
            .try_to_vec::<f32>()
            .unwrap();
        assert_eq!(all.len(), groups * k * k);
        let one = |i: usize, j: usize| -> f32 {
            let n = 32 * 32;
            net.forward(
                tensor4(local[i * n..(i + 1) * n].to_vec(), [1, 1, 32, 32], &d),
                tensor4(global[j * n..(j + 1) * n].to_vec(), [1, 1, 32, 32], &d),
            )
            .into_data()
            .try_to_vec::<f32>()
            .unwrap()[0]
        };
        for g in 0..groups {
            for i in 0..k {
                for j in 0..k {
                    let want = one(g * k + i, g * k + j);
                    let got = all[g * k * k + i * k + j];
                    assert!(
                        (got - want).abs() <= 1e-4 * want.abs().max(1.0),
                        "{comparison:?} group {g} local {i} global {j}: {got} against {want}"
                    );
                }
            }
        }
    }
}

#[test]
fn models_round_trip_and_refuse_a_foreign_config() {
    let d = device();
    let dir = tempfile::tempdir().unwrap();
    let cfg = ModelConfig {
        comparison: Comparison::Learned,
        learn_size: 16,
        pooling: Pooling::Max,
        dense1: 32,
        ..small(InputMode::Pconv)
    };
    let net = SiameseNet::new(&cfg, &d);
    let file = marsloc_core::model::ModelFile {
        format: marsloc_core::model::MODEL_FORMAT.into(),
        model: cfg.clone(),
        scale_m: 15.0,
        resolution: None,
        training: Default::default(),
        calibration: None,
    };
    store::save(dir.path(), &net, &file).unwrap();
    let (back, file_back) = store::load(dir.path(), &d).unwrap();
    assert_eq!(file_back, file);
    let mut rng = ChaCha8Rng::seed_from_u64(5);
    let l = map(&mut rng, 32, true);
    let g = map(&mut rng, 32, false);
    let run = |n: &SiameseNet| {
        n.forward(
            tensor4(l.clone(), [1, 1, 32, 32], &d),
            tensor4(g.clone(), [1, 1, 32, 32], &d),
        )
        .into_data()
        .try_to_vec::<f32>()
        .unwrap()
    };
    assert_eq!(run(&net), run(&back));
    // The same weights under a config with another width are refused, naming the tensor.
    let mut wrong = file.clone();
    wrong.model.alpha = 0.5;
    std::fs::write(
        dir.path().join("model.toml"),
        toml::to_string(&wrong).unwrap(),
    )
    .unwrap();
    let e = store::load(dir.path(), &d).unwrap_err().to_string();
    assert!(
        e.contains("model.safetensors") && e.contains("do not match"),
        "{e}"
    );
    // Garbage weights are refused too.
    std::fs::write(
        dir.path().join("model.toml"),
        toml::to_string(&file).unwrap(),
    )
    .unwrap();
    std::fs::write(dir.path().join("model.safetensors"), b"not safetensors").unwrap();
    let e = store::load(dir.path(), &d).unwrap_err().to_string();
    assert!(e.contains("not a safetensors file"), "{e}");
}

#[test]
fn a_backbone_from_a_file_seeds_both_branches() {
    let d = device();
    let dir = tempfile::tempdir().unwrap();
    let cfg = small(InputMode::Symconv);
    let donor = SiameseNet::new(&cfg, &d);
    let file = marsloc_core::model::ModelFile {
        format: marsloc_core::model::MODEL_FORMAT.into(),
        model: cfg.clone(),
        scale_m: 15.0,
        resolution: None,
        training: Default::default(),
        calibration: None,
    };
    store::save(dir.path(), &donor, &file).unwrap();
    let mut net = SiameseNet::new(&cfg, &d);
    let mut rng = ChaCha8Rng::seed_from_u64(9);
    let x = tensor4(map(&mut rng, 32, false), [1, 1, 32, 32], &d);
    let three = Tensor::cat(vec![x.clone(), x.clone(), x], 1);
    let features = |b: &marsloc_nn::mobilenet::MobileNetV2| values(b.forward(three.clone()));
    assert_ne!(
        features(&net.local.backbone),
        features(&donor.local.backbone)
    );
    marsloc_nn::train::load_backbone(&mut net, &dir.path().join("model.safetensors")).unwrap();
    assert_eq!(
        features(&net.local.backbone),
        features(&donor.local.backbone)
    );
    assert_eq!(
        features(&net.global.as_ref().unwrap().backbone),
        features(&donor.local.backbone)
    );
    // Another width is refused with the tensor named.
    let mut wide = SiameseNet::new(&ModelConfig { alpha: 0.5, ..cfg }, &d);
    let e = marsloc_nn::train::load_backbone(&mut wide, &dir.path().join("model.safetensors"))
        .unwrap_err()
        .to_string();
    assert!(e.contains("another alpha"), "{e}");
}

/// Values of one tensor of a network, by name.
fn tensor_values(net: &SiameseNet, name: &str) -> Vec<f32> {
    let bytes = store::weights_bytes(net).unwrap();
    let st = safetensors::SafeTensors::deserialize(&bytes).unwrap();
    let view = st.tensor(name).unwrap();
    view.data()
        .chunks_exact(4)
        .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
        .collect()
}

#[test]
fn start_options_mirror_the_branches_and_zero_residual_scales() {
    let ad = device().autodiff();
    ad.seed(3);
    let cfg = small(InputMode::Symconv);
    let mut net = SiameseNet::new(&cfg, &ad);
    let mut rng = ChaCha8Rng::seed_from_u64(5);
    let x: Vec<f32> = (0..4).flat_map(|_| map(&mut rng, 32, true)).collect();
    // Training mode (batch statistics), where random branches really differ.
    let gap = |net: &SiameseNet| {
        let l = net.embed_local(tensor4(x.clone(), [4, 1, 32, 32], &ad));
        let g = net.embed_global(tensor4(x.clone(), [4, 1, 32, 32], &ad));
        let d: Vec<f32> = (l - g).abs().into_data().try_to_vec().unwrap();
        d.into_iter().fold(0.0f32, f32::max)
    };
    assert!(gap(&net) > 1e-3, "separate random branches should differ");
    marsloc_nn::train::mirror_global(&mut net).unwrap();
    assert!(gap(&net) < 1e-6, "mirrored branches: {}", gap(&net));

    marsloc_nn::train::zero_residual_gammas(&mut net, cfg.alpha).unwrap();
    let residual = marsloc_nn::mobilenet::residual_blocks(cfg.alpha);
    assert!(!residual.is_empty() && !residual.contains(&1));
    for branch in ["local", "global"] {
        for id in &residual {
            let g = tensor_values(
                &net,
                &format!("{branch}.backbone.blocks.{id}.project.bn.gamma"),
            );
            assert!(g.iter().all(|&v| v == 0.0), "{branch} block {id}");
        }
        // Block 1 changes the channel count: no residual, scale untouched.
        let g = tensor_values(
            &net,
            &format!("{branch}.backbone.blocks.1.project.bn.gamma"),
        );
        assert!(g.iter().all(|&v| v == 1.0));
    }
}

#[test]
fn blur_depthwise_makes_every_depthwise_kernel_a_signed_blur() {
    let ad = device().autodiff();
    let cfg = small(InputMode::Symconv);
    let mut net = SiameseNet::new(&cfg, &ad);
    marsloc_nn::train::blur_depthwise(&mut net, 7).unwrap();
    let names: Vec<String> = store::tensor_shapes(&net)
        .into_keys()
        .filter(|n| n.contains(".depthwise.conv.weight"))
        .collect();
    assert!(names.len() >= 2 * 16, "{names:?}");
    let mut signs = [0usize; 2];
    for name in &names {
        for k in tensor_values(&net, name).chunks_exact(9) {
            let s = k[4].signum();
            signs[(s > 0.0) as usize] += 1;
            // Centre 4/16, edges 2/16, corners 1/16, each within 0.025.
            for (v, b) in k.iter().zip([1.0, 2.0, 1.0, 2.0, 4.0, 2.0, 1.0, 2.0, 1.0]) {
                assert!((v * s - b / 16.0).abs() <= 0.025 + 1e-6, "{name}: {k:?}");
            }
        }
    }
    assert!(signs[0] > 100 && signs[1] > 100, "random signs: {signs:?}");
}

#[test]
fn the_shipped_thesis_configs_parse_and_each_stage_starts_from_the_one_before() {
    use marsloc_core::engine::Engine;
    use marsloc_nn::train::{Start, TrainConfig};
    let models = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../../models");
    let read_in = |dir: &std::path::Path, name: &str| {
        let text = std::fs::read_to_string(dir.join(name)).unwrap();
        TrainConfig::from_toml(&text, Some(dir)).unwrap_or_else(|e| panic!("{name}: {e}"))
    };
    let read = |name: &str| read_in(&models, name);
    let stage1 = read("shipped_stage1.toml");
    let stage2 = read("shipped_stage2.toml");
    assert_eq!(stage1.model, stage2.model);
    assert_eq!(stage1.data.train, stage2.data.train);
    assert_ne!(stage1.seed, stage2.seed, "stage 2 sees new pairs");
    let start_of = |cfg: &TrainConfig, stage: &str| {
        let Start::Model(dir) = &cfg.train.start else {
            panic!("{stage} starts from a model");
        };
        Engine::load(std::path::Path::new(dir))
            .unwrap()
            .fingerprint()
    };
    let first = Engine::load(&models.join("shipped_stage1")).unwrap();
    assert_eq!(start_of(&stage2, "stage 2"), first.fingerprint());
    let second = Engine::load(&models.join("shipped_stage2")).unwrap();
    assert_ne!(second.fingerprint(), first.fingerprint());
    // Stage 3 (an experiment's config) starts from stage 2.
    let stage3 = read_in(&models.join("../experiments/shipped_stage3"), "stage3.toml");
    assert_eq!(start_of(&stage3, "stage 3"), second.fingerprint());
    // Stage 5 starts from stage 3 with the same network, on new pairs.
    let stage5 = read("shipped_stage5.toml");
    assert_eq!(stage5.model, stage2.model);
    assert_ne!(stage5.seed, stage2.seed);
    let third = Engine::load(&models.join("shipped_stage3")).unwrap();
    assert_eq!(start_of(&stage5, "stage 5"), third.fingerprint());
    let fifth = Engine::load(&models.join("shipped_stage5")).unwrap();
    assert_ne!(fifth.fingerprint(), third.fingerprint());
    // The shipped model keeps stage 5's first six blocks and compares the
    // feature maps by correlation: its backbone starts from stage 5's.
    let shipped = read("shipped.toml");
    assert_eq!(shipped.model.depth, 6);
    assert_eq!(shipped.model.comparison, Comparison::Correlation);
    let Start::Backbone(dir) = &shipped.train.start else {
        panic!("the shipped model starts from a backbone");
    };
    assert_eq!(
        Engine::load(std::path::Path::new(dir))
            .unwrap()
            .fingerprint(),
        fifth.fingerprint()
    );
    let now = Engine::load(&models.join("shipped")).unwrap();
    assert_eq!(now.config(), &shipped.model);
}
