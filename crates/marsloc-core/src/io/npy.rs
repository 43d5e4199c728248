//! NPY arrays (2-D float32/float64 read, float32 written of any rank), on the
//! `npyz` crate.
//!
//! NPY has no georeferencing. When `name.npy` is written from a raster, a
//! sidecar `name.npy.geo.json` records the geotransform; reading uses it when
//! present and falls back to 1 m cells with the corner at (0, 0).

use super::{Dem, DemFormat, ReadOptions, write_atomic};
use crate::error::Error;
use crate::error::{ParseError, parse_bail};
use crate::raster::{Crs, GeoTransform, Raster};
use npyz::{DType, NpyFile, WriterBuilder};
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};

/// Decodes a 2-D NPY array from memory into (width, height, cells).
pub fn decode_2d(
    bytes: &[u8],
    max_cells: usize,
) -> Result<(usize, usize, Vec<f32>, &'static str), ParseError> {
    let npy = NpyFile::new(bytes).map_err(|e| ParseError(format!("bad NPY header: {e}")))?;
    let shape = npy.shape().to_vec();
    if shape.len() != 2 {
        parse_bail!("expected a 2-D array, got shape {shape:?}");
    }
    let (h, w) = (shape[0] as usize, shape[1] as usize);
    if w == 0 || h == 0 {
        parse_bail!("zero-sized array (shape {shape:?})");
    }
    let cells = w
        .checked_mul(h)
        .filter(|&c| c <= max_cells)
        .ok_or_else(|| {
            ParseError(format!(
                "array {shape:?} exceeds the limit of {max_cells} cells"
            ))
        })?;
    let DType::Plain(ty) = npy.dtype() else {
        parse_bail!("structured arrays are not supported");
    };
    let size = ty.size_field() as usize;
    if (cells as u64).saturating_mul(size as u64) > bytes.len() as u64 {
        parse_bail!("array {shape:?} needs more data than the file holds");
    }
    if npy.order() == npyz::Order::Fortran {
        parse_bail!("Fortran-ordered arrays are not supported; save with order='C'");
    }
    let (data, name): (Vec<f32>, &'static str) = match (ty.type_char(), size) {
        (npyz::TypeChar::Float, 4) => (npy.into_vec::<f32>().map_err(io_err)?, "float32"),
        (npyz::TypeChar::Float, 8) => (
            npy.into_vec::<f64>()
                .map_err(io_err)?
                .into_iter()
                .map(|v| v as f32)
                .collect(),
            "float64",
        ),
        _ => parse_bail!("dtype {} is not supported (float32 or float64 only)", ty),
    };
    if data.len() != cells {
        parse_bail!(
            "array holds {} values, shape {shape:?} needs {cells}",
            data.len()
        );
    }
    Ok((w, h, data, name))
}

fn io_err(e: std::io::Error) -> ParseError {
    ParseError(format!("bad NPY data: {e}"))
}

/// Encodes float32 `data` with `shape` (C order) as NPY bytes.
pub fn encode_f32(shape: &[u64], data: &[f32]) -> Result<Vec<u8>, ParseError> {
    let expected: u64 = shape.iter().product();
    if expected != data.len() as u64 {
        parse_bail!(
            "shape {shape:?} needs {expected} values, got {}",
            data.len()
        );
    }
    let mut out = Vec::with_capacity(data.len() * 4 + 128);
    {
        let mut w = npyz::WriteOptions::new()
            .default_dtype()
            .shape(shape)
            .writer(&mut out)
            .begin_nd()
            .map_err(|e| ParseError(e.to_string()))?;
        w.extend(data.iter().copied())
            .map_err(|e| ParseError(e.to_string()))?;
        w.finish().map_err(|e| ParseError(e.to_string()))?;
    }
    Ok(out)
}

/// NPY magic.
pub(crate) fn sniff(bytes: &[u8], _ext: &str) -> bool {
    bytes.starts_with(b"\x93NUMPY")
}

/// The geotransform sidecar written beside NPY files.
#[derive(Debug, Serialize, Deserialize)]
struct NpyGeo {
    origin_x: f64,
    origin_y: f64,
    pixel_width: f64,
    pixel_height: f64,
    #[serde(default)]
    crs: Option<String>,
}

fn npy_sidecar(path: &Path) -> PathBuf {
    let mut s = path.as_os_str().to_owned();
    s.push(".geo.json");
    PathBuf::from(s)
}

/// Reads a 2-D NPY array, georeferenced by its `.geo.json` sidecar when there is one.
pub(crate) fn read(path: &Path, bytes: &[u8], opts: &ReadOptions) -> crate::Result<Dem> {
    let (w, h, data, ty) = decode_2d(bytes, opts.max_cells).map_err(|e| e.at(path, "NPY"))?;
    let sidecar = npy_sidecar(path);
    let (transform, crs, georeferenced) = if sidecar.exists() {
        let text = std::fs::read_to_string(&sidecar).map_err(|e| Error::io(&sidecar, e))?;
        let geo: NpyGeo = serde_json::from_str(&text)
            .map_err(|e| Error::format(&sidecar, "NPY sidecar", e.to_string()))?;
        let t = GeoTransform::new(
            geo.origin_x,
            geo.origin_y,
            geo.pixel_width,
            geo.pixel_height,
        )
        .map_err(|e| Error::format(&sidecar, "NPY sidecar", e.to_string()))?;
        (
            t,
            geo.crs.map(|text| Crs {
                text,
                geokeys: None,
            }),
            true,
        )
    } else {
        (GeoTransform::with_resolution(1.0)?, None, false)
    };
    let raster = Raster::new(w, h, data, transform)?.with_crs(crs);
    Ok(Dem {
        raster,
        format: DemFormat::Npy,
        georeferenced,
        nodata: None,
        sample_type: ty.to_string(),
        color: None,
        points_used: None,
    })
}

/// Writes `raster` as a 2-D float32 NPY with its `.geo.json` sidecar
/// (geotransform and CRS), so that [`read`] gives it back.
pub(crate) fn write_raster(raster: &Raster, path: &Path) -> crate::Result<()> {
    let shape = [raster.height() as u64, raster.width() as u64];
    let bytes = encode_f32(&shape, raster.data()).map_err(|e| e.at(path, "NPY"))?;
    let t = raster.transform();
    let geo = NpyGeo {
        origin_x: t.origin_x(),
        origin_y: t.origin_y(),
        pixel_width: t.pixel_width(),
        pixel_height: t.pixel_height(),
        crs: raster.crs().map(|c| c.text.clone()),
    };
    let json = serde_json::to_vec_pretty(&geo).map_err(|e| Error::invalid(e.to_string()))?;
    write_atomic(npy_sidecar(path), &json)?;
    write_atomic(path, &bytes)
}

/// Writes an N-dimensional float32 array as NPY (no sidecar).
pub fn write_npy_f32(path: impl AsRef<Path>, shape: &[u64], data: &[f32]) -> crate::Result<()> {
    let path = path.as_ref();
    let bytes = encode_f32(shape, data).map_err(|e| e.at(path, "NPY"))?;
    write_atomic(path, &bytes)
}

/// Streams a float32 NPY array of known shape to disk in chunks, for arrays
/// too large to hold in memory. The data goes to a temporary file that
/// [`NpyStreamWriter::finish`] renames into place; dropped unfinished, the
/// temporary file is removed.
pub struct NpyStreamWriter {
    path: PathBuf,
    tmp: super::TempFile,
    writer: Option<npyz::NpyWriter<f32, std::io::BufWriter<std::fs::File>>>,
    remaining: u64,
}

impl NpyStreamWriter {
    /// Starts writing an array of `shape` to `path`.
    pub fn create(path: impl AsRef<Path>, shape: &[u64]) -> crate::Result<Self> {
        use npyz::WriterBuilder;
        let path = path.as_ref().to_path_buf();
        let tmp = super::TempFile::new(&path)?;
        let file = std::fs::File::create(tmp.path()).map_err(|e| Error::io(&path, e))?;
        let writer = npyz::WriteOptions::new()
            .default_dtype()
            .shape(shape)
            .writer(std::io::BufWriter::new(file))
            .begin_nd()
            .map_err(|e| Error::io(&path, e))?;
        Ok(Self {
            path,
            tmp,
            writer: Some(writer),
            remaining: shape.iter().product(),
        })
    }

    /// Appends values in C order.
    pub fn write(&mut self, values: &[f32]) -> crate::Result<()> {
        if values.len() as u64 > self.remaining {
            return Err(Error::invalid(format!(
                "{}: more values than the shape holds",
                self.path.display()
            )));
        }
        let w = self.writer.as_mut().expect("writer present until finish");
        w.extend(values.iter().copied())
            .map_err(|e| Error::io(&self.path, e))?;
        self.remaining -= values.len() as u64;
        Ok(())
    }

    /// Checks that the array is complete and moves it into place.
    pub fn finish(mut self) -> crate::Result<()> {
        if self.remaining != 0 {
            return Err(Error::invalid(format!(
                "{}: {} values missing",
                self.path.display(),
                self.remaining
            )));
        }
        let w = self.writer.take().expect("writer present until finish");
        w.finish().map_err(|e| Error::io(&self.path, e))?;
        std::fs::rename(self.tmp.path(), &self.path).map_err(|e| Error::io(&self.path, e))
    }
}

impl Drop for NpyStreamWriter {
    fn drop(&mut self) {
        // Close the file first; the temporary file then removes itself
        // (after `finish` it has been renamed, and nothing is left to remove).
        self.writer = None;
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn round_trip_2d() {
        let data = [1.0f32, f32::NAN, 3.0, 4.0, 5.0, 6.0];
        let bytes = encode_f32(&[2, 3], &data).unwrap();
        let (w, h, back, ty) = decode_2d(&bytes, 100).unwrap();
        assert_eq!((w, h, ty), (3, 2, "float32"));
        assert!(back[1].is_nan() && back[5] == 6.0);
        assert!(decode_2d(&bytes, 5).is_err());
        assert!(encode_f32(&[2, 2], &data).is_err());
    }

    #[test]
    fn float64_arrays_are_read_as_f32() {
        use npyz::WriterBuilder;
        let mut bytes = Vec::new();
        {
            let mut w = npyz::WriteOptions::<f64>::new()
                .default_dtype()
                .shape(&[1, 3])
                .writer(&mut bytes)
                .begin_nd()
                .unwrap();
            w.extend([0.5f64, f64::NAN, -7.25]).unwrap();
            w.finish().unwrap();
        }
        let (w, h, v, ty) = decode_2d(&bytes, 100).unwrap();
        assert_eq!((w, h, ty), (3, 1, "float64"));
        assert!(v[0] == 0.5 && v[1].is_nan() && v[2] == -7.25);
    }

    #[test]
    fn wrong_rank_and_truncation_are_errors() {
        let bytes = encode_f32(&[6], &[0.0; 6]).unwrap();
        assert!(decode_2d(&bytes, 100).unwrap_err().0.contains("2-D"));
        let bytes = encode_f32(&[2, 3], &[0.0; 6]).unwrap();
        assert!(decode_2d(&bytes[..bytes.len() - 4], 100).is_err());
        assert!(decode_2d(b"\x93NUMPY garbage", 100).is_err());
    }
}
