//! NPY arrays (2-D float32/float64 read, float32 written of any rank), on the
//! `npyz` crate.
//!
//! NPY has no georeferencing. When `name.npy` is written from a raster, a
//! sidecar `name.npy.geo.json` records the geotransform; reading uses it when
//! present and falls back to 1 m cells with the corner at (0, 0).

use crate::error::{ParseError, parse_bail};
use npyz::{DType, NpyFile, WriterBuilder};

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
