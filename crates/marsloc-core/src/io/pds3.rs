//! PDS3 `.IMG` images as HiRISE DTMs are distributed.
//!
//! No maintained Rust crate reads PDS3 labels, so this module parses the ODL
//! label by hand: `KEY = VALUE` statements (values may span lines inside
//! quotes or parentheses), `/* */` comments, nested `OBJECT`/`GROUP` blocks
//! (keys are stored as `IMAGE.LINES`), `16#...#` radix integers and `<UNIT>`
//! suffixes. Labels may be attached (the `.IMG` starts with the label) or
//! detached (a `.LBL` next to the data file); `^IMAGE` may point in records or
//! `<BYTES>`. Sample values are scaled by `SCALING_FACTOR` and `OFFSET`;
//! `MISSING_CONSTANT` (compared bit for bit when written in radix form, as
//! HiRISE's `16#FF7FFFFB#`) and values below `VALID_MINIMUM` become NaN. The
//! upper-left corner follows GDAL's PDS driver with its default settings:
//! `x = -(SAMPLE_PROJECTION_OFFSET + 0.5) * MAP_SCALE`,
//! `y = (LINE_PROJECTION_OFFSET + 0.5) * MAP_SCALE`, the scale in metres
//! (`<KM/PIXEL>` or no unit is taken as kilometres and `<CM>` as centimetres,
//! as GDAL does).

use super::{Dem, DemFormat, ReadOptions, read_bytes};
use crate::error::Error;
use crate::error::{ParseError, parse_bail};
use crate::raster::{Crs, GeoTransform, Raster};
use std::collections::HashMap;
use std::path::{Path, PathBuf};

/// A parsed PDS3 label: values by dotted key (`IMAGE.LINES`), raw text.
#[derive(Debug, Clone, Default)]
pub struct Label {
    values: HashMap<String, String>,
}

/// Where the image data of a label lives.
#[derive(Debug, Clone, PartialEq)]
pub struct ImagePointer {
    /// The detached data file named by the pointer, if any.
    pub file: Option<String>,
    /// Byte offset of the first image byte in that file.
    pub offset: u64,
}

/// What a PDS3 file held besides its cells.
#[derive(Debug, Clone)]
pub struct Pds3Meta {
    /// Whether the label placed the raster on the ground.
    pub georeferenced: bool,
    /// The `MISSING_CONSTANT` as a number, when present.
    pub nodata: Option<f64>,
    /// The `SAMPLE_TYPE` and bits, for `dem info` (`PC_REAL 32`).
    pub sample_type: String,
}

impl Label {
    /// Parses ODL label text up to its `END` statement.
    pub fn parse(text: &str) -> Result<Self, ParseError> {
        let text = strip_comments(text);
        let mut values = HashMap::new();
        let mut stack: Vec<String> = Vec::new();
        let mut lines = text.lines();
        let mut saw_end = false;
        while let Some(line) = lines.next() {
            let line = line.trim();
            if line.is_empty() {
                continue;
            }
            if line.eq_ignore_ascii_case("END") {
                saw_end = true;
                break;
            }
            let Some((key, rest)) = line.split_once('=') else {
                parse_bail!("label line without '=': {:?}", truncate(line));
            };
            let key = key.trim().to_ascii_uppercase();
            let mut value = rest.trim().to_string();
            // Continue values that open a quote or a parenthesis.
            while !balanced(&value) {
                match lines.next() {
                    Some(more) => {
                        value.push(' ');
                        value.push_str(more.trim());
                    }
                    None => parse_bail!("unterminated value for {key}"),
                }
            }
            match key.as_str() {
                "OBJECT" | "GROUP" => stack.push(unquote(&value).to_ascii_uppercase()),
                "END_OBJECT" | "END_GROUP" => {
                    if stack.pop().is_none() {
                        parse_bail!("{key} without a matching OBJECT or GROUP");
                    }
                }
                _ => {
                    let full = if stack.is_empty() {
                        key
                    } else {
                        format!("{}.{key}", stack.join("."))
                    };
                    values.entry(full).or_insert(value);
                }
            }
            if values.len() > 100_000 {
                parse_bail!("label has too many statements");
            }
        }
        if !saw_end && values.is_empty() {
            parse_bail!("no PDS3 label found");
        }
        Ok(Self { values })
    }

    /// The raw value of a key, such as `IMAGE.LINES`.
    pub fn get(&self, key: &str) -> Option<&str> {
        self.values.get(key).map(String::as_str)
    }

    fn number(&self, key: &str) -> Result<Option<(f64, Option<String>)>, ParseError> {
        self.get(key).map(|v| parse_number(key, v)).transpose()
    }

    fn integer(&self, key: &str) -> Result<Option<u64>, ParseError> {
        match self.number(key)? {
            Some((v, _)) if v >= 0.0 && v.fract() == 0.0 && v < 1e15 => Ok(Some(v as u64)),
            Some((v, _)) => parse_bail!("{key} = {v} is not a non-negative integer"),
            None => Ok(None),
        }
    }

    fn required_integer(&self, key: &str) -> Result<u64, ParseError> {
        self.integer(key)?
            .ok_or_else(|| ParseError(format!("label has no {key}")))
    }

    /// Where the image data starts, from the `^IMAGE` pointer.
    pub fn image_pointer(&self) -> Result<ImagePointer, ParseError> {
        let raw = self
            .get("^IMAGE")
            .ok_or_else(|| ParseError("label has no ^IMAGE pointer".into()))?;
        let record_bytes = self.integer("RECORD_BYTES")?;
        let inner = raw.trim();
        let inner = inner
            .strip_prefix('(')
            .and_then(|s| s.strip_suffix(')'))
            .unwrap_or(inner);
        let mut file = None;
        let mut location = None;
        for part in inner.split(',').map(str::trim) {
            if part.starts_with('"') {
                file = Some(unquote(part).to_string());
            } else if !part.is_empty() {
                location = Some(parse_number("^IMAGE", part)?);
            }
        }
        let offset = match location {
            None => 0,
            Some((v, unit)) => {
                if !(v >= 1.0 && v.fract() == 0.0 && v < 1e15) {
                    parse_bail!("^IMAGE location {v} is not a positive integer");
                }
                let v = v as u64;
                if unit
                    .as_deref()
                    .is_some_and(|u| u.eq_ignore_ascii_case("BYTES"))
                {
                    v - 1
                } else {
                    let rb = record_bytes.filter(|&rb| rb > 0).ok_or_else(|| {
                        ParseError("^IMAGE in records but no RECORD_BYTES".into())
                    })?;
                    (v - 1)
                        .checked_mul(rb)
                        .ok_or_else(|| ParseError("^IMAGE offset overflows".into()))?
                }
            }
        };
        Ok(ImagePointer { file, offset })
    }
}

fn truncate(s: &str) -> String {
    s.chars().take(60).collect()
}

fn strip_comments(text: &str) -> String {
    let mut out = String::with_capacity(text.len());
    let mut rest = text;
    while let Some(start) = rest.find("/*") {
        out.push_str(&rest[..start]);
        match rest[start + 2..].find("*/") {
            Some(end) => rest = &rest[start + 2 + end + 2..],
            None => {
                rest = "";
                break;
            }
        }
    }
    out.push_str(rest);
    out
}

fn balanced(v: &str) -> bool {
    let quotes = v.chars().filter(|&c| c == '"').count();
    let open = v.chars().filter(|&c| c == '(' || c == '{').count();
    let close = v.chars().filter(|&c| c == ')' || c == '}').count();
    quotes % 2 == 0 && open <= close
}

fn unquote(v: &str) -> &str {
    let v = v.trim();
    v.strip_prefix('"')
        .and_then(|s| s.strip_suffix('"'))
        .unwrap_or(v)
}

/// Parses `12.5 <M>`, `16#FF7FFFFB#`, `-3` into a value and an optional unit.
/// Radix values are read as unsigned bit patterns.
fn parse_number(key: &str, raw: &str) -> Result<(f64, Option<String>), ParseError> {
    let raw = unquote(raw).trim();
    let (num, unit) = match raw.find('<') {
        Some(i) => {
            let unit = raw[i + 1..]
                .trim_end()
                .trim_end_matches('>')
                .trim()
                .to_string();
            (raw[..i].trim(), Some(unit))
        }
        None => (raw, None),
    };
    if let Some(v) = parse_radix(num) {
        return Ok((v as f64, unit));
    }
    match num.parse::<f64>() {
        Ok(v) if v.is_finite() => Ok((v, unit)),
        _ => parse_bail!("{key} = {:?} is not a number", truncate(raw)),
    }
}

fn parse_radix(s: &str) -> Option<u64> {
    let (base, digits) = s.split_once('#')?;
    let digits = digits.strip_suffix('#')?;
    let base: u32 = base.trim().parse().ok()?;
    if !(2..=16).contains(&base) {
        return None;
    }
    u64::from_str_radix(digits, base).ok()
}

/// How one sample is stored.
#[derive(Debug, Clone, Copy)]
enum SampleKind {
    Float,
    Signed,
    Unsigned,
}

fn sample_kind(sample_type: &str) -> Option<(SampleKind, bool)> {
    // (kind, little endian)
    let t = sample_type.to_ascii_uppercase().replace(' ', "_");
    Some(match t.as_str() {
        "PC_REAL" | "VAX_REAL" => (SampleKind::Float, true),
        "IEEE_REAL" | "REAL" | "MAC_REAL" | "SUN_REAL" | "FLOAT" => (SampleKind::Float, false),
        "LSB_INTEGER" | "PC_INTEGER" | "VAX_INTEGER" => (SampleKind::Signed, true),
        "MSB_INTEGER" | "INTEGER" | "MAC_INTEGER" | "SUN_INTEGER" => (SampleKind::Signed, false),
        "LSB_UNSIGNED_INTEGER" | "PC_UNSIGNED_INTEGER" | "VAX_UNSIGNED_INTEGER" => {
            (SampleKind::Unsigned, true)
        }
        "MSB_UNSIGNED_INTEGER"
        | "UNSIGNED_INTEGER"
        | "MAC_UNSIGNED_INTEGER"
        | "SUN_UNSIGNED_INTEGER" => (SampleKind::Unsigned, false),
        _ => return None,
    })
}

/// Decodes the image of `label` from `data`, whose first image byte is at
/// `offset`; `max_cells` bounds the allocation.
pub fn decode_image(
    label: &Label,
    data: &[u8],
    offset: u64,
    max_cells: usize,
) -> Result<(Raster, Pds3Meta), ParseError> {
    let lines = label.required_integer("IMAGE.LINES")? as usize;
    let samples = label.required_integer("IMAGE.LINE_SAMPLES")? as usize;
    if lines == 0 || samples == 0 {
        parse_bail!("zero-sized image ({samples} x {lines})");
    }
    if lines.saturating_mul(samples) > max_cells {
        parse_bail!("image {samples} x {lines} exceeds the limit of {max_cells} cells");
    }
    let bits = label.required_integer("IMAGE.SAMPLE_BITS")?;
    let type_raw = label
        .get("IMAGE.SAMPLE_TYPE")
        .ok_or_else(|| ParseError("label has no IMAGE.SAMPLE_TYPE".into()))?;
    let type_name = unquote(type_raw).to_string();
    let Some((kind, little)) = sample_kind(&type_name) else {
        parse_bail!("unknown SAMPLE_TYPE {type_name:?}");
    };
    let bytes = match (kind, bits) {
        (SampleKind::Float, 32 | 64) => bits as usize / 8,
        (SampleKind::Signed | SampleKind::Unsigned, 8 | 16 | 32) => bits as usize / 8,
        _ => parse_bail!("SAMPLE_BITS = {bits} is not supported for {type_name}"),
    };
    let prefix = label.integer("IMAGE.LINE_PREFIX_BYTES")?.unwrap_or(0) as usize;
    let suffix = label.integer("IMAGE.LINE_SUFFIX_BYTES")?.unwrap_or(0) as usize;
    let line_bytes = samples
        .checked_mul(bytes)
        .and_then(|b| b.checked_add(prefix + suffix))
        .ok_or_else(|| ParseError("image line size overflows".into()))?;
    let total = line_bytes
        .checked_mul(lines)
        .ok_or_else(|| ParseError("image size overflows".into()))?;
    let start = usize::try_from(offset).map_err(|_| ParseError("image offset overflows".into()))?;
    let end = start
        .checked_add(total)
        .ok_or_else(|| ParseError("image size overflows".into()))?;
    if end > data.len() {
        parse_bail!(
            "image data at bytes {start}..{end} lies past the end of the file ({} bytes)",
            data.len()
        );
    }
    let scale = label.number("IMAGE.SCALING_FACTOR")?.map_or(1.0, |v| v.0);
    let add = label.number("IMAGE.OFFSET")?.map_or(0.0, |v| v.0);
    // MISSING_CONSTANT: radix form is a bit pattern, decimal form a value.
    let missing_raw = label.get("IMAGE.MISSING_CONSTANT").map(unquote);
    let missing_bits = missing_raw.and_then(parse_radix);
    let missing_value = match missing_raw {
        Some(raw) if missing_bits.is_none() => Some(parse_number("IMAGE.MISSING_CONSTANT", raw)?.0),
        _ => None,
    };
    let valid_min = label.number("IMAGE.VALID_MINIMUM")?.map(|v| v.0);

    let mut cells = Vec::with_capacity(lines * samples);
    for line in 0..lines {
        let row = &data[start + line * line_bytes + prefix..][..samples * bytes];
        for s in row.chunks_exact(bytes) {
            let mut b = [0u8; 8];
            b[..bytes].copy_from_slice(s);
            if !little {
                b[..bytes].reverse();
            }
            let bits_le = u64::from_le_bytes(b);
            let v = match (kind, bytes) {
                (SampleKind::Float, 4) => f64::from(f32::from_bits(bits_le as u32)),
                (SampleKind::Float, _) => f64::from_bits(bits_le),
                (SampleKind::Signed, 1) => f64::from(bits_le as u8 as i8),
                (SampleKind::Signed, 2) => f64::from(bits_le as u16 as i16),
                (SampleKind::Signed, _) => f64::from(bits_le as u32 as i32),
                (SampleKind::Unsigned, _) => bits_le as f64,
            };
            let missing = missing_bits == Some(bits_le)
                || missing_value.is_some_and(|m| v == m || (v as f32) == (m as f32))
                || valid_min.is_some_and(|m| (v as f32) < (m as f32))
                || v.is_nan();
            cells.push(if missing {
                f32::NAN
            } else {
                (v * scale + add) as f32
            });
        }
    }
    let (transform, georeferenced) = georeference(label)?;
    let crs = describe_projection(label).map(|text| Crs {
        text,
        geokeys: None,
    });
    let raster = Raster::new(samples, lines, cells, transform)
        .map_err(|e| ParseError(e.to_string()))?
        .with_crs(crs);
    let nodata = missing_value.or(missing_bits.map(|b| match (kind, bytes) {
        (SampleKind::Float, 4) => f64::from(f32::from_bits(b as u32)),
        _ => b as f64,
    }));
    Ok((
        raster,
        Pds3Meta {
            georeferenced,
            nodata,
            sample_type: format!("{type_name} {bits}"),
        },
    ))
}

fn georeference(label: &Label) -> Result<(GeoTransform, bool), ParseError> {
    const P: &str = "IMAGE_MAP_PROJECTION.";
    let bad = |e: crate::error::Error| ParseError(format!("bad georeferencing: {e}"));
    let Some((scale, unit)) = label.number(&format!("{P}MAP_SCALE"))? else {
        return Ok((GeoTransform::with_resolution(1.0).map_err(bad)?, false));
    };
    let unit = unit.unwrap_or_default().to_ascii_uppercase();
    let unit = unit.split('/').next().unwrap_or("").trim().to_string();
    let metres = match unit.as_str() {
        "M" | "METER" | "METERS" => scale,
        "CM" => scale / 100.0,
        _ => scale * 1000.0,
    };
    let line_off = label
        .number(&format!("{P}LINE_PROJECTION_OFFSET"))?
        .map(|v| v.0);
    let sample_off = label
        .number(&format!("{P}SAMPLE_PROJECTION_OFFSET"))?
        .map(|v| v.0);
    let uly = line_off.map_or(0.5, |l| (l + 0.5) * metres);
    let ulx = sample_off.map_or(0.5, |s| -(s + 0.5) * metres);
    Ok((
        GeoTransform::new(ulx, uly, metres, metres).map_err(bad)?,
        true,
    ))
}

fn describe_projection(label: &Label) -> Option<String> {
    const P: &str = "IMAGE_MAP_PROJECTION.";
    let proj = unquote(label.get(&format!("{P}MAP_PROJECTION_TYPE"))?).to_ascii_uppercase();
    let target = label
        .get("TARGET_NAME")
        .map(unquote)
        .unwrap_or("UNKNOWN")
        .to_ascii_uppercase();
    let num = |k: &str| {
        label
            .get(&format!("{P}{k}"))
            .and_then(|v| parse_number(k, v).ok())
            .map(|v| v.0)
    };
    let radius_m = num("A_AXIS_RADIUS").unwrap_or(0.0) * 1000.0;
    let lat = num("CENTER_LATITUDE").unwrap_or(0.0);
    let lon = num("CENTER_LONGITUDE").unwrap_or(0.0);
    if matches!(
        proj.as_str(),
        "EQUIRECTANGULAR" | "SIMPLE_CYLINDRICAL" | "EQUIDISTANT"
    ) {
        Some(format!(
            "PROJCS[\"{proj} {target}\",GEOGCS[\"GCS_{target}\",DATUM[\"D_{target}\",\
             SPHEROID[\"{target}_localRadius\",{radius_m},0]],PRIMEM[\"Reference_Meridian\",0],\
             UNIT[\"degree\",0.0174532925199433]],PROJECTION[\"Equirectangular\"],\
             PARAMETER[\"standard_parallel_1\",{lat}],PARAMETER[\"central_meridian\",{lon}],\
             PARAMETER[\"false_easting\",0],PARAMETER[\"false_northing\",0],UNIT[\"metre\",1]]"
        ))
    } else {
        Some(format!(
            "PDS3 {proj} on {target} (radius {radius_m} m, centre latitude {lat}, longitude {lon})"
        ))
    }
}

/// Whether `bytes` start like an attached PDS3 label.
pub fn looks_like_pds3(bytes: &[u8]) -> bool {
    let head = &bytes[..bytes.len().min(64)];
    let text = String::from_utf8_lossy(head);
    let t = text.trim_start();
    t.starts_with("PDS_VERSION_ID") || t.starts_with("ODL_VERSION_ID")
}

/// The label text at the start of an attached-label file: everything up to
/// the line holding `END`, or the whole `LABEL_RECORDS * RECORD_BYTES` area.
pub fn attached_label_text(bytes: &[u8]) -> &[u8] {
    // Labels are ASCII; stop at the first line that is exactly END.
    let mut pos = 0;
    while pos < bytes.len() {
        let end = bytes[pos..]
            .iter()
            .position(|&b| b == b'\n')
            .map_or(bytes.len(), |i| pos + i + 1);
        let line = &bytes[pos..end];
        let trimmed = String::from_utf8_lossy(line);
        if trimmed.trim().eq_ignore_ascii_case("END") {
            return &bytes[..end];
        }
        pos = end;
        if pos > 1 << 20 {
            break;
        }
    }
    &bytes[..pos.min(bytes.len())]
}

/// Decodes an attached-label PDS3 file held in memory (the fuzzing entry).
pub fn decode_attached(bytes: &[u8], max_cells: usize) -> Result<(Raster, Pds3Meta), ParseError> {
    if !looks_like_pds3(bytes) {
        parse_bail!("not a PDS3 file (no PDS_VERSION_ID at the start)");
    }
    let text = String::from_utf8_lossy(attached_label_text(bytes));
    let label = Label::parse(&text)?;
    let ptr = label.image_pointer()?;
    if ptr.file.is_some() {
        parse_bail!("^IMAGE points to another file; open the label file instead");
    }
    decode_image(&label, bytes, ptr.offset, max_cells)
}

/// An attached-label PDS3 file, a detached `.LBL` label, or an `.IMG`
/// (whose label may sit beside it).
pub(crate) fn sniff(bytes: &[u8], ext: &str) -> bool {
    looks_like_pds3(bytes) || ext == "img"
}

/// Reads a PDS3 image: the label attached, or detached in a `.LBL` (given,
/// or found beside the `.IMG`).
pub(crate) fn read(path: &Path, bytes: &[u8], opts: &ReadOptions) -> crate::Result<Dem> {
    let ext = path
        .extension()
        .and_then(|e| e.to_str())
        .unwrap_or("")
        .to_ascii_lowercase();
    if looks_like_pds3(bytes) {
        if ext == "lbl" {
            return read_detached_pds3(path, bytes, opts);
        }
        let (raster, meta) =
            decode_attached(bytes, opts.max_cells).map_err(|e| e.at(path, "PDS3"))?;
        return Ok(pds3_dem(raster, meta));
    }
    if let Some(label) = sibling_with_extension(path, "lbl") {
        let label_bytes = read_bytes(&label)?;
        return read_detached_pds3(&label, &label_bytes, opts);
    }
    Err(Error::format(
        path,
        "PDS3",
        "no attached label and no .LBL file beside it",
    ))
}

fn pds3_dem(raster: Raster, meta: Pds3Meta) -> Dem {
    Dem {
        raster,
        format: DemFormat::Pds3,
        georeferenced: meta.georeferenced,
        nodata: meta.nodata,
        sample_type: meta.sample_type,
        color: None,
        points_used: None,
    }
}

/// A file in the same directory whose name differs only in the extension,
/// matched case-insensitively.
fn sibling_with_extension(path: &Path, ext: &str) -> Option<PathBuf> {
    let stem = path.file_stem()?.to_str()?.to_ascii_lowercase();
    let dir = path
        .parent()
        .filter(|p| !p.as_os_str().is_empty())
        .unwrap_or(Path::new("."));
    std::fs::read_dir(dir)
        .ok()?
        .flatten()
        .map(|e| e.path())
        .find(|p| {
            p.file_stem()
                .and_then(|s| s.to_str())
                .map(str::to_ascii_lowercase)
                == Some(stem.clone())
                && p.extension()
                    .and_then(|e| e.to_str())
                    .map(str::to_ascii_lowercase)
                    .as_deref()
                    == Some(ext)
        })
}

/// A file named `name` in `dir`, matched case-insensitively (PDS labels
/// often name `DTM.IMG` for a file saved as `dtm.img`).
fn find_case_insensitive(dir: &Path, name: &str) -> Option<PathBuf> {
    let exact = dir.join(name);
    if exact.exists() {
        return Some(exact);
    }
    let lower = name.to_ascii_lowercase();
    std::fs::read_dir(dir)
        .ok()?
        .flatten()
        .map(|e| e.path())
        .find(|p| {
            p.file_name()
                .and_then(|n| n.to_str())
                .map(str::to_ascii_lowercase)
                == Some(lower.clone())
        })
}

fn read_detached_pds3(
    label_path: &Path,
    label_bytes: &[u8],
    opts: &ReadOptions,
) -> crate::Result<Dem> {
    let text = String::from_utf8_lossy(attached_label_text(label_bytes));
    let label = Label::parse(&text).map_err(|e| e.at(label_path, "PDS3"))?;
    let ptr = label
        .image_pointer()
        .map_err(|e| e.at(label_path, "PDS3"))?;
    let (data_path, data) = match &ptr.file {
        Some(name) => {
            let dir = label_path
                .parent()
                .filter(|p| !p.as_os_str().is_empty())
                .unwrap_or(Path::new("."));
            let data_path = find_case_insensitive(dir, name).ok_or_else(|| {
                Error::format(
                    label_path,
                    "PDS3",
                    format!("^IMAGE names {name:?}, which is not beside the label"),
                )
            })?;
            let data = read_bytes(&data_path)?;
            (data_path, data)
        }
        None => (label_path.to_path_buf(), label_bytes.to_vec()),
    };
    let (raster, meta) = decode_image(&label, &data, ptr.offset, opts.max_cells)
        .map_err(|e| e.at(&data_path, "PDS3"))?;
    Ok(pds3_dem(raster, meta))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn label(extra: &str, pointer: &str) -> String {
        format!(
            "PDS_VERSION_ID = PDS3\r\nRECORD_BYTES = 64\r\n^IMAGE = {pointer}\r\n\
             /* a comment\r\n spanning lines */\r\nOBJECT = IMAGE\r\n  LINES = 2\r\n  LINE_SAMPLES = 4\r\n\
             {extra}\r\nEND_OBJECT = IMAGE\r\nEND\r\n"
        )
    }

    fn file(text: &str, data: &[u8], pad_to: usize) -> Vec<u8> {
        let mut v = text.as_bytes().to_vec();
        assert!(v.len() <= pad_to, "test label longer than its records");
        v.resize(pad_to, b' ');
        v.extend_from_slice(data);
        v
    }

    #[test]
    fn big_endian_integers_with_missing_and_scaling() {
        let text = label(
            "SAMPLE_TYPE = MSB_INTEGER\r\nSAMPLE_BITS = 16\r\nSCALING_FACTOR = 0.5\r\nOFFSET = 10\r\nMISSING_CONSTANT = -32768",
            "17",
        );
        let vals: [i16; 8] = [0, 2, -32768, 4, 6, 8, 10, -2];
        let data: Vec<u8> = vals.iter().flat_map(|v| v.to_be_bytes()).collect();
        let bytes = file(&text, &data, 16 * 64);
        let (r, meta) = decode_attached(&bytes, 1 << 20).unwrap();
        assert_eq!((r.width(), r.height()), (4, 2));
        assert_eq!(r.get(0, 0), 10.0);
        assert_eq!(r.get(1, 0), 11.0);
        assert!(r.get(2, 0).is_nan());
        assert_eq!(r.get(3, 1), 9.0);
        assert!(!meta.georeferenced);
    }

    #[test]
    fn byte_pointer_radix_missing_and_valid_minimum() {
        let text = label(
            "SAMPLE_TYPE = PC_REAL\r\nSAMPLE_BITS = 32\r\nMISSING_CONSTANT = 16#FF7FFFFB#\r\nVALID_MINIMUM = -100.0",
            "1025 <BYTES>",
        );
        let vals = [
            1.5f32,
            f32::from_bits(0xFF7F_FFFB),
            -200.0,
            3.0,
            4.0,
            5.0,
            6.0,
            7.0,
        ];
        let data: Vec<u8> = vals.iter().flat_map(|v| v.to_le_bytes()).collect();
        let bytes = file(&text, &data, 1024);
        let (r, meta) = decode_attached(&bytes, 1 << 20).unwrap();
        assert_eq!(r.get(0, 0), 1.5);
        assert!(r.get(1, 0).is_nan() && r.get(2, 0).is_nan());
        assert_eq!(r.stats().valid, 6);
        assert_eq!(meta.nodata.unwrap() as f32, f32::from_bits(0xFF7F_FFFB));
    }

    #[test]
    fn ieee_real_is_big_endian_float() {
        let text = label("SAMPLE_TYPE = IEEE_REAL\r\nSAMPLE_BITS = 32", "17");
        let vals = [1.25f32, -2.5, 3.0, 4.0, 5.0, 6.0, 7.0, 1e6];
        let data: Vec<u8> = vals.iter().flat_map(|v| v.to_be_bytes()).collect();
        let (r, _) = decode_attached(&file(&text, &data, 16 * 64), 1 << 20).unwrap();
        assert_eq!(r.data(), &vals);
        let text = label("SAMPLE_TYPE = PC_REAL\r\nSAMPLE_BITS = 64", "17");
        let data: Vec<u8> = vals
            .iter()
            .flat_map(|&v| f64::from(v).to_le_bytes())
            .collect();
        let (r, _) = decode_attached(&file(&text, &data, 16 * 64), 1 << 20).unwrap();
        assert_eq!(r.data(), &vals);
    }

    #[test]
    fn georeferencing_follows_gdal() {
        let text = label(
            "SAMPLE_TYPE = PC_REAL\r\nSAMPLE_BITS = 32\r\nEND_OBJECT = IMAGE\r\nOBJECT = IMAGE_MAP_PROJECTION\r\n\
             MAP_PROJECTION_TYPE = \"EQUIRECTANGULAR\"\r\nA_AXIS_RADIUS = 3396.19 <KM>\r\n\
             MAP_SCALE = 0.25 <KM/PIXEL>\r\nLINE_PROJECTION_OFFSET = 100.0 <PIXEL>\r\n\
             SAMPLE_PROJECTION_OFFSET = -40.0 <PIXEL>\r\nEND_OBJECT = IMAGE_MAP_PROJECTION\r\nOBJECT = IMAGE",
            "17",
        );
        let bytes = file(&text, &[0u8; 32], 16 * 64);
        let (r, meta) = decode_attached(&bytes, 1 << 20).unwrap();
        assert!(meta.georeferenced);
        let t = r.transform();
        assert_eq!(t.pixel_width(), 250.0);
        assert_eq!(t.origin_x(), 39.5 * 250.0);
        assert_eq!(t.origin_y(), 100.5 * 250.0);
        assert!(r.crs().unwrap().text.contains("Equirectangular"));
    }

    #[test]
    fn bad_labels_are_errors() {
        let past = label("SAMPLE_TYPE = PC_REAL\r\nSAMPLE_BITS = 32", "18");
        let e = decode_attached(&file(&past, &[0u8; 32], 1024), 1 << 20).unwrap_err();
        assert!(e.0.contains("past the end"), "{e}");
        let unknown = label("SAMPLE_TYPE = BCD_REAL\r\nSAMPLE_BITS = 32", "17");
        let e = decode_attached(&file(&unknown, &[0u8; 32], 1024), 1 << 20).unwrap_err();
        assert!(e.0.contains("unknown SAMPLE_TYPE"), "{e}");
        let zero = label("SAMPLE_TYPE = PC_REAL\r\nSAMPLE_BITS = 32", "17")
            .replace("LINES = 2", "LINES = 0");
        assert!(decode_attached(&file(&zero, &[], 1024), 1 << 20).is_err());
        assert!(decode_attached(b"PDS_VERSION_ID = PDS3\nOBJECT = X\n", 100).is_err());
        assert!(decode_attached(b"garbage", 100).is_err());
    }

    #[test]
    fn detached_pointer_with_file_and_records() {
        let l = Label::parse("RECORD_BYTES = 100\n^IMAGE = (\"DTM.IMG\",\n 3)\nEND\n").unwrap();
        assert_eq!(
            l.image_pointer().unwrap(),
            ImagePointer {
                file: Some("DTM.IMG".into()),
                offset: 200
            }
        );
        let l = Label::parse("^IMAGE = \"dtm.img\"\nEND").unwrap();
        assert_eq!(l.image_pointer().unwrap().offset, 0);
    }
}
