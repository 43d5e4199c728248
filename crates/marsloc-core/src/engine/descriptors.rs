//! The dense matcher's orbital descriptor cache: the global branch never
//! sees the local map, so the descriptor map of a whole orbital DEM can be
//! computed once (`marsloc embed --model DENSE_DIR`), and a fix is then the
//! local branch and one FFT correlation, with no global pass.
//!
//! The cached descriptors equal those a fix computes on its own window:
//! the branch's receptive field is covered by the margin the matcher cuts
//! around the window, and the map's edge looks the same to both (no data
//! past it, descriptors 0 where the neighbourhood is incomplete).
//!
//! File format (`.desc`): the bytes `MLDESC1\n`, a little-endian u32
//! header length, a JSON header ([`DescriptorHeader`]), then
//! `descriptor * height * width` little-endian IEEE half floats,
//! channel-major, rows from the north. Half precision halves the file (32
//! bytes per cell for 16 channels) at a rounding far below the descriptors'
//! differences (unit vectors, ~3 significant digits). The header names the
//! weights' fingerprint and the DEM's, so a cache made by another model or
//! for another map is refused.

use super::dense::{DenseModel, dense_input};
use crate::error::{Error, Result};
use crate::io::framed;
use crate::model::dem_fingerprint;
use crate::raster::Raster;
use serde::{Deserialize, Serialize};
use std::path::Path;

const MAGIC: &[u8] = b"MLDESC1\n";

/// What a descriptor file says about itself.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct DescriptorHeader {
    /// The orbital map it was made from (file name).
    pub dem: String,
    /// [`dem_fingerprint`] of that map, 16 hex digits.
    pub dem_fingerprint: String,
    /// The weights' fingerprint ([`DenseModel::fingerprint`]), 16 hex digits.
    pub model_fingerprint: String,
    /// Cells per row.
    pub width: usize,
    /// Rows.
    pub height: usize,
    /// Channels per cell.
    pub descriptor: usize,
}

/// The descriptor map of a whole orbital DEM.
#[derive(Debug, Clone)]
pub struct DescriptorMap {
    /// Provenance and size.
    pub header: DescriptorHeader,
    /// `descriptor * height * width` values, channel-major.
    data: Vec<half::f16>,
}

impl DescriptorMap {
    /// The global branch's descriptors of every cell of `dem` (named `name`
    /// in the header); `progress(done, total)` is called per strip.
    pub fn compute(
        model: &DenseModel,
        dem: &Raster,
        name: &str,
        mut progress: impl FnMut(usize, usize),
    ) -> Result<Self> {
        let cfg = &model.file.dense;
        // Like the matcher, the cache works in cells, at the DEM's own resolution.
        let res = dem.resolution_m();
        let (w, h) = (dem.width(), dem.height());
        let d = cfg.descriptor;
        let mut data = vec![half::f16::ZERO; d * w * h];
        // Bands of rows with a halo deep enough for the input's neighbourhood
        // and the branch's receptive field, so that memory stays bounded.
        let halo = cfg.margin();
        let band = 512usize;
        let mut r0 = 0;
        while r0 < h {
            let r1 = (r0 + band).min(h);
            let (s0, s1) = (r0.saturating_sub(halo), (r1 + halo).min(h));
            let rows = s1 - s0;
            let slab = &dem.data()[s0 * w..s1 * w];
            let input = dense_input(slab, w, rows, res, cfg.slope_scale);
            let desc = model.global().descriptors(&input, w, rows);
            for k in 0..d {
                for r in r0..r1 {
                    let src = &desc[k * w * rows + (r - s0) * w..][..w];
                    let dst = &mut data[k * w * h + r * w..][..w];
                    for (o, &v) in dst.iter_mut().zip(src) {
                        *o = half::f16::from_f32(v);
                    }
                }
            }
            progress(r1, h);
            r0 = r1;
        }
        Ok(Self {
            header: DescriptorHeader {
                dem: name.to_string(),
                dem_fingerprint: dem_fingerprint(dem),
                model_fingerprint: format!("{:016x}", model.fingerprint()),
                width: w,
                height: h,
                descriptor: d,
            },
            data,
        })
    }

    /// Refuses a cache made by other weights or for another map.
    pub fn check(&self, model: &DenseModel, dem: &Raster, path: &Path) -> Result<()> {
        let bad = |r: String| Error::format(path, "descriptor file", r);
        if self.header.model_fingerprint != format!("{:016x}", model.fingerprint()) {
            return Err(bad(
                "it was made by another dense model (weights differ)".into()
            ));
        }
        if self.header.descriptor != model.file.dense.descriptor {
            return Err(bad("its descriptor length differs from the model's".into()));
        }
        if self.header.width != dem.width()
            || self.header.height != dem.height()
            || self.header.dem_fingerprint != dem_fingerprint(dem)
        {
            return Err(bad(format!(
                "it was made for another orbital map ({}, {} x {} cells)",
                self.header.dem, self.header.width, self.header.height
            )));
        }
        Ok(())
    }

    /// The descriptors of the `w x h` cells from column `c0`, row `r0`
    /// (which may reach past the map: zero there), channel-major, as f32.
    pub fn crop(&self, c0: i64, r0: i64, w: usize, h: usize) -> Vec<f32> {
        use half::slice::HalfFloatSliceExt;
        let (mw, mh) = (self.header.width as i64, self.header.height as i64);
        let d = self.header.descriptor;
        let mut out = vec![0.0f32; d * w * h];
        // The columns of the crop that lie on the map, and where they start.
        let (a, b) = (c0.max(0), (c0 + w as i64).min(mw));
        if a >= b {
            return out;
        }
        let (src0, dst0, len) = (a as usize, (a - c0) as usize, (b - a) as usize);
        let plane = (mw * mh) as usize;
        for k in 0..d {
            for r in 0..h {
                let sr = r0 + r as i64;
                if !(0..mh).contains(&sr) {
                    continue;
                }
                let src = &self.data[k * plane + sr as usize * mw as usize + src0..][..len];
                let dst = &mut out[k * w * h + r * w + dst0..][..len];
                // Vectorised (F16C where the CPU has it).
                src.convert_to_f32_slice(dst);
            }
        }
        out
    }

    /// Writes the file (atomically).
    pub fn save(&self, path: &Path) -> Result<()> {
        let body: Vec<u8> = self.data.iter().flat_map(|v| v.to_le_bytes()).collect();
        framed::write(path, MAGIC, &self.header, &body)
    }

    /// True when the file at `path` starts like a descriptor file.
    pub fn sniff(path: &Path) -> bool {
        framed::sniff(path, MAGIC)
    }

    /// Reads a file; the error names it and what is wrong.
    pub fn load(path: &Path) -> Result<Self> {
        let (header, body): (DescriptorHeader, _) = framed::read(path, MAGIC, "descriptor file")?;
        let bad = |r: &str| Error::format(path, "descriptor file", r);
        let n = header
            .width
            .checked_mul(header.height)
            .and_then(|v| v.checked_mul(header.descriptor))
            .ok_or_else(|| bad("header sizes overflow"))?;
        if body.len() as u128 != 2 * n as u128 {
            return Err(bad(&format!(
                "holds {} bytes of descriptors, the header says {}",
                body.len(),
                2 * n as u128
            )));
        }
        let data = body
            .chunks_exact(2)
            .map(|c| half::f16::from_le_bytes([c[0], c[1]]))
            .collect();
        Ok(Self { header, data })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::engine::dense::tests::random_model;
    use crate::matching::Matcher;
    use crate::matching::dense::DenseMatcher;
    use crate::raster::GeoTransform;
    use crate::window::window_at_world;

    fn dem(w: usize, h: usize, phase: f32) -> Raster {
        let data = (0..w * h)
            .map(|k| {
                let (x, y) = ((k % w) as f32, (k / w) as f32);
                (0.3 * x + phase).sin() * 2.0 + (0.21 * y).cos() + 0.05 * ((x * y) % 7.0)
            })
            .collect();
        Raster::new(
            w,
            h,
            data,
            GeoTransform::new(100.0, 500.0, 1.0, 1.0).unwrap(),
        )
        .unwrap()
    }

    #[test]
    fn cached_descriptors_give_the_score_map_of_the_plain_matcher() {
        let model = random_model(false);
        let global = dem(130, 610, 0.0);
        let local = window_at_world(&global, 150.0, 300.0, 24, 24).unwrap();
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("g.desc");
        // More rows than one band, so the bands' seams are crossed.
        DescriptorMap::compute(&model, &global, "g", |_, _| {})
            .unwrap()
            .save(&path)
            .unwrap();
        let cache = DescriptorMap::load(&path).unwrap();
        let plain = DenseMatcher::new(model.clone());
        let cached = DenseMatcher::new(model.clone())
            .with_cache(cache, &global, &path)
            .unwrap();
        // In the middle, across a band seam, and with the window past the map's edge.
        for prior in [(152.3, 301.6), (160.0, -11.0), (108.0, 490.0)] {
            let a = plain.score_map(&local, &global, prior, 31.0).unwrap();
            let b = cached.score_map(&local, &global, prior, 31.0).unwrap();
            assert_eq!((a.size, a.prior), (b.size, b.prior));
            let worst = a
                .scores
                .iter()
                .zip(&b.scores)
                .map(|(x, y)| (x - y).abs())
                .fold(0.0f32, f32::max);
            assert!(worst < 2e-3, "{prior:?}: off by {worst}");
            assert_eq!(
                (a.best().0, a.best().1),
                (b.best().0, b.best().1),
                "{prior:?}"
            );
        }
    }

    #[test]
    fn a_cache_for_another_map_or_model_or_a_damaged_file_is_refused() {
        let model = random_model(false);
        let global = dem(40, 30, 0.0);
        let map = DescriptorMap::compute(&model, &global, "g", |_, _| {}).unwrap();
        let p = Path::new("g.desc");
        assert!(map.check(&model, &global, p).is_ok());
        let other = dem(40, 30, 0.5);
        let e = map.check(&model, &other, p).unwrap_err().to_string();
        assert!(
            e.contains("g.desc") && e.contains("another orbital map"),
            "{e}"
        );
        let e = map
            .check(&random_model(true), &global, p)
            .unwrap_err()
            .to_string();
        assert!(e.contains("another dense model"), "{e}");
        // Outside the map the crop is zero.
        assert!(map.crop(-5, -5, 3, 3).iter().all(|&v| v == 0.0));
        // A crop over the west edge: zero outside, the map's values inside.
        let inside = map.crop(0, 10, 3, 2);
        let over = map.crop(-1, 10, 4, 2);
        for k in 0..3 {
            for r in 0..2 {
                assert_eq!(over[k * 8 + r * 4], 0.0);
                for c in 0..3 {
                    assert_eq!(over[k * 8 + r * 4 + c + 1], inside[k * 6 + r * 3 + c]);
                }
            }
        }
        assert!(inside.iter().any(|&v| v != 0.0));
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("g.desc");
        map.save(&path).unwrap();
        assert!(DescriptorMap::sniff(&path));
        let bytes = std::fs::read(&path).unwrap();
        std::fs::write(&path, &bytes[..bytes.len() - 2]).unwrap();
        let e = DescriptorMap::load(&path).unwrap_err().to_string();
        assert!(
            e.contains("g.desc") && e.contains("bytes of descriptors"),
            "{e}"
        );
        std::fs::write(&path, b"MLEMB1\n").unwrap();
        assert!(!DescriptorMap::sniff(&path));
        assert!(DescriptorMap::load(&path).is_err());
    }
}
