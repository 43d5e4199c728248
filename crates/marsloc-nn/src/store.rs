//! Models on disk: a directory with `model.safetensors` (the weights) and
//! `model.toml` (the full [`ModelConfig`](marsloc_core::netconfig::ModelConfig) and where the model was trained).
//!
//! Tensor names are the module paths, dot-separated, all f32:
//!
//! - `local.*` is the local branch, `global.*` the global one (absent with
//!   shared weights), `head.*` the learned comparison head (absent for the
//!   Euclidean distance);
//! - in a branch: `input.conv.weight` `[3,1,3,3]` and `input.conv.bias`
//!   (`conv`, `pconv`), `input.sym` `[3,4]` (`symconv`: rows x, y, diagonal;
//!   columns a, b, c, d of `[[a,b,c],[d,0,-d],[-c,-b,-a]]`);
//!   `backbone.stem.{conv.weight,bn.*}` is Keras's `Conv1`/`bn_Conv1`,
//!   `backbone.blocks.N.{expand,depthwise,project}.{conv.weight,bn.*}` is
//!   Keras's `block_N_{expand,depthwise,project}` (block 0 has no expand),
//!   `backbone.head.*` is `Conv_1`/`Conv_1_bn`; `dense1.{weight,bias}`,
//!   `dense2.*`;
//! - batch norm: `bn.gamma`, `bn.beta`, `bn.running_mean`, `bn.running_var`;
//! - convolution weights are `[out, in/groups, kh, kw]` (PyTorch's layout;
//!   Keras's `[kh, kw, in, out]` transposed), dense weights `[in, out]`
//!   (Keras's layout).
//!
//! In Python: `safetensors.numpy.load_file("model.safetensors")` gives a dict
//! of these names. A model whose weights disagree with its `model.toml` (a
//! tensor missing, extra, or of another shape) is refused with the first
//! disagreement named. Every file is written to a temporary name, then renamed.

use crate::error::{Error, Result};
use crate::siamese::SiameseNet;
use burn::store::{ModuleSnapshot, SafetensorsStore};
use burn::tensor::Device;
use marsloc_core::io::write_atomic;
use marsloc_core::model::{CONFIG_FILE, ModelFile, WEIGHTS_FILE};

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

/// Names and shapes of every tensor of a network, in path order.
pub fn tensor_shapes(net: &SiameseNet) -> BTreeMap<String, Vec<usize>> {
    net.collect(None, None, false)
        .into_iter()
        .map(|t| (t.name.clone(), t.shape.to_vec()))
        .collect()
}

/// Total number of values in a network's tensors (Keras's parameter count:
/// batch-norm running statistics included).
pub fn value_count(net: &SiameseNet) -> usize {
    tensor_shapes(net)
        .values()
        .map(|s| s.iter().product::<usize>())
        .sum()
}

/// The safetensors bytes of a network's weights.
pub fn weights_bytes(net: &SiameseNet) -> Result<Vec<u8>> {
    module_bytes(net)
}

/// The safetensors bytes of any module's parameters (the thesis network's
/// and the dense matcher's). The same weights give the same bytes: burn's
/// default header metadata is a hash map of three keys, written in a
/// different order by every process, so it is replaced by one key.
pub fn module_bytes<M: ModuleSnapshot>(module: &M) -> Result<Vec<u8>> {
    let mut store = SafetensorsStore::from_bytes(None)
        .clear_metadata()
        .metadata(
            "producer",
            concat!("marsloc ", env!("CARGO_PKG_VERSION"), " (burn)"),
        );
    module
        .save_into(&mut store)
        .map_err(|e| Error::Training(format!("cannot serialise the weights: {e}")))?;
    store
        .get_bytes()
        .map_err(|e| Error::Training(format!("cannot serialise the weights: {e}")))
}

/// Writes a model directory (`model.safetensors` and `model.toml`).
pub fn save(dir: &Path, net: &SiameseNet, file: &ModelFile) -> Result<()> {
    std::fs::create_dir_all(dir).map_err(|e| Error::io(dir, e))?;
    let bytes = weights_bytes(net)?;
    let weights = dir.join(WEIGHTS_FILE);
    write_atomic(&weights, &bytes)?;
    let text = toml::to_string_pretty(file)
        .map_err(|e| Error::Training(format!("cannot write model.toml: {e}")))?;
    let config = dir.join(CONFIG_FILE);
    write_atomic(&config, text.as_bytes())?;
    Ok(())
}

/// Reads `model.toml` of a model directory ([`ModelFile::read`], the one
/// reader of the format).
pub fn read_model_file(dir: &Path) -> Result<ModelFile> {
    Ok(ModelFile::read(dir)?)
}

/// Loads weights into `net`, refusing any tensor that is missing, extra or
/// of another shape than the network's config gives.
pub fn load_weights(net: &mut SiameseNet, path: &Path) -> Result<()> {
    let bytes = std::fs::read(path).map_err(|e| Error::io(path, e))?;
    load_weights_bytes(net, bytes, path)
}

/// [`load_weights`] from bytes in memory; `path` names them in errors.
pub fn load_weights_bytes(net: &mut SiameseNet, bytes: Vec<u8>, path: &Path) -> Result<()> {
    let found = safetensors_shapes(&bytes).map_err(|r| Error::model(path, r))?;
    // The core's reader refuses damaged (non-finite) weights, here as onboard.
    marsloc_core::model::weights::parse_safetensors(&bytes).map_err(|r| Error::model(path, r))?;
    let expected = tensor_shapes(net);
    check_shapes(&expected, &found).map_err(|r| Error::model(path, r))?;
    let mut store = SafetensorsStore::from_bytes(Some(bytes)).validate(true);
    net.load_from(&mut store)
        .map_err(|e| Error::model(path, format!("cannot apply the weights: {e}")))?;
    Ok(())
}

/// A model directory loaded onto a device.
pub fn load(dir: &Path, device: &Device) -> Result<(SiameseNet, ModelFile)> {
    let file = read_model_file(dir)?;
    let mut net = SiameseNet::new(&file.model, device);
    load_weights(&mut net, &dir.join(WEIGHTS_FILE))?;
    Ok((net, file))
}

/// Names and shapes of the tensors in safetensors bytes.
pub fn safetensors_shapes(
    bytes: &[u8],
) -> std::result::Result<BTreeMap<String, Vec<usize>>, String> {
    let st = safetensors::SafeTensors::deserialize(bytes)
        .map_err(|e| format!("not a safetensors file: {e}"))?;
    let mut out = BTreeMap::new();
    for (name, view) in st.tensors() {
        if view.dtype() != safetensors::Dtype::F32 {
            return Err(format!("tensor {name} is {:?}, expected F32", view.dtype()));
        }
        out.insert(name, view.shape().to_vec());
    }
    Ok(out)
}

/// The first disagreement between the tensors a config needs and those found.
pub fn check_shapes(
    expected: &BTreeMap<String, Vec<usize>>,
    found: &BTreeMap<String, Vec<usize>>,
) -> std::result::Result<(), String> {
    for (name, shape) in expected {
        match found.get(name) {
            None => {
                return Err(format!(
                    "tensor {name} {shape:?} is missing: the weights do not match model.toml's config"
                ));
            }
            Some(s) if s != shape => {
                return Err(format!(
                    "tensor {name} is {s:?} but model.toml's config needs {shape:?}: \
                     the weights do not match the config"
                ));
            }
            _ => {}
        }
    }
    if let Some(extra) = found.keys().find(|k| !expected.contains_key(*k)) {
        return Err(format!(
            "tensor {extra} is not part of the network model.toml describes"
        ));
    }
    Ok(())
}

/// The model directory a path names: the directory itself, or the parent of
/// a `model.toml` / `model.safetensors` path.
pub fn model_dir(path: &Path) -> PathBuf {
    if path.is_file() {
        path.parent().map(Path::to_path_buf).unwrap_or_default()
    } else {
        path.to_path_buf()
    }
}
