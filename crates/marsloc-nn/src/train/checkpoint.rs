//! Checkpoints: a new directory per checkpoint and `checkpoint.json`
//! (written last, atomically) pointing at it, so a kill at any moment leaves
//! one whole checkpoint. Shared by both trainers.

use crate::error::{Error, Result};
use burn::optim::ModuleOptimizer;
use burn::store::{BurnpackStore, ModuleSnapshot};
use marsloc_core::io::write_atomic;
use serde::{Deserialize, Serialize};
use std::path::Path;

/// A trainer's `checkpoint.json` contents: serialisable, with the
/// checkpoint directory it points at.
pub(crate) trait CheckpointState: Serialize + for<'de> Deserialize<'de> {
    /// The checkpoint directory, relative to the run.
    fn dir_mut(&mut self) -> &mut String;
    /// The name of the checkpoint to write now.
    fn name(&self) -> String;
}

/// Writes the weights and optimizer state into a new checkpoint directory,
/// then `checkpoint.json` (atomically) pointing at it, then removes the
/// previous checkpoint: a kill at any moment leaves one whole checkpoint.
pub(crate) fn save_checkpoint_state<M: ModuleSnapshot, S: CheckpointState>(
    out: &Path,
    net: &M,
    optim: &ModuleOptimizer,
    state: &mut S,
) -> Result<()> {
    let name = state.name();
    let dir = out.join("checkpoints").join(&name);
    if dir.exists() {
        std::fs::remove_dir_all(&dir).map_err(|e| Error::io(&dir, e))?;
    }
    std::fs::create_dir_all(&dir).map_err(|e| Error::io(&dir, e))?;
    let mut store = BurnpackStore::from_file(dir.join("model.bpk")).overwrite(true);
    net.save_into(&mut store).map_err(|e| {
        Error::Training(format!(
            "cannot write the checkpoint in {}: {e}",
            dir.display()
        ))
    })?;
    optim.save(dir.join("optim.bpk")).map_err(|e| {
        Error::Training(format!(
            "cannot write the optimizer state in {}: {e}",
            dir.display()
        ))
    })?;
    let previous = std::mem::replace(state.dir_mut(), format!("checkpoints/{name}"));
    let json = serde_json::to_vec_pretty(state).expect("trainer state serialises");
    write_atomic(out.join("checkpoint.json"), &json)?;
    if !previous.is_empty() && previous != *state.dir_mut() {
        let _ = std::fs::remove_dir_all(out.join(previous));
    }
    Ok(())
}

/// Reads `checkpoint.json` and loads the weights and optimizer state it
/// points at.
pub(crate) fn load_checkpoint_state<M: ModuleSnapshot, S: CheckpointState>(
    out: &Path,
    net: &mut M,
    optim: ModuleOptimizer,
) -> Result<(S, ModuleOptimizer)> {
    let path = out.join("checkpoint.json");
    let text = std::fs::read(&path).map_err(|e| Error::io(&path, e))?;
    let mut state: S = serde_json::from_slice(&text)
        .map_err(|e| Error::model(&path, format!("not a marsloc checkpoint: {e}")))?;
    let dir = out.join(state.dir_mut().as_str());
    let mut store = BurnpackStore::from_file(dir.join("model.bpk"));
    net.load_from(&mut store).map_err(|e| {
        Error::model(
            dir.join("model.bpk"),
            format!("cannot load the checkpoint: {e}"),
        )
    })?;
    let optim = optim.load(dir.join("optim.bpk")).map_err(|e| {
        Error::model(
            dir.join("optim.bpk"),
            format!("cannot load the optimizer state: {e}"),
        )
    })?;
    Ok((state, optim))
}
