//! How a network's weights start: fresh initialisations shaped for
//! shift-sensitivity, a trained model's tensors, or its backbone.

use crate::error::{Error, Result};
use crate::siamese::SiameseNet;
use crate::store;
use burn::store::{ModuleSnapshot, SafetensorsStore};
use marsloc_core::model::WEIGHTS_FILE;
use marsloc_core::netconfig::ModelConfig;
use serde::{Deserialize, Serialize};
use std::path::Path;

/// How a new run's weights start: the `[train] start` table, one choice
/// (`fresh`, `model` or `backbone`), so no option silently overrides another.
///
/// ```toml
/// [train.start.fresh]           # a random initialisation, shaped:
/// identity_residuals = true
/// blur_depthwise = true
/// mirror_global = true
/// # or: start = { model = "models/shipped" }     every tensor of a trained model
/// # or: start = { backbone = "run/model" }       its local backbone in both branches
/// ```
///
/// A resumed run ignores it: its checkpoint brings the weights.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Start {
    /// A fresh random initialisation, then the shaping steps asked for.
    Fresh(Shaping),
    /// Every tensor of a trained marsloc model (its directory or its
    /// `model.safetensors`): to fine-tune on new terrain, or to train in
    /// stages. The architecture must match `[model]`.
    Model(String),
    /// The `local.backbone.*` tensors of a trained model copied into both
    /// branches, the rest fresh (the thesis's "weights from a file"); see
    /// [`load_backbone`].
    Backbone(String),
}

impl Default for Start {
    fn default() -> Self {
        Start::Fresh(Shaping::default())
    }
}

/// The shaping steps of a fresh start, applied in this order.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct Shaping {
    /// Every residual block starts as the identity; see [`zero_residual_gammas`].
    pub identity_residuals: bool,
    /// Every depthwise 3 x 3 kernel starts as a signed blur; see [`blur_depthwise`].
    pub blur_depthwise: bool,
    /// The global branch starts as a copy of the local one; see [`mirror_global`].
    pub mirror_global: bool,
}

impl Start {
    /// Gives `net` (fresh from [`SiameseNet::new`]) its starting weights.
    pub fn apply(&self, net: &mut SiameseNet, model: &ModelConfig, seed: u64) -> Result<()> {
        match self {
            Start::Model(path) => {
                let dir = store::model_dir(Path::new(path));
                store::load_weights(net, &dir.join(WEIGHTS_FILE))
            }
            Start::Backbone(path) => {
                let dir = store::model_dir(Path::new(path));
                load_backbone(net, &dir.join(WEIGHTS_FILE))
            }
            Start::Fresh(s) => {
                if s.identity_residuals {
                    zero_residual_gammas(net, model.alpha)?;
                }
                if s.blur_depthwise {
                    blur_depthwise(net, seed)?;
                }
                if s.mirror_global {
                    mirror_global(net)?;
                }
                Ok(())
            }
        }
    }

    /// One line for a model's provenance: `fresh`, `fresh+blur_depthwise`,
    /// `model:PATH`, `backbone:PATH`.
    pub fn describe(&self) -> String {
        match self {
            Start::Model(p) => format!("model:{p}"),
            Start::Backbone(p) => format!("backbone:{p}"),
            Start::Fresh(s) => {
                let mut d = String::from("fresh");
                for (on, name) in [
                    (s.identity_residuals, "identity_residuals"),
                    (s.blur_depthwise, "blur_depthwise"),
                    (s.mirror_global, "mirror_global"),
                ] {
                    if on {
                        d += "+";
                        d += name;
                    }
                }
                d
            }
        }
    }

    /// The path a `model` or `backbone` start reads, if any.
    pub fn path_mut(&mut self) -> Option<&mut String> {
        match self {
            Start::Model(p) | Start::Backbone(p) => Some(p),
            Start::Fresh(_) => None,
        }
    }

    /// Checks the start's own fields.
    pub fn validate(&self) -> Result<()> {
        match self {
            Start::Model(p) | Start::Backbone(p) if p.trim().is_empty() => Err(Error::Config(
                "train.start: model and backbone need the path of a trained model".into(),
            )),
            _ => Ok(()),
        }
    }
}

/// The spellings before `[train] start`: `model.weights`, `train.init`,
/// `train.zero_residual`, `train.blur_init` and `train.mirror_init`, read
/// for one release (old configs, and `train.toml` of runs to resume) and
/// rewritten into `train.start` in the parsed table. Combinations whose old
/// meaning relied on one option silently overriding another are refused.
pub(crate) fn migrate_legacy_start(table: &mut toml::Table) -> Result<()> {
    let bad = |m: String| Err(Error::Config(m));
    let weights = match table.get_mut("model").and_then(|m| m.as_table_mut()) {
        Some(model) => match model.remove("weights") {
            Some(toml::Value::String(w)) if w == "scratch" => None,
            Some(toml::Value::String(w)) => Some(w),
            Some(_) => return bad("model.weights must be a string".into()),
            None => None,
        },
        None => None,
    };
    let train = table
        .entry("train")
        .or_insert_with(|| toml::Value::Table(toml::Table::new()));
    let Some(train) = train.as_table_mut() else {
        return bad("[train] must be a table".into());
    };
    let mut flag = |key: &str| -> Result<bool> {
        match train.remove(key) {
            None => Ok(false),
            Some(toml::Value::Boolean(b)) => Ok(b),
            Some(_) => Err(Error::Config(format!("train.{key} must be true or false"))),
        }
    };
    let shaping = Shaping {
        identity_residuals: flag("zero_residual")?,
        blur_depthwise: flag("blur_init")?,
        mirror_global: flag("mirror_init")?,
    };
    let init = match train.remove("init") {
        None => None,
        Some(toml::Value::String(s)) if s.is_empty() => None,
        Some(toml::Value::String(s)) => Some(s),
        Some(_) => return bad("train.init must be a path".into()),
    };
    let shaped = shaping != Shaping::default();
    let legacy = match (weights, init) {
        (None, None) if !shaped => return Ok(()),
        (None, None) => Start::Fresh(shaping),
        (Some(_), Some(_)) => {
            return bad(
                "model.weights and train.init both name a start: write one train.start".into(),
            );
        }
        (Some(_), None) | (None, Some(_)) if shaped => {
            return bad(
                "model.weights or train.init with zero_residual, blur_init or mirror_init: a trained \
                 start is not shaped; write one train.start"
                    .into(),
            );
        }
        (Some(w), None) => Start::Backbone(w),
        (None, Some(i)) => Start::Model(i),
    };
    if train.contains_key("start") {
        return bad(
            "train.start and the old start options (model.weights, train.init, zero_residual, \
                    blur_init, mirror_init) are both given: keep train.start"
                .into(),
        );
    }
    let value = toml::Value::try_from(&legacy).map_err(|e| Error::Config(e.to_string()))?;
    train.insert("start".into(), value);
    Ok(())
}

/// Copies the local-branch backbone of a marsloc model into both branches
/// (the thesis's "weights from a file" option).
pub fn load_backbone(net: &mut SiameseNet, path: &Path) -> Result<()> {
    let bytes = std::fs::read(path).map_err(|e| Error::io(path, e))?;
    let st = safetensors::SafeTensors::deserialize(&bytes)
        .map_err(|e| Error::model(path, format!("not a safetensors file: {e}")))?;
    let ours = store::tensor_shapes(net);
    let mut renamed: Vec<(String, safetensors::tensor::TensorView)> = Vec::new();
    // By name, so that the first mismatch reported is the same every run.
    let mut tensors = st.tensors();
    tensors.sort_by(|a, b| a.0.cmp(&b.0));
    for (name, view) in tensors {
        let Some(rest) = name.strip_prefix("local.backbone.") else {
            continue;
        };
        for branch in ["local", "global"] {
            let target = format!("{branch}.backbone.{rest}");
            match ours.get(&target) {
                Some(shape) if shape.as_slice() == view.shape() => {
                    renamed.push((target, view.clone()))
                }
                Some(shape) => {
                    return Err(Error::model(
                        path,
                        format!(
                            "backbone tensor {name} is {:?}, this model needs {shape:?} (another alpha?)",
                            view.shape()
                        ),
                    ));
                }
                None => {}
            }
        }
    }
    if renamed.is_empty() {
        return Err(Error::model(path, "holds no local.backbone.* tensors"));
    }
    let bytes = safetensors::serialize(renamed, None)
        .map_err(|e| Error::model(path, format!("cannot re-pack the backbone: {e}")))?;
    let mut store = SafetensorsStore::from_bytes(Some(bytes)).allow_partial(true);
    net.load_from(&mut store)
        .map_err(|e| Error::model(path, format!("cannot apply the backbone: {e}")))?;
    Ok(())
}

/// Rewrites a network's tensors through its safetensors form: `edit` gets
/// every tensor by name and returns the tensors to load back, same shape
/// (a name it returns must exist in the network; the rest keep their
/// values).
fn edit_tensors(
    net: &mut SiameseNet,
    edit: impl Fn(&str, Vec<f32>) -> Option<(String, Vec<f32>)>,
) -> Result<()> {
    let bytes = store::weights_bytes(net)?;
    let st = safetensors::SafeTensors::deserialize(&bytes)
        .map_err(|e| Error::Training(format!("cannot re-read the weights: {e}")))?;
    let mut edited: Vec<(String, Vec<usize>, Vec<u8>)> = Vec::new();
    // By name: safetensors lists its tensors in hash order, which differs
    // from process to process, and an edit that draws random numbers
    // (`blur_depthwise`) must draw them in the same order every run.
    let mut tensors = st.tensors();
    tensors.sort_by(|a, b| a.0.cmp(&b.0));
    for (name, view) in tensors {
        let values: Vec<f32> = view
            .data()
            .chunks_exact(4)
            .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
            .collect();
        if let Some((target, values)) = edit(&name, values) {
            let raw = values.iter().flat_map(|v| v.to_le_bytes()).collect();
            edited.push((target, view.shape().to_vec(), raw));
        }
    }
    if edited.is_empty() {
        return Ok(());
    }
    let views = edited
        .iter()
        .map(|(name, shape, raw)| {
            safetensors::tensor::TensorView::new(safetensors::Dtype::F32, shape.clone(), raw)
                .map(|v| (name.clone(), v))
        })
        .collect::<std::result::Result<Vec<_>, _>>()
        .map_err(|e| Error::Training(format!("cannot re-pack the weights: {e}")))?;
    let bytes = safetensors::serialize(views, None)
        .map_err(|e| Error::Training(format!("cannot re-pack the weights: {e}")))?;
    let mut store = SafetensorsStore::from_bytes(Some(bytes)).allow_partial(true);
    net.load_from(&mut store)
        .map_err(|e| Error::Training(format!("cannot load the edited weights: {e}")))?;
    Ok(())
}

/// Zero-initialises the last batch-norm scale of every residual block
/// (Goyal et al. 2017), so that each such block starts as the identity and
/// the network starts effectively shallower. Meant for the observation that
/// a randomly initialised MobileNetV2 is so sensitive to its input that a
/// 2 m shift already moves the embedding as far as an unrelated patch does;
/// measured at alpha 0.35, this alone does not change that (the stride-2
/// and expanding blocks remain).
pub fn zero_residual_gammas(net: &mut SiameseNet, alpha: f64) -> Result<()> {
    let residual: Vec<String> = crate::mobilenet::residual_blocks(alpha)
        .into_iter()
        .flat_map(|id| {
            ["local", "global"].map(|b| format!("{b}.backbone.blocks.{id}.project.bn.gamma"))
        })
        .collect();
    edit_tensors(net, |name, v| {
        residual
            .iter()
            .any(|r| r == name)
            .then(|| (name.to_string(), vec![0.0; v.len()]))
    })
}

/// Starts every depthwise 3 x 3 kernel of both backbones as the binomial
/// blur `[1 2 1]^T [1 2 1] / 16` with a random sign, plus uniform noise of
/// up to 0.025 per tap. A stride-2 depthwise convolution then low-passes before
/// it subsamples (the anti-aliasing of Zhang 2019, "Making convolutional
/// networks shift-invariant again", here only as a starting point: the
/// kernels train freely). Meant for the observation that a randomly
/// initialised MobileNetV2 aliases so strongly that a 1-2 m shift moves the
/// embedding as far as an unrelated patch does; the architecture and
/// parameter count are Keras's.
pub fn blur_depthwise(net: &mut SiameseNet, seed: u64) -> Result<()> {
    use rand::{RngExt, SeedableRng};
    const BLUR: [f32; 9] = [1.0, 2.0, 1.0, 2.0, 4.0, 2.0, 1.0, 2.0, 1.0];
    let rng = std::sync::Mutex::new(rand_chacha::ChaCha8Rng::seed_from_u64(seed ^ 0xb1u64));
    edit_tensors(net, |name, v| {
        if !(name.contains(".depthwise.conv.weight") && v.len() % 9 == 0) {
            return None;
        }
        let mut rng = rng.lock().expect("no panic holds the lock");
        // Batch norm follows every depthwise convolution, so the kernel's
        // overall scale does not matter; its shape does.
        let mut out = Vec::with_capacity(v.len());
        for _ in 0..v.len() / 9 {
            let sign = if rng.random_bool(0.5) { 1.0 } else { -1.0 };
            for b in BLUR {
                let noise: f32 = rng.random_range(-0.1f32..0.1);
                out.push(sign * (b / 16.0 + noise * 0.25));
            }
        }
        Some((name.to_string(), out))
    })
}

/// Starts the global branch as an exact copy of the local one (separate
/// weights that then train apart). Two independently initialised branches
/// map the same terrain to unrelated embeddings, so training first has to
/// align them; mirrored branches give an unshifted, undistorted pair equal
/// embeddings from step 0. No-op with shared weights.
pub fn mirror_global(net: &mut SiameseNet) -> Result<()> {
    if net.global.is_none() {
        return Ok(());
    }
    edit_tensors(net, |name, v| {
        name.strip_prefix("local.")
            .map(|rest| (format!("global.{rest}"), v))
    })
}

#[cfg(test)]
mod tests {
    use crate::train::{Shaping, Start, TrainConfig};

    fn start_of(text: &str) -> crate::error::Result<Start> {
        TrainConfig::from_toml(text, None).map(|c| c.into_inner().train.start)
    }

    #[test]
    fn one_start_table_reads_each_choice() {
        assert_eq!(start_of("").unwrap(), Start::default());
        let shaped = "[train.start.fresh]\nblur_depthwise = true\nmirror_global = true\n";
        assert_eq!(
            start_of(shaped).unwrap(),
            Start::Fresh(Shaping {
                identity_residuals: false,
                blur_depthwise: true,
                mirror_global: true
            })
        );
        assert_eq!(
            start_of("[train]\nstart = { model = \"runs/a/model\" }\n").unwrap(),
            Start::Model("runs/a/model".into())
        );
        let e = start_of("[train]\nstart = { model = \"\" }\n").unwrap_err();
        assert!(e.to_string().contains("need the path"), "{e}");
        let e = start_of("[train.start.fresh]\nblur = true\n").unwrap_err();
        assert!(e.to_string().contains("unknown field"), "{e}");
    }

    #[test]
    fn the_old_start_options_still_read_but_never_override_each_other() {
        let old = "[train]\nzero_residual = true\nblur_init = true\nmirror_init = false\n";
        assert_eq!(
            start_of(old).unwrap(),
            Start::Fresh(Shaping {
                identity_residuals: true,
                blur_depthwise: true,
                mirror_global: false
            })
        );
        assert_eq!(
            start_of("[train]\ninit = \"m/model\"\n").unwrap(),
            Start::Model("m/model".into())
        );
        assert_eq!(
            start_of("[model]\nweights = \"b/model.safetensors\"\n").unwrap(),
            Start::Backbone("b/model.safetensors".into())
        );
        // "scratch" and an empty init were the old way of saying nothing.
        let plain = "[model]\nweights = \"scratch\"\n[train]\ninit = \"\"\n";
        assert_eq!(start_of(plain).unwrap(), Start::default());
        // Where an old option used to be ignored, the config is refused.
        for conflicting in [
            "[train]\ninit = \"m\"\nblur_init = true\n",
            "[model]\nweights = \"b\"\n[train]\nzero_residual = true\n",
            "[model]\nweights = \"b\"\n[train]\ninit = \"m\"\n",
            "[train]\nblur_init = true\nstart = { model = \"m\" }\n",
        ] {
            let e = start_of(conflicting).unwrap_err();
            assert!(e.to_string().contains("train.start"), "{conflicting}: {e}");
        }
    }

    #[test]
    fn a_start_survives_the_written_train_toml() {
        let cfg = TrainConfig::from_toml(
            "[train]\nstart = { backbone = \"b/model\" }\n",
            Some(std::path::Path::new("/configs")),
        )
        .unwrap();
        assert_eq!(cfg.train.start, Start::Backbone("/configs/b/model".into()));
        let text = toml::to_string_pretty(&cfg).unwrap();
        assert_eq!(TrainConfig::from_toml(&text, None).unwrap(), cfg);
        assert_eq!(cfg.train.start.describe(), "backbone:/configs/b/model");
    }
}
