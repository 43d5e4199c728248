//! GeoTIFF reading and writing, on the `tiff` crate.
//!
//! Reads single-band (or the first band of multi-band) rasters of any integer
//! or float sample type the `tiff` crate decodes, in strips or tiles, with no
//! compression, LZW or deflate, and with horizontal or floating-point
//! predictors. Georeferencing comes from ModelPixelScale + ModelTiepoint or
//! from ModelTransformation (north-up only); `PixelIsPoint` rasters are
//! shifted half a pixel as GDAL does. The GDAL_NODATA tag turns matching
//! cells into NaN. GeoKeys are kept verbatim and written back, so a converted
//! file names the same CRS as its source.

use super::{Dem, DemFormat, ReadOptions};
use crate::error::{ParseError, parse_bail};
use crate::raster::{Crs, GeoKeys, GeoTransform, Raster};
use std::io::Cursor;
use std::path::Path;
use tiff::decoder::{Decoder, DecodingResult, Limits};
use tiff::encoder::{TiffEncoder, colortype::Gray32Float};
use tiff::tags::Tag;

const KEY_GT_MODEL_TYPE: u16 = 1024;
const KEY_GT_RASTER_TYPE: u16 = 1025;
const KEY_GT_CITATION: u16 = 1026;
const KEY_GEOGRAPHIC_TYPE: u16 = 2048;
const KEY_GEOG_CITATION: u16 = 2049;
const KEY_PROJECTED_CS_TYPE: u16 = 3072;
const KEY_PCS_CITATION: u16 = 3073;
const RASTER_PIXEL_IS_POINT: u16 = 2;
const USER_DEFINED: u16 = 32767;
const ESRI_PE_PREFIX: &str = "ESRI PE String = ";

/// What a GeoTIFF held besides its cells.
#[derive(Debug, Clone)]
pub struct GeoTiffMeta {
    /// Whether the file carried a geotransform.
    pub georeferenced: bool,
    /// The GDAL_NODATA value, when present.
    pub nodata: Option<f64>,
    /// The sample type, for `dem info` (`float32`, `int16`, ...).
    pub sample_type: &'static str,
}

fn tiff_err(e: tiff::TiffError) -> ParseError {
    ParseError(e.to_string())
}

/// Decodes a GeoTIFF from memory; `max_cells` bounds the allocation.
pub fn decode(bytes: &[u8], max_cells: usize) -> Result<(Raster, GeoTiffMeta), ParseError> {
    decode_from(Cursor::new(bytes), max_cells)
}

/// Decodes a GeoTIFF from a reader (a file, memory); `max_cells` bounds
/// the allocation. A float32 single-band raster keeps the decoder's buffer
/// as its cells, so decoding needs one copy of them, not two.
pub fn decode_from<R: std::io::Read + std::io::Seek>(
    reader: R,
    max_cells: usize,
) -> Result<(Raster, GeoTiffMeta), ParseError> {
    let mut limits = Limits::default();
    limits.decoding_buffer_size = max_cells.saturating_mul(8);
    limits.intermediate_buffer_size = max_cells.saturating_mul(8);
    let mut dec = Decoder::new(reader).map_err(tiff_err)?.with_limits(limits);
    let (w, h) = dec.dimensions().map_err(tiff_err)?;
    let (w, h) = (w as usize, h as usize);
    if w == 0 || h == 0 {
        parse_bail!("zero-sized raster ({w} x {h})");
    }
    if w.saturating_mul(h) > max_cells {
        parse_bail!("raster {w} x {h} exceeds the limit of {max_cells} cells");
    }
    let spp: usize = dec
        .find_tag_unsigned(Tag::SamplesPerPixel)
        .map_err(tiff_err)?
        .unwrap_or(1);
    let planar: u16 = dec
        .find_tag_unsigned(Tag::PlanarConfiguration)
        .map_err(tiff_err)?
        .unwrap_or(1);
    let nodata = match dec.find_tag(Tag::GdalNodata).map_err(tiff_err)? {
        Some(v) => {
            let s = v.into_string().map_err(tiff_err)?;
            let s = s.trim_matches(char::from(0)).trim();
            Some(
                s.parse::<f64>()
                    .map_err(|_| ParseError(format!("GDAL_NODATA value {s:?} is not a number")))?,
            )
        }
        None => None,
    };
    let geokeys = read_geokeys(&mut dec)?;
    let transform = read_transform(&mut dec, geokeys.as_ref())?;

    let image = dec.read_image().map_err(tiff_err)?;
    let cells = w * h;
    let stride = if planar == 2 { 1 } else { spp.max(1) };
    let is_nodata = |v: f64| match nodata {
        Some(nd) if nd.is_nan() => v.is_nan(),
        Some(nd) => v == nd || (v as f32) == (nd as f32),
        None => false,
    };
    let (data, sample_type): (Vec<f32>, &'static str) = match image {
        DecodingResult::F32(mut v) if stride == 1 && v.len() >= cells => {
            v.truncate(cells);
            if nodata.is_some() {
                for x in &mut v {
                    if is_nodata(*x as f64) {
                        *x = f32::NAN;
                    }
                }
            }
            (v, "float32")
        }
        DecodingResult::U8(v) => (first_band(&v, cells, stride, &is_nodata)?, "uint8"),
        DecodingResult::I8(v) => (first_band(&v, cells, stride, &is_nodata)?, "int8"),
        DecodingResult::U16(v) => (first_band(&v, cells, stride, &is_nodata)?, "uint16"),
        DecodingResult::I16(v) => (first_band(&v, cells, stride, &is_nodata)?, "int16"),
        DecodingResult::U32(v) => (first_band(&v, cells, stride, &is_nodata)?, "uint32"),
        DecodingResult::I32(v) => (first_band(&v, cells, stride, &is_nodata)?, "int32"),
        DecodingResult::F32(v) => (first_band(&v, cells, stride, &is_nodata)?, "float32"),
        DecodingResult::F64(v) => (first_band(&v, cells, stride, &is_nodata)?, "float64"),
        other => parse_bail!("unsupported sample type {}", result_name(&other)),
    };
    let georeferenced = transform.is_some();
    let transform = match transform {
        Some(t) => t,
        None => GeoTransform::with_resolution(1.0).map_err(|e| ParseError(e.to_string()))?,
    };
    let crs = geokeys.map(|k| Crs {
        text: describe_crs(&k),
        geokeys: Some(k),
    });
    let raster = Raster::new(w, h, data, transform)
        .map_err(|e| ParseError(e.to_string()))?
        .with_crs(crs);
    Ok((
        raster,
        GeoTiffMeta {
            georeferenced,
            nodata,
            sample_type,
        },
    ))
}

/// The first band of interleaved `samples` as f32, no-data as NaN.
fn first_band<T: Copy + Into<f64>>(
    samples: &[T],
    cells: usize,
    stride: usize,
    is_nodata: &impl Fn(f64) -> bool,
) -> Result<Vec<f32>, ParseError> {
    if samples.len() < cells * stride {
        parse_bail!(
            "decoded {} samples, expected {}",
            samples.len(),
            cells * stride
        );
    }
    Ok(samples
        .iter()
        .step_by(stride)
        .take(cells)
        .map(|&v| {
            let v: f64 = v.into();
            if is_nodata(v) { f32::NAN } else { v as f32 }
        })
        .collect())
}

fn result_name(r: &DecodingResult) -> &'static str {
    match r {
        DecodingResult::U64(_) => "uint64",
        DecodingResult::I64(_) => "int64",
        DecodingResult::F16(_) => "float16",
        _ => "unknown",
    }
}

fn read_geokeys<R: std::io::Read + std::io::Seek>(
    dec: &mut Decoder<R>,
) -> Result<Option<GeoKeys>, ParseError> {
    let Some(dir) = dec.find_tag(Tag::GeoKeyDirectoryTag).map_err(tiff_err)? else {
        return Ok(None);
    };
    let directory = dir.into_u16_vec().map_err(tiff_err)?;
    let doubles = match dec.find_tag(Tag::GeoDoubleParamsTag).map_err(tiff_err)? {
        Some(v) => v.into_f64_vec().map_err(tiff_err)?,
        None => Vec::new(),
    };
    let ascii = match dec.find_tag(Tag::GeoAsciiParamsTag).map_err(tiff_err)? {
        Some(v) => v.into_string().map_err(tiff_err)?,
        None => String::new(),
    };
    Ok(Some(GeoKeys {
        directory,
        doubles,
        ascii,
    }))
}

/// A GeoKey's short value, when stored inline.
fn geokey_short(keys: &GeoKeys, id: u16) -> Option<u16> {
    geokey_entries(keys)
        .find(|e| e[0] == id && e[1] == 0)
        .map(|e| e[3])
}

/// A GeoKey's text, when stored in GeoAsciiParams.
fn geokey_ascii(keys: &GeoKeys, id: u16) -> Option<String> {
    let e = geokey_entries(keys).find(|e| e[0] == id && e[1] == Tag::GeoAsciiParamsTag.to_u16())?;
    let (count, offset) = (e[2] as usize, e[3] as usize);
    let s = keys.ascii.get(offset..offset.checked_add(count)?)?;
    Some(s.trim_end_matches(['|', '\0']).to_string())
}

fn geokey_entries(keys: &GeoKeys) -> impl Iterator<Item = &[u16]> {
    let n = keys.directory.get(3).copied().unwrap_or(0) as usize;
    keys.directory
        .get(4..)
        .unwrap_or(&[])
        .chunks_exact(4)
        .take(n)
}

/// The CRS of an EPSG code, as GeoTIFF keys would name it (for sources
/// such as a PLY header that give only the code): a projected CRS, or a
/// geographic one for codes 4001..=4999, where EPSG keeps its geographic
/// 2D systems.
pub(crate) fn epsg_crs(code: u16) -> Crs {
    let (model, key) = if (4001..=4999).contains(&code) {
        (2, KEY_GEOGRAPHIC_TYPE)
    } else {
        (1, KEY_PROJECTED_CS_TYPE)
    };
    let mut directory = vec![1, 1, 0, 3];
    directory.extend_from_slice(&[KEY_GT_MODEL_TYPE, 0, 1, model]);
    directory.extend_from_slice(&[KEY_GT_RASTER_TYPE, 0, 1, 1]); // PixelIsArea
    directory.extend_from_slice(&[key, 0, 1, code]);
    Crs {
        text: format!("EPSG:{code}"),
        geokeys: Some(GeoKeys {
            directory,
            doubles: Vec::new(),
            ascii: String::new(),
        }),
    }
}

fn describe_crs(keys: &GeoKeys) -> String {
    let mut parts = Vec::new();
    if let Some(code) = geokey_short(keys, KEY_PROJECTED_CS_TYPE).filter(|&c| c != USER_DEFINED) {
        parts.push(format!("EPSG:{code}"));
    } else if let Some(code) =
        geokey_short(keys, KEY_GEOGRAPHIC_TYPE).filter(|&c| c != USER_DEFINED)
    {
        parts.push(format!("EPSG:{code}"));
    }
    for id in [KEY_GT_CITATION, KEY_PCS_CITATION, KEY_GEOG_CITATION] {
        if let Some(c) = geokey_ascii(keys, id).filter(|c| !c.is_empty()) {
            parts.push(c.strip_prefix(ESRI_PE_PREFIX).unwrap_or(&c).to_string());
            break;
        }
    }
    if parts.is_empty() {
        "user-defined (GeoTIFF keys kept)".to_string()
    } else {
        parts.join(" ")
    }
}

fn read_transform<R: std::io::Read + std::io::Seek>(
    dec: &mut Decoder<R>,
    keys: Option<&GeoKeys>,
) -> Result<Option<GeoTransform>, ParseError> {
    let to_gt = |ox: f64, oy: f64, pw: f64, ph: f64| {
        GeoTransform::new(ox, oy, pw, ph)
            .map_err(|e| ParseError(format!("bad georeferencing: {e}")))
    };
    let point =
        keys.and_then(|k| geokey_short(k, KEY_GT_RASTER_TYPE)) == Some(RASTER_PIXEL_IS_POINT);
    let mut gt = if let Some(m) = dec
        .find_tag(Tag::ModelTransformationTag)
        .map_err(tiff_err)?
    {
        let m = m.into_f64_vec().map_err(tiff_err)?;
        if m.len() < 16 {
            parse_bail!("ModelTransformation has {} values, expected 16", m.len());
        }
        if m[1] != 0.0 || m[4] != 0.0 {
            parse_bail!("rotated or sheared georeferencing is not supported");
        }
        if m[5] >= 0.0 {
            parse_bail!(
                "only north-up rasters are supported (ModelTransformation row step {})",
                m[5]
            );
        }
        to_gt(m[3], m[7], m[0], -m[5])?
    } else {
        let scale = dec.find_tag(Tag::ModelPixelScaleTag).map_err(tiff_err)?;
        let tie = dec.find_tag(Tag::ModelTiepointTag).map_err(tiff_err)?;
        match (scale, tie) {
            (Some(s), Some(t)) => {
                let s = s.into_f64_vec().map_err(tiff_err)?;
                let t = t.into_f64_vec().map_err(tiff_err)?;
                if s.len() < 2 || t.len() < 6 {
                    parse_bail!("ModelPixelScale or ModelTiepoint is too short");
                }
                to_gt(t[3] - t[0] * s[0], t[4] + t[1] * s[1], s[0], s[1])?
            }
            (None, None) => return Ok(None),
            _ => parse_bail!("ModelPixelScale without ModelTiepoint (or the reverse)"),
        }
    };
    if point {
        gt = to_gt(
            gt.origin_x() - 0.5 * gt.pixel_width(),
            gt.origin_y() + 0.5 * gt.pixel_height(),
            gt.pixel_width(),
            gt.pixel_height(),
        )?;
    }
    Ok(Some(gt))
}

/// Encodes a raster as a float32 GeoTIFF (deflate), with its geotransform,
/// NaN as the GDAL_NODATA value, and its GeoKeys (or a user-defined CRS
/// carrying the CRS text as citation).
pub fn encode(raster: &Raster) -> Result<Vec<u8>, ParseError> {
    let mut buf = Cursor::new(Vec::new());
    {
        let mut enc = TiffEncoder::new(&mut buf)
            .map_err(tiff_err)?
            .with_compression(tiff::encoder::Compression::Deflate(
                tiff::encoder::DeflateLevel::Balanced,
            ));
        let mut img = enc
            .new_image::<Gray32Float>(raster.width() as u32, raster.height() as u32)
            .map_err(tiff_err)?;
        let t = raster.transform();
        let keys = geokeys_for_writing(raster);
        {
            let d = img.encoder();
            d.write_tag(
                Tag::ModelPixelScaleTag,
                &[t.pixel_width(), t.pixel_height(), 0.0][..],
            )
            .map_err(tiff_err)?;
            d.write_tag(
                Tag::ModelTiepointTag,
                &[0.0, 0.0, 0.0, t.origin_x(), t.origin_y(), 0.0][..],
            )
            .map_err(tiff_err)?;
            d.write_tag(Tag::GeoKeyDirectoryTag, &keys.directory[..])
                .map_err(tiff_err)?;
            if !keys.doubles.is_empty() {
                d.write_tag(Tag::GeoDoubleParamsTag, &keys.doubles[..])
                    .map_err(tiff_err)?;
            }
            if !keys.ascii.is_empty() {
                d.write_tag(Tag::GeoAsciiParamsTag, ascii_safe(&keys.ascii).as_str())
                    .map_err(tiff_err)?;
            }
            d.write_tag(Tag::GdalNodata, "nan").map_err(tiff_err)?;
        }
        img.write_data(raster.data()).map_err(tiff_err)?;
    }
    Ok(buf.into_inner())
}

/// `s` with every byte that TIFF ASCII cannot hold (NUL, non-ASCII) replaced
/// by `?`, byte for byte, so GeoKey offsets into the text stay valid.
fn ascii_safe(s: &str) -> String {
    s.bytes()
        .map(|b| {
            if b.is_ascii() && b != 0 {
                b as char
            } else {
                '?'
            }
        })
        .collect()
}

/// The GeoKeys to write: the source's (marked PixelIsArea, since the written
/// tiepoint is a corner), or a minimal user-defined set naming the CRS text.
fn geokeys_for_writing(raster: &Raster) -> GeoKeys {
    if let Some(mut keys) = raster.crs().and_then(|c| c.geokeys.clone()) {
        let n = keys.directory.get(3).copied().unwrap_or(0) as usize;
        let valid = keys.directory.len() >= 4 + 4 * n;
        if valid {
            for e in keys.directory[4..4 + 4 * n].chunks_exact_mut(4) {
                if e[0] == KEY_GT_RASTER_TYPE && e[1] == 0 {
                    e[3] = 1;
                }
            }
            return keys;
        }
    }
    let citation = raster
        .crs()
        .map(|c| c.text.replace('|', "/"))
        .filter(|s| !s.is_empty())
        .unwrap_or_else(|| "unknown (written by marsloc)".to_string());
    // A user-defined model: GDAL reads a PCSCitation with the ESRI PE prefix as
    // the CRS itself, and any other GTCitation as a LOCAL_CS of that name.
    let is_wkt = citation.starts_with("PROJCS[") || citation.starts_with("GEOGCS[");
    let (key, citation) = if is_wkt {
        (KEY_PCS_CITATION, format!("{ESRI_PE_PREFIX}{citation}"))
    } else {
        (KEY_GT_CITATION, citation)
    };
    let ascii = format!("{citation}|");
    let mut directory = vec![1, 1, 0, 3];
    directory.extend_from_slice(&[KEY_GT_MODEL_TYPE, 0, 1, USER_DEFINED]);
    directory.extend_from_slice(&[KEY_GT_RASTER_TYPE, 0, 1, 1]); // PixelIsArea
    directory.extend_from_slice(&[key, Tag::GeoAsciiParamsTag.to_u16(), ascii.len() as u16, 0]);
    GeoKeys {
        directory,
        doubles: Vec::new(),
        ascii,
    }
}

/// TIFF and BigTIFF magic, either byte order.
pub(crate) fn sniff(bytes: &[u8], _ext: &str) -> bool {
    bytes.starts_with(b"II*\0")
        || bytes.starts_with(b"MM\0*")
        || bytes.starts_with(b"II+\0")
        || bytes.starts_with(b"MM\0+")
}

/// Reads a (Geo)TIFF DEM, streaming it from the file.
pub(crate) fn read(path: &Path, opts: &ReadOptions) -> crate::error::Result<Dem> {
    let file = std::fs::File::open(path).map_err(|e| crate::Error::io(path, e))?;
    let (raster, meta) = decode_from(
        std::io::BufReader::with_capacity(1 << 20, file),
        opts.max_cells,
    )
    .map_err(|e| e.at(path, "GeoTIFF"))?;
    Ok(Dem {
        raster,
        format: DemFormat::GeoTiff,
        georeferenced: meta.georeferenced,
        nodata: meta.nodata,
        sample_type: meta.sample_type.to_string(),
        color: None,
        points_used: None,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn round_trip_keeps_cells_nan_and_placement() {
        let t = GeoTransform::new(500.0, 1000.0, 2.0, 2.0).unwrap();
        let mut r = Raster::from_fn(5, 3, t, |c, row| c as f32 * 1.5 - row as f32).unwrap();
        r.set(2, 1, f32::NAN);
        let r = r.with_crs(Some(Crs {
            text: "test CRS".into(),
            geokeys: None,
        }));
        let bytes = encode(&r).unwrap();
        let (back, meta) = decode(&bytes, 1 << 20).unwrap();
        assert!(meta.georeferenced);
        assert!(meta.nodata.unwrap().is_nan());
        assert_eq!(back.transform(), r.transform());
        assert_eq!(back.width(), 5);
        for (a, b) in back.data().iter().zip(r.data()) {
            assert!(a == b || (a.is_nan() && b.is_nan()));
        }
        assert_eq!(back.crs().unwrap().text, "test CRS");
        // Written again, the kept keys give the same CRS.
        let again = decode(&encode(&back).unwrap(), 1 << 20).unwrap().0;
        assert_eq!(again.crs(), back.crs());
    }

    #[test]
    fn non_ascii_crs_text_is_written_safely() {
        let t = GeoTransform::with_resolution(1.0).unwrap();
        let keys = GeoKeys {
            directory: vec![1, 1, 0, 1, KEY_GT_CITATION, 34737, 9, 0],
            doubles: vec![],
            ascii: "Zo\u{371}ne\0 |".into(),
        };
        let r = Raster::filled(2, 2, 1.0, t).unwrap().with_crs(Some(Crs {
            text: "x".into(),
            geokeys: Some(keys),
        }));
        let (back, _) = decode(&encode(&r).unwrap(), 100).unwrap();
        assert_eq!(back.crs().unwrap().text, "Zo??ne? ");
    }

    /// A float32 TIFF georeferenced by a ModelTransformation matrix only.
    fn with_transformation(m: [f64; 16]) -> Vec<u8> {
        let mut buf = Cursor::new(Vec::new());
        {
            let mut enc = TiffEncoder::new(&mut buf).unwrap();
            let mut img = enc.new_image::<Gray32Float>(3, 2).unwrap();
            img.encoder()
                .write_tag(Tag::ModelTransformationTag, &m[..])
                .unwrap();
            img.write_data(&[1.0, 2.0, 3.0, 4.0, 5.0, 6.0]).unwrap();
        }
        buf.into_inner()
    }

    #[test]
    fn model_transformation_places_north_up_rasters_and_refuses_rotation() {
        let m = [
            2.0, 0.0, 0.0, 500.0, 0.0, -2.0, 0.0, 900.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0,
        ];
        let (r, meta) = decode(&with_transformation(m), 100).unwrap();
        assert!(meta.georeferenced);
        let t = r.transform();
        assert_eq!(
            (
                t.origin_x(),
                t.origin_y(),
                t.pixel_width(),
                t.pixel_height()
            ),
            (500.0, 900.0, 2.0, 2.0)
        );
        assert_eq!(r.get(2, 1), 6.0);
        let mut rotated = m;
        rotated[1] = 0.3;
        assert!(
            decode(&with_transformation(rotated), 100)
                .unwrap_err()
                .0
                .contains("rotated")
        );
        let mut south_up = m;
        south_up[5] = 2.0;
        assert!(
            decode(&with_transformation(south_up), 100)
                .unwrap_err()
                .0
                .contains("north-up")
        );
    }

    #[test]
    fn garbage_is_an_error_not_a_panic() {
        assert!(decode(b"II*\0garbage", 1 << 20).is_err());
        assert!(decode(b"", 1 << 20).is_err());
    }
}
