//! The model directory format, in one place: what `marsloc train` writes
//! and every reader (the onboard engine, the dense matcher, training's
//! resume and init, the CLI) reads.
//!
//! A model directory holds `model.toml` ([`CONFIG_FILE`]: the format tag
//! [`MODEL_FORMAT`], the `kind`, the architecture and how it was trained)
//! and `model.safetensors` ([`WEIGHTS_FILE`], encoded and decoded by
//! [`weights`]). The `kind` says which network it is: [`SIAMESE_KIND`] (the
//! thesis's distance network, the default when absent; [`ModelFile`]) or
//! [`DENSE_KIND`] (the dense matcher's branches;
//! [`crate::engine::dense::DenseModelFile`]). A model is told apart from
//! another by its [`fingerprint`], which reports record.

pub mod weights;

use crate::error::{Error, Result};
use crate::netconfig::ModelConfig;
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};

/// Format tag of `model.toml`, shared by every kind.
pub const MODEL_FORMAT: &str = "marsloc-model/1";
/// Config file name inside a model directory.
pub const CONFIG_FILE: &str = "model.toml";
/// Weights file name inside a model directory.
pub const WEIGHTS_FILE: &str = "model.safetensors";
/// `kind` of a dense model in `model.toml`.
pub const DENSE_KIND: &str = "dense";
/// `kind` of the thesis's Siamese distance network (the default when absent).
pub const SIAMESE_KIND: &str = "siamese";

/// Where and how a Siamese model was trained, kept in `model.toml`.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct Provenance {
    /// The training DEMs (paths or `synth:SEED` for synthesized terrain).
    pub train_dems: Vec<String>,
    /// The validation DEM.
    pub validation_dem: String,
    /// Epochs trained.
    pub epochs: usize,
    /// Training pairs seen.
    pub pairs_seen: u64,
    /// Validation loss of the kept weights.
    pub validation_loss: f64,
    /// The loss, by name.
    pub loss: String,
    /// The command that trained it.
    pub command: String,
    /// How its weights started (`fresh+blur_depthwise`, `model:PATH`, ...;
    /// empty in models from before `[train] start`).
    #[serde(default, skip_serializing_if = "String::is_empty")]
    pub start: String,
}

/// The contents of a Siamese model's `model.toml`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ModelFile {
    /// Always [`MODEL_FORMAT`].
    pub format: String,
    /// The network's configuration.
    pub model: ModelConfig,
    /// The shift standard deviation the model was trained with, metres: the
    /// localizer's score scale.
    pub scale_m: f64,
    /// The cell sizes of the maps it was trained on; absent in models from
    /// before they were recorded, which then take both at the orbital
    /// map's own cell size.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub resolution: Option<TrainedResolution>,
    /// Training provenance.
    #[serde(default)]
    pub training: Provenance,
    /// The acceptance operating point chosen by `marsloc calibrate`; absent
    /// until then, when a fix needs a predicted distance under
    /// [`crate::matching::net::MAX_PREDICTED_DISTANCE_M`].
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub calibration: Option<NetCalibration>,
}

/// What calibration chose for the thesis's network (`[calibration]` in
/// `model.toml`): the largest predicted distance of a best candidate that
/// is accepted and, where it helps, the lowest distinctiveness, so that no
/// wrong fix on terrain the model never saw clears both
/// ([`crate::calibration`]).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct NetCalibration {
    /// A fix is accepted when its best candidate is predicted at most this
    /// far from the local map, metres.
    pub max_distance_m: f64,
    /// The lowest distinctiveness (best score minus the best score beyond
    /// the peak radius) a fix also needs, when calibration found that a bar
    /// on it lets more calibration fixes through than the distance bar
    /// alone; absent otherwise, and in models calibrated before it was
    /// chosen, which need only the acceptance's own distinctiveness.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub min_distinctiveness: Option<f32>,
    /// Search window the calibration fixes used, orbital cells a side.
    pub window_cells: usize,
    /// Error beyond which a calibration fix counted as wrong, metres (the
    /// evaluation's rule, [`crate::eval::wrong_threshold_m`]).
    pub wrong_m: f64,
    /// Calibration fixes that reached the search.
    pub fixes: usize,
    /// Of those, accepted at the threshold (none of them wrong).
    pub accepted: usize,
    /// The DEMs the fixes were made on.
    pub dems: Vec<String>,
}

impl NetCalibration {
    /// The accepted fixes in words, for a report: "a best candidate
    /// predicted within 3.27 m" and, with a distinctiveness bar, "whose
    /// score beats every rival's by at least 0.052".
    pub fn rule(&self) -> String {
        let within = format!(
            "a best candidate predicted within {:.2} m",
            self.max_distance_m
        );
        match self.min_distinctiveness {
            Some(g) => format!("{within} whose score beats every rival's by at least {g:.3}"),
            None => within,
        }
    }
}

/// The cell sizes a network was trained at (`[resolution]` in
/// `model.toml`): a rover map finer than the orbital one is the thesis's
/// future work.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TrainedResolution {
    /// The local map's cell size, metres.
    pub local_m: f64,
    /// The orbital patch's cell size, metres.
    pub global_m: f64,
}

impl TrainedResolution {
    /// The local map's cell size on an orbital map of `global_m`: the
    /// trained one, or an error when the orbital map's cells are not the
    /// ones the model was trained on (a whole-map resample per fix would be
    /// wasted work; the user resamples the DEM once).
    pub fn local_on(&self, global_m: f64) -> Result<f64> {
        if (global_m - self.global_m).abs() > 1e-6 * self.global_m {
            return Err(Error::invalid(format!(
                "the model takes orbital patches at {} m per cell and this orbital map is {global_m} m: \
                 resample the DEM once with marsloc dem convert --resolution {}",
                self.global_m, self.global_m
            )));
        }
        Ok(self.local_m)
    }
}

impl ModelFile {
    /// Reads and checks a Siamese model's `model.toml` (format tag, kind,
    /// a valid architecture, a positive score scale).
    pub fn read(dir: &Path) -> Result<Self> {
        let (path, _) = model_files(dir);
        let kind = model_kind(dir)?;
        let bad = |reason: String| Error::format(&path, "model.toml", reason);
        if kind != SIAMESE_KIND {
            return Err(bad(format!(
                "this is a {kind} model, not the thesis's Siamese network: use --method {kind} for it"
            )));
        }
        let text = std::fs::read_to_string(&path).map_err(|e| Error::io(&path, e))?;
        let mut table: toml::Table = text
            .parse()
            .map_err(|e: toml::de::Error| bad(e.message().to_string()))?;
        if let Some(model) = table.get_mut("model").and_then(|m| m.as_table_mut()) {
            crate::netconfig::drop_legacy_weights(model);
        }
        let file: ModelFile = table
            .try_into()
            .map_err(|e: toml::de::Error| bad(e.message().to_string()))?;
        file.model.validate().map_err(|e| bad(e.to_string()))?;
        if !(file.scale_m.is_finite() && file.scale_m > 0.0) {
            return Err(bad(format!(
                "scale_m must be positive, got {}",
                file.scale_m
            )));
        }
        if let Some(c) = &file.calibration
            && !(c.max_distance_m.is_finite() && c.max_distance_m >= 0.0)
        {
            return Err(bad(format!(
                "calibration.max_distance_m must be a distance of at least 0 m, got {}",
                c.max_distance_m
            )));
        }
        if let Some(g) = file
            .calibration
            .as_ref()
            .and_then(|c| c.min_distinctiveness)
            && !(0.0..=1.0).contains(&g)
        {
            return Err(bad(format!(
                "calibration.min_distinctiveness must be a score gap from 0 to 1, got {g}"
            )));
        }
        Ok(file)
    }
}

/// A model directory's `model.toml` and `model.safetensors` (a path to
/// either file names its directory).
pub fn model_files(dir: &Path) -> (PathBuf, PathBuf) {
    let dir = if dir.is_file() {
        dir.parent().unwrap_or(Path::new(".")).to_path_buf()
    } else {
        dir.to_path_buf()
    };
    (dir.join(CONFIG_FILE), dir.join(WEIGHTS_FILE))
}

/// The `kind` of the model in `dir` ([`SIAMESE_KIND`] when `model.toml`
/// names none), after checking its format tag.
pub fn model_kind(dir: &Path) -> Result<String> {
    let (config, _) = model_files(dir);
    let text = std::fs::read_to_string(&config).map_err(|e| Error::io(&config, e))?;
    let table: toml::Table = text
        .parse()
        .map_err(|e: toml::de::Error| Error::format(&config, "model.toml", e.message()))?;
    match table.get("format").and_then(|v| v.as_str()) {
        Some(MODEL_FORMAT) => {}
        other => {
            return Err(Error::format(
                &config,
                "model.toml",
                format!("format is {other:?}, expected \"{MODEL_FORMAT}\""),
            ));
        }
    }
    Ok(table
        .get("kind")
        .and_then(|v| v.as_str())
        .unwrap_or(SIAMESE_KIND)
        .to_string())
}

/// FNV-1a, 64 bit: a fingerprint for weights and rasters (not a
/// cryptographic hash; it tells files apart, it does not authenticate them).
pub fn fnv1a(bytes: &[u8]) -> u64 {
    fnv1a_continue(FNV_OFFSET, bytes)
}

/// FNV-1a's starting state.
pub(crate) const FNV_OFFSET: u64 = 0xcbf2_9ce4_8422_2325;

/// FNV-1a over `bytes`, continuing from state `h`.
pub(crate) fn fnv1a_continue(h: u64, bytes: &[u8]) -> u64 {
    bytes
        .iter()
        .fold(h, |h, &b| (h ^ u64::from(b)).wrapping_mul(0x0100_0000_01b3))
}

/// A fingerprint of a raster: its size, its geotransform and every cell.
pub fn dem_fingerprint(dem: &crate::Raster) -> String {
    // Streamed, so that a large DEM is not copied to be hashed.
    let t = dem.transform();
    let mut h = FNV_OFFSET;
    for v in [
        dem.width() as f64,
        dem.height() as f64,
        t.origin_x(),
        t.origin_y(),
        t.pixel_width(),
        t.pixel_height(),
    ] {
        h = fnv1a_continue(h, &v.to_le_bytes());
    }
    for v in dem.data() {
        h = fnv1a_continue(h, &v.to_le_bytes());
    }
    format!("{h:016x}")
}

/// A fingerprint of a set of tensors (names, shapes and values, in name
/// order): what an engine's weights are, however they were stored.
pub fn tensors_fingerprint(tensors: &weights::Tensors) -> u64 {
    let mut names: Vec<&String> = tensors.keys().collect();
    names.sort();
    let mut h = FNV_OFFSET;
    for name in names {
        let (shape, values) = &tensors[name];
        h = fnv1a_continue(h, name.as_bytes());
        for d in shape {
            h = fnv1a_continue(h, &(*d as u64).to_le_bytes());
        }
        for v in values {
            h = fnv1a_continue(h, &v.to_le_bytes());
        }
    }
    h
}

/// The fingerprint of a model: [`fnv1a`] of `model.toml`'s bytes followed
/// by `model.safetensors`'s, so that a change to either (weights, or the
/// calibrated threshold) is a different model.
pub fn fingerprint(config: &[u8], weights: &[u8]) -> u64 {
    fnv1a_continue(fnv1a(config), weights)
}

/// What a report says about the model behind a matcher.
#[derive(Debug, Clone, PartialEq, Serialize, serde::Deserialize)]
pub struct ModelInfo {
    /// `kind` from `model.toml`.
    pub kind: String,
    /// The model directory, as given.
    pub path: String,
    /// [`fingerprint`] of its two files, 16 hex digits.
    pub fingerprint: String,
}

impl ModelInfo {
    /// Reads the model directory's two files and fingerprints them.
    pub fn of(dir: &Path) -> Result<Self> {
        let (config, weights) = model_files(dir);
        let c = std::fs::read(&config).map_err(|e| Error::io(&config, e))?;
        let w = std::fs::read(&weights).map_err(|e| Error::io(&weights, e))?;
        Ok(Self {
            kind: model_kind(dir)?,
            path: dir.display().to_string(),
            fingerprint: format!("{:016x}", fingerprint(&c, &w)),
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_negative_score_scale_is_refused() {
        let dir = tempfile::tempdir().unwrap();
        let toml = format!("format = \"{MODEL_FORMAT}\"\nscale_m = -1.0\n[model]\nalpha = 0.35\n");
        std::fs::write(dir.path().join(CONFIG_FILE), toml).unwrap();
        let e = ModelFile::read(dir.path()).unwrap_err().to_string();
        assert!(e.contains("scale_m must be positive, got -1"), "{e}");
        assert!(e.contains("model.toml"), "{e}");
    }

    #[test]
    fn a_calibrated_distinctiveness_outside_0_to_1_is_refused_and_one_inside_reads() {
        let dir = tempfile::tempdir().unwrap();
        let with = |gap: &str| {
            let toml = format!(
                "format = \"{MODEL_FORMAT}\"\nscale_m = 15.0\n[model]\nalpha = 0.35\n\
                 [calibration]\nmax_distance_m = 3.0\nmin_distinctiveness = {gap}\n\
                 window_cells = 100\nwrong_m = 5.0\nfixes = 10\naccepted = 1\ndems = [\"a\"]\n"
            );
            std::fs::write(dir.path().join(CONFIG_FILE), toml).unwrap();
            ModelFile::read(dir.path())
        };
        for bad in ["2.0", "-0.1", "nan"] {
            let e = with(bad).unwrap_err().to_string();
            assert!(
                e.contains("calibration.min_distinctiveness must be a score gap from 0 to 1"),
                "{bad}: {e}"
            );
        }
        let c = with("0.05").unwrap().calibration.unwrap();
        assert_eq!(c.min_distinctiveness, Some(0.05));
        assert!(
            c.rule().ends_with("beats every rival's by at least 0.050"),
            "{}",
            c.rule()
        );
    }

    #[test]
    fn the_fingerprint_covers_both_files() {
        let base = fingerprint(b"kind = \"dense\"", b"weights");
        assert_ne!(base, fingerprint(b"kind = \"dense\" ", b"weights"));
        assert_ne!(base, fingerprint(b"kind = \"dense\"", b"weightz"));
        assert_eq!(fingerprint(b"ab", b"c"), fnv1a(b"abc"));
    }

    #[test]
    fn a_model_toml_of_another_format_is_refused_with_its_path() {
        let dir = tempfile::tempdir().unwrap();
        std::fs::write(dir.path().join(CONFIG_FILE), "format = \"other/2\"\n").unwrap();
        let err = model_kind(dir.path()).unwrap_err().to_string();
        assert!(
            err.contains("model.toml") && err.contains("other/2"),
            "{err}"
        );
        std::fs::write(
            dir.path().join(CONFIG_FILE),
            format!("format = \"{MODEL_FORMAT}\"\nkind = \"dense\"\n"),
        )
        .unwrap();
        assert_eq!(model_kind(dir.path()).unwrap(), DENSE_KIND);
        let err = ModelFile::read(dir.path()).unwrap_err().to_string();
        assert!(err.contains("use --method dense"), "{err}");
    }
}
