//! Reading DEMs and point clouds from disk, writing rasters back.
//!
//! [`read_dem`] asks each format module in turn (a table, `READERS`)
//! whether a file is its own, from the first bytes (GeoTIFF, PLY, NPY,
//! attached-label PDS3) or, for a detached PDS3 label, from the `.LBL`
//! extension or a label beside the `.IMG`; each module reads its format
//! into a [`Dem`]. Writers never leave a
//! partial file: they write to a temporary name in the target's directory and
//! rename it into place.

pub mod framed;
pub mod geotiff;
pub mod npy;
pub mod pds3;
pub mod ply;
pub mod rover_log;

use crate::error::{Error, Result};
use crate::raster::Raster;
use serde::Serialize;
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

/// A whole file, the error naming it.
pub(crate) fn read_bytes(path: &Path) -> Result<Vec<u8>> {
    std::fs::read(path).map_err(|e| Error::io(path, e))
}

/// How a reader takes its file.
enum ReadFn {
    /// From the whole file in memory.
    Bytes(fn(path: &Path, bytes: &[u8], opts: &ReadOptions) -> Result<Dem>),
    /// From the file itself, as a stream: a full-size DTM is then never
    /// held twice (file bytes and cells) while it is decoded.
    File(fn(path: &Path, opts: &ReadOptions) -> Result<Dem>),
}

/// A reader of one format: whether a file is in it (from its first
/// [`SNIFF_BYTES`] bytes and its lower-case extension), and how to read it.
/// To add a format: a module with these two functions, and a row in
/// [`READERS`].
struct Reader {
    sniff: fn(bytes: &[u8], ext: &str) -> bool,
    read: ReadFn,
}

/// How much of a file the sniffers see: every format names itself in its
/// first bytes.
const SNIFF_BYTES: u64 = 4096;

/// Every reader, tried in order; the first that recognises a file reads it.
const READERS: &[Reader] = &[
    Reader {
        sniff: geotiff::sniff,
        read: ReadFn::File(geotiff::read),
    },
    Reader {
        sniff: ply::sniff,
        read: ReadFn::Bytes(ply::read),
    },
    Reader {
        sniff: npy::sniff,
        read: ReadFn::Bytes(npy::read),
    },
    Reader {
        sniff: pds3::sniff,
        read: ReadFn::Bytes(pds3::read),
    },
];

/// Reads a DEM, a PDS3 image or a point cloud (rasterized) from `path`.
pub fn read_dem(path: impl AsRef<Path>, opts: &ReadOptions) -> Result<Dem> {
    use std::io::Read;
    let path = path.as_ref();
    let mut head = Vec::new();
    std::fs::File::open(path)
        .and_then(|f| f.take(SNIFF_BYTES).read_to_end(&mut head))
        .map_err(|e| Error::io(path, e))?;
    let ext = path
        .extension()
        .and_then(|e| e.to_str())
        .unwrap_or("")
        .to_ascii_lowercase();
    if let Some(r) = READERS.iter().find(|r| (r.sniff)(&head, &ext)) {
        return match r.read {
            ReadFn::Bytes(read) => read(path, &read_bytes(path)?, opts),
            ReadFn::File(read) => read(path, opts),
        };
    }
    if head.is_empty() {
        return Err(Error::format(path, "DEM", "the file is empty"));
    }
    Err(Error::format(
        path,
        "DEM",
        "unrecognised format (expected GeoTIFF, PDS3 .IMG/.LBL, PLY or NPY)",
    ))
}

/// Refuses, before any work, an output file that cannot or must not be
/// written: its directory does not exist, it is a directory, or it names
/// one of the inputs (the same file, through any spelling or link), so that
/// no verb overwrites what it reads. A verb with several outputs checks
/// them all first, so that a bad second one never leaves the first behind.
pub fn check_output(output: &Path, inputs: &[&Path]) -> Result<()> {
    check_output_file(output)?;
    let Ok(out) = output.canonicalize() else {
        return Ok(());
    };
    for input in inputs {
        if input.canonicalize().is_ok_and(|i| i == out) {
            return Err(Error::invalid(format!(
                "{}: the output is the input {}; write to another path",
                output.display(),
                input.display()
            )));
        }
    }
    Ok(())
}

/// The directory of an output file exists and the path is not a directory.
fn check_output_file(path: &Path) -> Result<()> {
    if path.is_dir() {
        return Err(Error::invalid(format!(
            "{}: is a directory; name a file to write",
            path.display()
        )));
    }
    let dir = match path.parent() {
        Some(d) if !d.as_os_str().is_empty() => d,
        _ => Path::new("."),
    };
    if !dir.is_dir() {
        return Err(Error::invalid(format!(
            "{}: the directory {} does not exist",
            path.display(),
            dir.display()
        )));
    }
    Ok(())
}

/// Refuses, before any work, an output directory path that is an existing
/// file (a directory is created when the results are written).
pub fn check_output_dir(path: &Path) -> Result<()> {
    if path.exists() && !path.is_dir() {
        return Err(Error::invalid(format!(
            "{}: is a file, not a directory; name a directory for the results",
            path.display()
        )));
    }
    Ok(())
}

/// Checks, before any work, that [`write_atomic`] will be able to replace
/// `path`: its temporary file can be created beside it (and is removed
/// again at once). A verb that rewrites a file after minutes of work
/// (`marsloc calibrate` and its `model.toml`) calls this first, so that a
/// read-only model directory is a one-line error at the start, not at the
/// end.
pub fn check_can_replace(path: &Path) -> Result<()> {
    let tmp = TempFile::new(path)?;
    let made = std::fs::OpenOptions::new()
        .write(true)
        .create(true)
        .truncate(true)
        .open(tmp.path());
    match made {
        Ok(_) => Ok(()),
        Err(e) => Err(Error::invalid(format!(
            "{}: cannot be rewritten ({e}); the directory must be writable",
            path.display()
        ))),
    }
}

/// Writes `bytes` to `path` through a temporary file in the same directory,
/// so that readers never see a partial file and a failure leaves nothing.
pub fn write_atomic(path: impl AsRef<Path>, bytes: &[u8]) -> Result<()> {
    let path = path.as_ref();
    let tmp = TempFile::new(path)?;
    std::fs::write(tmp.path(), bytes)
        .and_then(|_| std::fs::rename(tmp.path(), path))
        .map_err(|e| Error::io(path, e))
}

/// Temporary files being written and output directories this process
/// created, so that an interrupt handler can leave nothing behind
/// ([`remove_partial_outputs`]).
static IN_FLIGHT: std::sync::Mutex<(Vec<PathBuf>, Vec<PathBuf>)> =
    std::sync::Mutex::new((Vec::new(), Vec::new()));

fn in_flight() -> std::sync::MutexGuard<'static, (Vec<PathBuf>, Vec<PathBuf>)> {
    // The lists stay consistent whatever panicked while holding the lock.
    IN_FLIGHT.lock().unwrap_or_else(|e| e.into_inner())
}

/// A temporary file beside its final path, registered while it exists;
/// dropped, it is removed (nothing to remove once renamed into place).
pub(crate) struct TempFile {
    path: PathBuf,
}

impl TempFile {
    /// The temporary path for `final_path`, registered.
    pub(crate) fn new(final_path: &Path) -> Result<Self> {
        let path = temporary_path(final_path)?;
        in_flight().0.push(path.clone());
        Ok(Self { path })
    }

    /// Where to write.
    pub(crate) fn path(&self) -> &Path {
        &self.path
    }
}

impl Drop for TempFile {
    fn drop(&mut self) {
        let _ = std::fs::remove_file(&self.path);
        in_flight().0.retain(|p| p != &self.path);
    }
}

/// Creates an output directory (and its parents), remembering it when it
/// is new, so that an interrupt removes it again if it is still empty.
pub fn create_output_dir(path: &Path) -> Result<()> {
    let new = !path.exists();
    std::fs::create_dir_all(path).map_err(|e| Error::io(path, e))?;
    if new {
        in_flight().1.push(path.to_path_buf());
    }
    Ok(())
}

/// Removes every temporary file being written and every output directory
/// this process created that is still empty: what a Ctrl-C or SIGTERM
/// handler calls before exiting, and the CLI on an error, so that an
/// interrupted or failed verb leaves no `.NAME.PID.tmp` and no empty
/// directory behind.
pub fn remove_partial_outputs() {
    let mut f = in_flight();
    for p in f.0.drain(..) {
        let _ = std::fs::remove_file(p);
    }
    for d in f.1.drain(..).rev() {
        let _ = std::fs::remove_dir(d);
    }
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
        RasterFormat::Npy => npy::write_raster(raster, path),
    }
}

/// The temporary name a file is written under before it is renamed into place.
pub(crate) fn temporary_path(path: &Path) -> Result<PathBuf> {
    let name = path
        .file_name()
        .ok_or_else(|| Error::invalid(format!("{}: not a file path", path.display())))?;
    let mut tmp_name = std::ffi::OsString::from(".");
    tmp_name.push(name);
    tmp_name.push(format!(".{}.tmp", std::process::id()));
    Ok(path.with_file_name(tmp_name))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::io::npy::NpyStreamWriter;
    use crate::raster::GeoTransform;

    #[test]
    fn check_can_replace_leaves_nothing_and_refuses_a_directory_it_cannot_write() {
        let dir = tempfile::tempdir().unwrap();
        let file = dir.path().join("model.toml");
        std::fs::write(&file, "kind = 1\n").unwrap();
        check_can_replace(&file).unwrap();
        // The file is untouched and no temporary file is left.
        assert_eq!(std::fs::read_to_string(&file).unwrap(), "kind = 1\n");
        assert_eq!(std::fs::read_dir(dir.path()).unwrap().count(), 1);
        let gone = dir.path().join("missing").join("model.toml");
        let err = check_can_replace(&gone).unwrap_err().to_string();
        assert!(
            err.contains("missing/model.toml") && err.contains("writable"),
            "{err}"
        );
        #[cfg(unix)]
        {
            use std::os::unix::fs::PermissionsExt;
            std::fs::set_permissions(dir.path(), std::fs::Permissions::from_mode(0o555)).unwrap();
            // A privileged user writes anyway; the refusal is only checked
            // where the directory really is read-only.
            let read_only = std::fs::write(dir.path().join("probe"), "").is_err();
            let result = check_can_replace(&file);
            std::fs::set_permissions(dir.path(), std::fs::Permissions::from_mode(0o755)).unwrap();
            if read_only {
                assert!(
                    result
                        .unwrap_err()
                        .to_string()
                        .contains("cannot be rewritten")
                );
            }
        }
    }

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
