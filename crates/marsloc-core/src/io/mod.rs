//! Reading DEMs and point clouds from disk, writing rasters back.
//!
//! [`read_dem`] recognises the format from the file's first bytes (GeoTIFF,
//! attached-label PDS3, PLY, NPY) or, for a detached PDS3 label, from the
//! `.LBL` extension or a label beside the `.IMG`. Writers never leave a
//! partial file: they write to a temporary name in the target's directory and
//! rename it into place.

pub mod geotiff;
pub mod npy;
pub mod pds3;
pub mod ply;

use crate::error::{Error, Result};
use crate::raster::{Crs, GeoTransform, Raster};
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};

pub use ply::PointFilter;

/// The default bound on raster size when reading: 2^30 cells (4 GiB of f32).
pub const DEFAULT_MAX_CELLS: usize = 1 << 30;

/// The file formats marsloc reads.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
pub enum DemFormat {
    /// A (Geo)TIFF raster.
    GeoTiff,
    /// A PDS3 image with an attached or detached label.
    Pds3,
    /// A PLY point cloud, rasterized on reading.
    Ply,
    /// A NumPy `.npy` array.
    Npy,
}

impl DemFormat {
    /// The name printed by `dem info`.
    pub fn name(self) -> &'static str {
        match self {
            DemFormat::GeoTiff => "GeoTIFF",
            DemFormat::Pds3 => "PDS3",
            DemFormat::Ply => "PLY",
            DemFormat::Npy => "NPY",
        }
    }
}

/// How to read a file: point-cloud rasterization settings and a size bound.
#[derive(Debug, Clone)]
pub struct ReadOptions {
    /// Cell size for rasterizing point clouds, in metres (default 1).
    pub point_resolution_m: f64,
    /// Keep only points whose property equals a value.
    pub point_filter: Option<PointFilter>,
    /// Refuse rasters with more cells than this.
    pub max_cells: usize,
}

impl Default for ReadOptions {
    fn default() -> Self {
        Self {
            point_resolution_m: 1.0,
            point_filter: None,
            max_cells: DEFAULT_MAX_CELLS,
        }
    }
}

/// A raster read from disk, with what its file said about it.
#[derive(Debug, Clone)]
pub struct Dem {
    /// The elevations.
    pub raster: Raster,
    /// The format it was read as.
    pub format: DemFormat,
    /// Whether the file placed the raster on the ground.
    pub georeferenced: bool,
    /// The file's no-data value, when it declared one.
    pub nodata: Option<f64>,
    /// Sample type as stored (`float32`, `PC_REAL 32`, `points`).
    pub sample_type: String,
    /// Mean colour per cell for point clouds with red/green/blue.
    pub color: Option<Vec<[u8; 3]>>,
    /// Number of points rasterized, for point clouds.
    pub points_used: Option<usize>,
}

fn read_bytes(path: &Path) -> Result<Vec<u8>> {
    std::fs::read(path).map_err(|e| Error::io(path, e))
}

/// Reads a DEM, a PDS3 image or a point cloud (rasterized) from `path`.
pub fn read_dem(path: impl AsRef<Path>, opts: &ReadOptions) -> Result<Dem> {
    let path = path.as_ref();
    let bytes = read_bytes(path)?;
    let ext = path
        .extension()
        .and_then(|e| e.to_str())
        .unwrap_or("")
        .to_ascii_lowercase();
    if bytes.starts_with(b"II*\0")
        || bytes.starts_with(b"MM\0*")
        || bytes.starts_with(b"II+\0")
        || bytes.starts_with(b"MM\0+")
    {
        let (raster, meta) =
            geotiff::decode(&bytes, opts.max_cells).map_err(|e| e.at(path, "GeoTIFF"))?;
        return Ok(Dem {
            raster,
            format: DemFormat::GeoTiff,
            georeferenced: meta.georeferenced,
            nodata: meta.nodata,
            sample_type: meta.sample_type.to_string(),
            color: None,
            points_used: None,
        });
    }
    if pds3::looks_like_pds3(&bytes) {
        if ext == "lbl" {
            return read_detached_pds3(path, &bytes, opts);
        }
        let (raster, meta) =
            pds3::decode_attached(&bytes, opts.max_cells).map_err(|e| e.at(path, "PDS3"))?;
        return Ok(pds3_dem(raster, meta));
    }
    if bytes.starts_with(b"ply") {
        let cloud = ply::read_points(&bytes[..]).map_err(|e| e.at(path, "PLY"))?;
        let r = ply::rasterize(
            &cloud,
            opts.point_resolution_m,
            opts.point_filter.as_ref(),
            opts.max_cells,
        )
        .map_err(|e| e.at(path, "PLY"))?;
        return Ok(Dem {
            raster: r.raster,
            format: DemFormat::Ply,
            georeferenced: true,
            nodata: None,
            sample_type: format!("{} points", r.points_used),
            color: r.color,
            points_used: Some(r.points_used),
        });
    }
    if bytes.starts_with(b"\x93NUMPY") {
        return read_npy(path, &bytes, opts);
    }
    if ext == "img" {
        if let Some(label) = sibling_with_extension(path, "lbl") {
            let label_bytes = read_bytes(&label)?;
            return read_detached_pds3(&label, &label_bytes, opts);
        }
        return Err(Error::format(
            path,
            "PDS3",
            "no attached label and no .LBL file beside it",
        ));
    }
    if bytes.is_empty() {
        return Err(Error::format(path, "DEM", "the file is empty"));
    }
    Err(Error::format(
        path,
        "DEM",
        "unrecognised format (expected GeoTIFF, PDS3 .IMG/.LBL, PLY or NPY)",
    ))
}

fn pds3_dem(raster: Raster, meta: pds3::Pds3Meta) -> Dem {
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

fn read_detached_pds3(label_path: &Path, label_bytes: &[u8], opts: &ReadOptions) -> Result<Dem> {
    let text = String::from_utf8_lossy(pds3::attached_label_text(label_bytes));
    let label = pds3::Label::parse(&text).map_err(|e| e.at(label_path, "PDS3"))?;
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
    let (raster, meta) = pds3::decode_image(&label, &data, ptr.offset, opts.max_cells)
        .map_err(|e| e.at(&data_path, "PDS3"))?;
    Ok(pds3_dem(raster, meta))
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

fn read_npy(path: &Path, bytes: &[u8], opts: &ReadOptions) -> Result<Dem> {
    let (w, h, data, ty) = npy::decode_2d(bytes, opts.max_cells).map_err(|e| e.at(path, "NPY"))?;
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

/// Writes `bytes` to `path` through a temporary file in the same directory,
/// so that readers never see a partial file and a failure leaves nothing.
pub fn write_atomic(path: impl AsRef<Path>, bytes: &[u8]) -> Result<()> {
    let path = path.as_ref();
    let tmp = temporary_path(path)?;
    let result = std::fs::write(&tmp, bytes).and_then(|_| std::fs::rename(&tmp, path));
    if let Err(e) = result {
        let _ = std::fs::remove_file(&tmp);
        return Err(Error::io(path, e));
    }
    Ok(())
}

/// The raster output formats.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum RasterFormat {
    /// Float32 GeoTIFF with georeferencing.
    GeoTiff,
    /// Float32 NPY with a `.geo.json` sidecar.
    Npy,
}

impl RasterFormat {
    /// The format implied by a file name's extension.
    pub fn from_path(path: &Path) -> Result<Self> {
        match path
            .extension()
            .and_then(|e| e.to_str())
            .map(str::to_ascii_lowercase)
            .as_deref()
        {
            Some("tif" | "tiff") => Ok(Self::GeoTiff),
            Some("npy") => Ok(Self::Npy),
            _ => Err(Error::invalid(format!(
                "{}: output must end in .tif, .tiff or .npy",
                path.display()
            ))),
        }
    }
}

/// Writes a raster as GeoTIFF or NPY, chosen by the extension of `path`.
pub fn write_raster(raster: &Raster, path: impl AsRef<Path>) -> Result<()> {
    let path = path.as_ref();
    match RasterFormat::from_path(path)? {
        RasterFormat::GeoTiff => {
            let bytes = geotiff::encode(raster).map_err(|e| e.at(path, "GeoTIFF"))?;
            write_atomic(path, &bytes)
        }
        RasterFormat::Npy => {
            let shape = [raster.height() as u64, raster.width() as u64];
            let bytes = npy::encode_f32(&shape, raster.data()).map_err(|e| e.at(path, "NPY"))?;
            let t = raster.transform();
            let geo = NpyGeo {
                origin_x: t.origin_x(),
                origin_y: t.origin_y(),
                pixel_width: t.pixel_width(),
                pixel_height: t.pixel_height(),
                crs: raster.crs().map(|c| c.text.clone()),
            };
            let json =
                serde_json::to_vec_pretty(&geo).map_err(|e| Error::invalid(e.to_string()))?;
            write_atomic(npy_sidecar(path), &json)?;
            write_atomic(path, &bytes)
        }
    }
}

/// Writes an N-dimensional float32 array as NPY (no sidecar).
pub fn write_npy_f32(path: impl AsRef<Path>, shape: &[u64], data: &[f32]) -> Result<()> {
    let path = path.as_ref();
    let bytes = npy::encode_f32(shape, data).map_err(|e| e.at(path, "NPY"))?;
    write_atomic(path, &bytes)
}

/// The temporary name a file is written under before it is renamed into place.
fn temporary_path(path: &Path) -> Result<PathBuf> {
    let name = path
        .file_name()
        .ok_or_else(|| Error::invalid(format!("{}: not a file path", path.display())))?;
    let mut tmp_name = std::ffi::OsString::from(".");
    tmp_name.push(name);
    tmp_name.push(format!(".{}.tmp", std::process::id()));
    Ok(path.with_file_name(tmp_name))
}

/// Streams a float32 NPY array of known shape to disk in chunks, for arrays
/// too large to hold in memory. The data goes to a temporary file that
/// [`NpyStreamWriter::finish`] renames into place; dropped unfinished, the
/// temporary file is removed.
pub struct NpyStreamWriter {
    path: PathBuf,
    tmp: PathBuf,
    writer: Option<npyz::NpyWriter<f32, std::io::BufWriter<std::fs::File>>>,
    remaining: u64,
}

impl NpyStreamWriter {
    /// Starts writing an array of `shape` to `path`.
    pub fn create(path: impl AsRef<Path>, shape: &[u64]) -> Result<Self> {
        use npyz::WriterBuilder;
        let path = path.as_ref().to_path_buf();
        let tmp = temporary_path(&path)?;
        let file = std::fs::File::create(&tmp).map_err(|e| Error::io(&path, e))?;
        let writer = npyz::WriteOptions::new()
            .default_dtype()
            .shape(shape)
            .writer(std::io::BufWriter::new(file))
            .begin_nd()
            .map_err(|e| {
                let _ = std::fs::remove_file(&tmp);
                Error::io(&path, e)
            })?;
        Ok(Self {
            path,
            tmp,
            writer: Some(writer),
            remaining: shape.iter().product(),
        })
    }

    /// Appends values in C order.
    pub fn write(&mut self, values: &[f32]) -> Result<()> {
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
    pub fn finish(mut self) -> Result<()> {
        if self.remaining != 0 {
            return Err(Error::invalid(format!(
                "{}: {} values missing",
                self.path.display(),
                self.remaining
            )));
        }
        let w = self.writer.take().expect("writer present until finish");
        w.finish().map_err(|e| Error::io(&self.path, e))?;
        std::fs::rename(&self.tmp, &self.path).map_err(|e| Error::io(&self.path, e))
    }
}

impl Drop for NpyStreamWriter {
    fn drop(&mut self) {
        if self.writer.is_some() {
            self.writer = None;
            let _ = std::fs::remove_file(&self.tmp);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn write_and_read_back_both_formats() {
        let dir = tempfile::tempdir().unwrap();
        let t = GeoTransform::new(1000.0, 2000.0, 0.5, 0.5).unwrap();
        let r = Raster::from_fn(6, 4, t, |c, row| (c * row) as f32).unwrap();
        for name in ["a.tif", "a.npy"] {
            let p = dir.path().join(name);
            write_raster(&r, &p).unwrap();
            let d = read_dem(&p, &ReadOptions::default()).unwrap();
            assert_eq!(d.raster.data(), r.data());
            assert_eq!(d.raster.transform(), r.transform());
            assert!(d.georeferenced);
        }
        // Nothing but the outputs (no temporary files) is left.
        let mut names: Vec<_> = std::fs::read_dir(dir.path())
            .unwrap()
            .map(|e| e.unwrap().file_name().into_string().unwrap())
            .collect();
        names.sort();
        assert_eq!(names, ["a.npy", "a.npy.geo.json", "a.tif"]);
        assert!(write_raster(&r, dir.path().join("a.png")).is_err());
    }

    #[test]
    fn streamed_npy_appears_only_when_complete() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("s.npy");
        let mut w = NpyStreamWriter::create(&p, &[2, 2, 3]).unwrap();
        w.write(&[0.0; 6]).unwrap();
        assert!(!p.exists());
        w.write(&[1.0; 6]).unwrap();
        assert!(w.write(&[1.0]).is_err());
        w.finish().unwrap();
        let bytes = std::fs::read(&p).unwrap();
        let npy = npyz::NpyFile::new(&bytes[..]).unwrap();
        assert_eq!(npy.shape(), &[2, 2, 3]);
        // An unfinished stream leaves nothing behind.
        let q = dir.path().join("q.npy");
        let mut w = NpyStreamWriter::create(&q, &[4]).unwrap();
        w.write(&[1.0]).unwrap();
        assert!(w.finish().is_err());
        assert_eq!(std::fs::read_dir(dir.path()).unwrap().count(), 1);
    }

    #[test]
    fn errors_name_the_file() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("junk.tif");
        std::fs::write(&p, b"not a raster").unwrap();
        let e = read_dem(&p, &ReadOptions::default())
            .unwrap_err()
            .to_string();
        assert!(e.contains("junk.tif") && e.contains("unrecognised"), "{e}");
        let missing = read_dem(dir.path().join("none.tif"), &ReadOptions::default()).unwrap_err();
        assert!(missing.to_string().contains("none.tif"));
    }

    #[test]
    fn detached_label_finds_its_data_case_insensitively() {
        let dir = tempfile::tempdir().unwrap();
        let label = "PDS_VERSION_ID = PDS3\nRECORD_BYTES = 8\n^IMAGE = (\"DATA.IMG\", 2)\nOBJECT = IMAGE\n\
                     LINES = 1\nLINE_SAMPLES = 2\nSAMPLE_TYPE = LSB_INTEGER\nSAMPLE_BITS = 32\nEND_OBJECT = IMAGE\nEND\n";
        std::fs::write(dir.path().join("data.lbl"), label).unwrap();
        let mut data = vec![0u8; 8];
        data.extend_from_slice(&7i32.to_le_bytes());
        data.extend_from_slice(&(-3i32).to_le_bytes());
        std::fs::write(dir.path().join("data.img"), &data).unwrap();
        for p in ["data.lbl", "data.img"] {
            let d = read_dem(dir.path().join(p), &ReadOptions::default()).unwrap();
            assert_eq!(d.raster.data(), &[7.0, -3.0]);
            assert_eq!(d.format, DemFormat::Pds3);
        }
    }
}
