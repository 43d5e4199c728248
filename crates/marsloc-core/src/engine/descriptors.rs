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
//! It scales to a full-size HiRISE DTM (about 6 x 20 km at 1 m):
//! - **Tiled**: the map is cut into [`TILE`] x [`TILE`]-cell tiles, each
//!   holding all channels of its cells, so a fix reads the few tiles its
//!   window covers.
//! - **Memory-mapped** ([`DescriptorMap::open`], `memmap2`): the file is
//!   never read whole; the pages a fix touches are the ones it needs.
//! - **Compact** ([`Precision`]): IEEE half floats (2 bytes a channel), or
//!   int8 with one scale per channel and tile (1 byte a channel). The
//!   descriptors are unit vectors, so int8 is off by at most
//!   [`Precision::score_tolerance`] in a score.
//! - **Built in parallel and in shards** ([`DescriptorMap::build`]): rows
//!   of tiles are independent, so every thread takes one, and `--shard I/N`
//!   writes one contiguous range of them into a part file;
//!   [`DescriptorMap::merge`] joins the parts into the file one unsharded
//!   run writes, byte for byte.
//!
//! File format (`.desc`): the bytes `MLDESC2\n`, a little-endian u32
//! header length, a JSON header ([`DescriptorHeader`]) padded with spaces
//! so that the body starts at a multiple of 64 bytes, then the tiles,
//! row-major from the north-west. A tile is `descriptor x TILE x TILE`
//! values, channel-major, rows from the north; cells past the map's east or
//! south edge are 0. An f16 value is little-endian; an int8 tile starts
//! with its `descriptor` little-endian f32 scales (value = q x scale). The
//! header names the weights' fingerprint and the DEM's, so a cache made by
//! another model or for another map is refused.

use super::dense::{DenseModel, dense_input};
use crate::error::{Error, Result};
use crate::io::{TempFile, framed};
use crate::model::dem_fingerprint;
use crate::raster::Raster;
use crate::shard::Shard;
use rayon::prelude::*;
use serde::{Deserialize, Serialize};
use std::io::Write;
use std::ops::Range;
use std::path::{Path, PathBuf};

const MAGIC: &[u8] = b"MLDESC2\n";
/// What every version of the format starts with.
const FAMILY: &[u8] = b"MLDESC";
/// The body starts at a multiple of this many bytes.
const ALIGN: usize = 64;
/// Cells per side of a tile.
pub const TILE: usize = 64;
const WHAT: &str = "descriptor file";

/// How a descriptor value is stored.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Precision {
    /// IEEE half float: 2 bytes, about 3 significant digits.
    F16,
    /// int8 with an f32 scale per channel and tile: 1 byte.
    I8,
}

impl std::str::FromStr for Precision {
    type Err = Error;
    fn from_str(s: &str) -> Result<Self> {
        match s {
            "f16" => Ok(Self::F16),
            "i8" | "int8" => Ok(Self::I8),
            _ => Err(Error::invalid(format!(
                "--precision {s:?}: give f16 (2 bytes a value) or i8 (1 byte)"
            ))),
        }
    }
}

impl std::fmt::Display for Precision {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(match self {
            Self::F16 => "f16",
            Self::I8 => "i8",
        })
    }
}

impl Precision {
    /// Bytes of one tile of `d` channels.
    pub fn tile_bytes(self, d: usize) -> usize {
        match self {
            Self::F16 => 2 * d * TILE * TILE,
            Self::I8 => 4 * d + d * TILE * TILE,
        }
    }

    /// The most a score (the mean over observed cells of the dot product of
    /// a unit local descriptor with the stored one) can move from the f32
    /// descriptors' score. int8 rounds each value by at most half a step of
    /// its tile's scale, which is at most 1/127 for unit vectors, so the
    /// stored vector moves by at most `sqrt(d) / 254`; f16's relative
    /// rounding of 2^-11 moves it by at most 2^-11.
    pub fn score_tolerance(self, d: usize) -> f32 {
        match self {
            Self::F16 => 1.0 / 2048.0,
            Self::I8 => (d as f32).sqrt() / 254.0,
        }
    }
}

/// Which rows of tiles a shard's part file holds.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct Part {
    /// The shard, from 0.
    pub shard: usize,
    /// How many shards the build was split into.
    pub shards: usize,
    /// First row of tiles held.
    pub first_tile_row: usize,
    /// One past the last row of tiles held.
    pub end_tile_row: usize,
}

/// What a descriptor file says about itself.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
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
    /// How values are stored.
    pub precision: Precision,
    /// Cells per side of a tile.
    pub tile: usize,
    /// In a shard's part file, what it holds; absent in a whole cache.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub part: Option<Part>,
}

impl DescriptorHeader {
    /// Refuses a cache made by other weights than `model`'s, or with another
    /// descriptor length; `path` names it in the error. The part of
    /// [`DescriptorMap::check`] that needs no orbital map.
    pub fn check_model(&self, model: &DenseModel, path: &Path) -> Result<()> {
        let bad = |r: &str| Err(Error::format(path, WHAT, r));
        if self.model_fingerprint != format!("{:016x}", model.fingerprint()) {
            return bad("it was made by another dense model (weights differ)");
        }
        if self.descriptor != model.file.dense.descriptor {
            return bad("its descriptor length differs from the model's");
        }
        Ok(())
    }
}

impl DescriptorHeader {
    /// Tiles per row and rows of tiles.
    pub fn tiles(&self) -> (usize, usize) {
        (
            self.width.div_ceil(self.tile),
            self.height.div_ceil(self.tile),
        )
    }

    /// Bytes of one tile.
    pub fn tile_bytes(&self) -> usize {
        self.precision.tile_bytes(self.descriptor)
    }

    /// Bytes of the body of a file holding `tile_rows` rows of tiles.
    pub fn body_bytes(&self, tile_rows: usize) -> u64 {
        (tile_rows * self.tiles().0) as u64 * self.tile_bytes() as u64
    }
}

/// The descriptor map of a whole orbital DEM, memory-mapped from its file.
#[derive(Debug)]
pub struct DescriptorMap {
    /// Provenance and size.
    pub header: DescriptorHeader,
    map: memmap2::Mmap,
    /// Where the body starts in `map`.
    body: usize,
}

/// What [`DescriptorMap::build`] will write, known before any work.
#[derive(Debug, Clone)]
pub struct BuildPlan {
    /// The header of the whole cache (a part's names its rows of tiles).
    pub header: DescriptorHeader,
    /// The rows of tiles this run computes.
    pub tile_rows: Range<usize>,
    /// Where it writes: the cache, or the shard's part file beside it.
    pub path: PathBuf,
    /// The size of that file.
    pub bytes: u64,
}

impl DescriptorMap {
    /// What building the cache of `dem` (named `name` in the header) with
    /// `model` into `path` means for `shard`, checked before any work: the
    /// file it writes, and its size.
    pub fn plan(
        model: &DenseModel,
        dem: &Raster,
        name: &str,
        precision: Precision,
        shard: Shard,
        path: &Path,
    ) -> Result<BuildPlan> {
        let mut header = DescriptorHeader {
            dem: name.to_string(),
            dem_fingerprint: dem_fingerprint(dem),
            model_fingerprint: format!("{:016x}", model.fingerprint()),
            width: dem.width(),
            height: dem.height(),
            descriptor: model.file.dense.descriptor,
            precision,
            tile: TILE,
            part: None,
        };
        let rows = header.tiles().1;
        let tile_rows = shard.range(rows);
        if tile_rows.is_empty() {
            return Err(Error::invalid(format!(
                "--shard {}/{}: the map has {rows} rows of {TILE}-cell tiles, so shard {} would \
                 hold none; use at most {rows} shards",
                shard.index, shard.count, shard.index
            )));
        }
        let path = if shard.is_whole() {
            path.to_path_buf()
        } else {
            header.part = Some(Part {
                shard: shard.index,
                shards: shard.count,
                first_tile_row: tile_rows.start,
                end_tile_row: tile_rows.end,
            });
            shard.part_path(path)
        };
        let head = framed::head(&path, MAGIC, &header, ALIGN)?.len() as u64;
        let bytes = head + header.body_bytes(tile_rows.len());
        Ok(BuildPlan {
            header,
            tile_rows,
            path,
            bytes,
        })
    }

    /// Computes the plan's rows of tiles of `dem` (every thread of the
    /// current rayon pool takes a row of tiles) and writes them
    /// (atomically) to the plan's path; `progress(done, total)` is called
    /// per row of tiles.
    pub fn build(
        model: &DenseModel,
        dem: &Raster,
        plan: &BuildPlan,
        mut progress: impl FnMut(usize, usize),
    ) -> Result<()> {
        let h = &plan.header;
        if (h.width, h.height) != (dem.width(), dem.height()) {
            return Err(Error::invalid("the build plan is for another DEM"));
        }
        let path = &plan.path;
        let tmp = TempFile::new(path)?;
        let io = |e| Error::io(path, e);
        let mut out = std::io::BufWriter::with_capacity(
            1 << 20,
            std::fs::File::create(tmp.path()).map_err(io)?,
        );
        out.write_all(&framed::head(path, MAGIC, h, ALIGN)?)
            .map_err(io)?;
        let rows: Vec<usize> = plan.tile_rows.clone().collect();
        // A few rows of tiles per thread at a time: all threads busy, and
        // memory bounded by what they hold.
        let batch = 2 * rayon::current_num_threads().max(1);
        let mut done = 0;
        for chunk in rows.chunks(batch) {
            let encoded: Vec<Vec<u8>> = chunk
                .par_iter()
                .map(|&ty| encode_tile_row(model, dem, h, ty))
                .collect();
            for bytes in encoded {
                out.write_all(&bytes).map_err(io)?;
            }
            done += chunk.len();
            progress(done, rows.len());
        }
        out.into_inner()
            .map_err(|e| io(e.into_error()))?
            .sync_all()
            .map_err(io)?;
        std::fs::rename(tmp.path(), path).map_err(io)
    }

    /// Builds the whole cache of `dem` into `path` and opens it: the plain
    /// path for a map small enough not to need shards.
    pub fn create(
        model: &DenseModel,
        dem: &Raster,
        name: &str,
        precision: Precision,
        path: &Path,
    ) -> Result<Self> {
        let plan = Self::plan(model, dem, name, precision, Shard::WHOLE, path)?;
        Self::build(model, dem, &plan, |_, _| {})?;
        Self::open(path)
    }

    /// Joins the part files of every shard of one build of `path` (written
    /// by [`DescriptorMap::build`] with shards) into `path`, the file one
    /// unsharded run writes. Refused, naming the file, when a part is
    /// missing, damaged, twice there or of another build. Returns the
    /// header and the part files (left in place).
    pub fn merge(path: &Path) -> Result<(DescriptorHeader, Vec<PathBuf>)> {
        let dir = match path.parent() {
            Some(d) if !d.as_os_str().is_empty() => d.to_path_buf(),
            _ => PathBuf::from("."),
        };
        let stem = format!(
            "{}.part-",
            path.file_name().unwrap_or_default().to_string_lossy()
        );
        let mut parts = Vec::new();
        for entry in std::fs::read_dir(&dir).map_err(|e| Error::io(&dir, e))? {
            let p = entry.map_err(|e| Error::io(&dir, e))?.path();
            let name = p.file_name().unwrap_or_default().to_string_lossy();
            // A shard's temporary file starts with a dot, so never matches.
            if name.starts_with(&stem) {
                parts.push(p);
            }
        }
        if parts.is_empty() {
            return Err(Error::invalid(format!(
                "{}: no {stem}I-of-N to merge (run embed with --shard I/N first)",
                path.display()
            )));
        }
        let mut heads = Vec::new();
        for p in &parts {
            let (h, body, len) = Self::head_of(p)?;
            let part = h
                .part
                .clone()
                .ok_or_else(|| Error::format(p, WHAT, "a whole cache, not a shard's part file"))?;
            let rows = part.end_tile_row.checked_sub(part.first_tile_row);
            if rows.is_none_or(|n| len != body as u64 + h.body_bytes(n)) {
                return Err(Error::format(
                    p,
                    WHAT,
                    "truncated (its shard did not finish?)",
                ));
            }
            heads.push((part, h, body, p.clone()));
        }
        heads.sort_by_key(|(part, ..)| part.shard);
        let (first, whole) = {
            let (part, h, ..) = &heads[0];
            let mut whole = h.clone();
            whole.part = None;
            (part.clone(), whole)
        };
        let mut next_row = 0;
        for (k, (part, h, _, p)) in heads.iter().enumerate() {
            let mut same = h.clone();
            same.part = None;
            if same != whole || part.shards != first.shards {
                return Err(Error::format(
                    p,
                    WHAT,
                    format!(
                        "from another build than {} (model, DEM, precision or shard count differ)",
                        heads[0].3.display()
                    ),
                ));
            }
            if part.shard != k || part.first_tile_row != next_row {
                let missing: Vec<usize> = (0..first.shards)
                    .filter(|i| !heads.iter().any(|(q, ..)| q.shard == *i))
                    .collect();
                return Err(Error::invalid(format!(
                    "{}: shards {missing:?} of {} have not written their part yet, or a part appears twice",
                    path.display(),
                    first.shards
                )));
            }
            next_row = part.end_tile_row;
        }
        if heads.len() != first.shards || next_row != whole.tiles().1 {
            return Err(Error::invalid(format!(
                "{}: the parts hold rows of tiles 0..{next_row} of {}; some shards have not written theirs",
                path.display(),
                whole.tiles().1
            )));
        }
        let tmp = TempFile::new(path)?;
        let io = |e| Error::io(path, e);
        let mut out = std::io::BufWriter::with_capacity(
            1 << 20,
            std::fs::File::create(tmp.path()).map_err(io)?,
        );
        out.write_all(&framed::head(path, MAGIC, &whole, ALIGN)?)
            .map_err(io)?;
        for (_, _, body, p) in &heads {
            use std::io::Seek;
            let mut f = std::fs::File::open(p).map_err(|e| Error::io(p, e))?;
            f.seek(std::io::SeekFrom::Start(*body as u64))
                .map_err(|e| Error::io(p, e))?;
            std::io::copy(&mut f, &mut out).map_err(|e| Error::io(p, e))?;
        }
        out.into_inner()
            .map_err(|e| io(e.into_error()))?
            .sync_all()
            .map_err(io)?;
        std::fs::rename(tmp.path(), path).map_err(io)?;
        Ok((whole, heads.into_iter().map(|(.., p)| p).collect()))
    }

    /// Refuses a cache made by other weights or for another map.
    pub fn check(&self, model: &DenseModel, dem: &Raster, path: &Path) -> Result<()> {
        let bad = |r: String| Error::format(path, WHAT, r);
        self.header.check_model(model, path)?;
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
    /// Only the tiles the crop covers are read.
    pub fn crop(&self, c0: i64, r0: i64, w: usize, h: usize) -> Vec<f32> {
        let hd = &self.header;
        let (mw, mh) = (hd.width as i64, hd.height as i64);
        let (d, t) = (hd.descriptor, hd.tile);
        let mut out = vec![0.0f32; d * w * h];
        // The part of the crop that lies on the map.
        let (ca, cb) = (c0.max(0), (c0 + w as i64).min(mw));
        let (ra, rb) = (r0.max(0), (r0 + h as i64).min(mh));
        if ca >= cb || ra >= rb {
            return out;
        }
        let (ca, cb, ra, rb) = (ca as usize, cb as usize, ra as usize, rb as usize);
        let tiles_x = hd.tiles().0;
        let tb = hd.tile_bytes();
        // Ask for every tile the crop covers at once: each is one request
        // to the disk, not one per page as the random-access advice would
        // make it for a cache that is not in the page cache yet.
        #[cfg(unix)]
        for ty in ra / t..rb.div_ceil(t) {
            for tx in ca / t..cb.div_ceil(t) {
                let at = self.body + (ty * tiles_x + tx) * tb;
                let _ = self.map.advise_range(memmap2::Advice::WillNeed, at, tb);
            }
        }
        for ty in ra / t..rb.div_ceil(t) {
            for tx in ca / t..cb.div_ceil(t) {
                let tile = &self.map[self.body + (ty * tiles_x + tx) * tb..][..tb];
                // The tile's columns and rows inside the crop.
                let (x0, x1) = (ca.max(tx * t), cb.min((tx + 1) * t));
                let (y0, y1) = (ra.max(ty * t), rb.min((ty + 1) * t));
                let len = x1 - x0;
                for k in 0..d {
                    for y in y0..y1 {
                        let at = (k * t + y - ty * t) * t + x0 - tx * t;
                        let dst = (y as i64 - r0) as usize * w + (x0 as i64 - c0) as usize;
                        let dst = &mut out[k * w * h + dst..][..len];
                        match hd.precision {
                            Precision::F16 => f16_to_f32(&tile[2 * at..][..2 * len], dst),
                            Precision::I8 => {
                                let s = f32::from_le_bytes(
                                    tile[4 * k..4 * k + 4].try_into().expect("4 bytes"),
                                );
                                let q = &tile[4 * d + at..][..len];
                                for (o, &b) in dst.iter_mut().zip(q) {
                                    *o = (b as i8) as f32 * s;
                                }
                            }
                        }
                    }
                }
            }
        }
        out
    }

    /// True when the file at `path` starts like a descriptor file (of any
    /// version, so that an old one reaches [`DescriptorMap::open`]'s
    /// explanation).
    pub fn sniff(path: &Path) -> bool {
        framed::sniff(path, FAMILY)
    }

    /// The header of the file at `path`, where its body starts, and its
    /// length.
    fn head_of(path: &Path) -> Result<(DescriptorHeader, usize, u64)> {
        let mut f = std::fs::File::open(path).map_err(|e| Error::io(path, e))?;
        let len = f.metadata().map_err(|e| Error::io(path, e))?.len();
        let (h, body): (DescriptorHeader, u64) = match framed::read_head(path, &mut f, MAGIC, WHAT)
        {
            Ok(head) => head,
            // Another version of the format: say so, not just "no header".
            Err(_) if Self::sniff(path) => {
                return Err(Error::format(
                    path,
                    WHAT,
                    "an untiled cache from an earlier marsloc: run marsloc embed again",
                ));
            }
            Err(e) => return Err(e),
        };
        let bad = |r: &str| Error::format(path, WHAT, r);
        if h.tile == 0 || h.tile > 4096 || h.descriptor == 0 || h.descriptor > 4096 {
            return Err(bad("implausible tile or descriptor size in the header"));
        }
        if h.width == 0 || h.height == 0 || h.width > 1 << 24 || h.height > 1 << 24 {
            return Err(bad("implausible map size in the header"));
        }
        if !(body as usize).is_multiple_of(ALIGN) {
            return Err(bad("its body is not aligned (damaged header)"));
        }
        Ok((h, body as usize, len))
    }

    /// Maps a whole cache (not a shard's part); the error names the file
    /// and what is wrong.
    pub fn open(path: &Path) -> Result<Self> {
        let (header, body, len) = Self::head_of(path)?;
        let bad = |r: String| Error::format(path, WHAT, r);
        if let Some(p) = &header.part {
            return Err(bad(format!(
                "shard {}/{}'s part of a cache, not a whole one: run `marsloc embed --merge -o` \
                 with the cache's name once every shard has written its part",
                p.shard, p.shards
            )));
        }
        let want = body as u64 + header.body_bytes(header.tiles().1);
        if len != want {
            return Err(bad(format!(
                "holds {len} bytes, its header says {want} (a truncated copy?)"
            )));
        }
        let file = std::fs::File::open(path).map_err(|e| Error::io(path, e))?;
        // SAFETY: the map is read-only, so this process never writes
        // through it. Undefined behaviour would need the file to be
        // truncated or rewritten in place while mapped; marsloc never does
        // that (every cache is written to a temporary file and renamed
        // over the old one, which leaves a mapped inode intact), and a
        // cache is a ground-segment product that nothing else edits.
        let map = unsafe { memmap2::Mmap::map(&file) }.map_err(|e| Error::io(path, e))?;
        // A fix reads a few scattered tiles: no read-ahead of their
        // neighbours, so resident memory stays what the fix touches.
        #[cfg(unix)]
        let _ = map.advise(memmap2::Advice::Random);
        Ok(Self { header, map, body })
    }
}

/// Converts little-endian half floats to f32 (F16C-vectorised where the
/// CPU has it).
fn f16_to_f32(src: &[u8], dst: &mut [f32]) {
    #[cfg(target_endian = "little")]
    if let Ok(bits) = bytemuck::try_cast_slice::<u8, u16>(src) {
        use half::slice::{HalfBitsSliceExt, HalfFloatSliceExt};
        bits.reinterpret_cast::<half::f16>()
            .convert_to_f32_slice(dst);
        return;
    }
    for (o, b) in dst.iter_mut().zip(src.chunks_exact(2)) {
        *o = half::f16::from_le_bytes([b[0], b[1]]).to_f32();
    }
}

/// One row of tiles of the cache of `dem`, encoded.
fn encode_tile_row(model: &DenseModel, dem: &Raster, h: &DescriptorHeader, ty: usize) -> Vec<u8> {
    let cfg = &model.file.dense;
    let (w, t, d) = (h.width, h.tile, h.descriptor);
    let (r0, r1) = (ty * t, ((ty + 1) * t).min(h.height));
    // A halo deep enough for the input's neighbourhood and the branch's
    // receptive field, so these rows are exactly those of one pass.
    let halo = cfg.margin();
    let (s0, s1) = (r0.saturating_sub(halo), (r1 + halo).min(h.height));
    let rows = s1 - s0;
    let input = dense_input(
        &dem.data()[s0 * w..s1 * w],
        w,
        rows,
        dem.resolution_m(),
        cfg.slope_scale,
    );
    let desc = model.global().descriptors(&input, w, rows);
    let tb = h.tile_bytes();
    let tiles_x = h.tiles().0;
    let mut out = vec![0u8; tiles_x * tb];
    // The value of channel k at row r (of the map), column c, or 0 past it.
    let at = |k: usize, r: usize, c: usize| -> f32 {
        if r < r1 && c < w {
            desc[k * w * rows + (r - s0) * w + c]
        } else {
            0.0
        }
    };
    for (tx, tile) in out.chunks_mut(tb).enumerate() {
        let cells =
            |k: usize| (0..t).flat_map(move |y| (0..t).map(move |x| (k, r0 + y, tx * t + x)));
        for k in 0..d {
            match h.precision {
                Precision::F16 => {
                    for (i, (k, r, c)) in cells(k).enumerate() {
                        let v = half::f16::from_f32(at(k, r, c)).to_le_bytes();
                        tile[2 * (k * t * t + i)..][..2].copy_from_slice(&v);
                    }
                }
                Precision::I8 => {
                    let max = cells(k)
                        .map(|(k, r, c)| at(k, r, c).abs())
                        .fold(0.0f32, f32::max);
                    let scale = max / 127.0;
                    tile[4 * k..4 * k + 4].copy_from_slice(&scale.to_le_bytes());
                    for (i, (k, r, c)) in cells(k).enumerate() {
                        let q = if scale > 0.0 {
                            (at(k, r, c) / scale).round().clamp(-127.0, 127.0) as i8
                        } else {
                            0
                        };
                        tile[4 * d + k * t * t + i] = q as u8;
                    }
                }
            }
        }
    }
    out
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
        // Three tiles wide and ten tall, so tile seams are crossed both ways.
        let global = dem(130, 610, 0.0);
        let local = window_at_world(&global, 150.0, 300.0, 24, 24).unwrap();
        let dir = tempfile::tempdir().unwrap();
        let plain = DenseMatcher::new(model.clone());
        for precision in [Precision::F16, Precision::I8] {
            let path = dir.path().join(format!("g-{precision:?}.desc"));
            let cache = DescriptorMap::create(&model, &global, "g", precision, &path).unwrap();
            let cached = DenseMatcher::new(model.clone())
                .with_cache(cache, &global, &path)
                .unwrap();
            // The FFT's own rounding differs between the two inputs too.
            let tolerance = precision.score_tolerance(16) + 1e-4;
            // In the middle, across tile seams, and with the window past the map's edge.
            for prior in [
                (152.3, 301.6),
                (164.0, 436.0),
                (160.0, -11.0),
                (108.0, 490.0),
            ] {
                let a = plain.score_map(&local, &global, prior, 31.0).unwrap();
                let b = cached.score_map(&local, &global, prior, 31.0).unwrap();
                assert_eq!((a.size, a.prior), (b.size, b.prior));
                let worst = a
                    .scores
                    .iter()
                    .zip(&b.scores)
                    .map(|(x, y)| (x - y).abs())
                    .fold(0.0f32, f32::max);
                assert!(
                    worst <= tolerance,
                    "{precision:?} {prior:?}: off by {worst}, more than {tolerance}"
                );
                assert_eq!(
                    (a.best().0, a.best().1),
                    (b.best().0, b.best().1),
                    "{precision:?} {prior:?}"
                );
            }
        }
    }

    #[test]
    fn shards_merge_into_the_file_one_unsharded_build_writes() {
        let model = random_model(false);
        let global = dem(70, 300, 0.0);
        let dir = tempfile::tempdir().unwrap();
        let whole = dir.path().join("whole.desc");
        DescriptorMap::create(&model, &global, "g", Precision::I8, &whole).unwrap();
        let path = dir.path().join("g.desc");
        let build = |index: usize, count: usize| {
            let shard = Shard::new(index, count).unwrap();
            let plan =
                DescriptorMap::plan(&model, &global, "g", Precision::I8, shard, &path).unwrap();
            DescriptorMap::build(&model, &global, &plan, |_, _| {}).unwrap();
            assert_eq!(std::fs::metadata(&plan.path).unwrap().len(), plan.bytes);
            plan.path
        };
        // Five rows of tiles over three shards: 2, 2 and 1.
        let parts: Vec<PathBuf> = (0..3).map(|i| build(i, 3)).collect();
        // A part is not a cache.
        let e = DescriptorMap::open(&parts[1]).unwrap_err().to_string();
        assert!(e.contains("shard 1/3's part"), "{e}");
        // With one part missing the merge is refused and writes nothing.
        let held = dir.path().join("held");
        std::fs::rename(&parts[2], &held).unwrap();
        let e = DescriptorMap::merge(&path).unwrap_err().to_string();
        assert!(e.contains("have not written"), "{e}");
        assert!(!path.exists());
        std::fs::rename(&held, &parts[2]).unwrap();
        let (header, used) = DescriptorMap::merge(&path).unwrap();
        assert_eq!((header.part, used.len()), (None, 3));
        assert_eq!(
            std::fs::read(&path).unwrap(),
            std::fs::read(&whole).unwrap()
        );
        // A part of another build (another shard count) beside them is refused.
        build(0, 2);
        let e = DescriptorMap::merge(&path).unwrap_err().to_string();
        assert!(e.contains("from another build"), "{e}");
        // More shards than rows of tiles leave one with nothing to do.
        let e = DescriptorMap::plan(
            &model,
            &global,
            "g",
            Precision::F16,
            Shard::new(5, 6).unwrap(),
            &path,
        )
        .unwrap_err();
        assert!(e.to_string().contains("use at most 5 shards"), "{e}");
    }

    #[test]
    fn a_cache_for_another_map_or_model_or_a_damaged_file_is_refused() {
        let model = random_model(false);
        let global = dem(40, 30, 0.0);
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("g.desc");
        let map = DescriptorMap::create(&model, &global, "g", Precision::F16, &path).unwrap();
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
        drop(map);
        assert!(DescriptorMap::sniff(&path));
        let bytes = std::fs::read(&path).unwrap();
        std::fs::write(&path, &bytes[..bytes.len() - 2]).unwrap();
        let e = DescriptorMap::open(&path).unwrap_err().to_string();
        assert!(e.contains("g.desc") && e.contains("its header says"), "{e}");
        // An untiled cache of the first format.
        std::fs::write(&path, b"MLDESC1\n\x02\0\0\0{}").unwrap();
        let e = DescriptorMap::open(&path).unwrap_err().to_string();
        assert!(e.contains("earlier marsloc"), "{e}");
        std::fs::write(&path, b"MLEMB1\n").unwrap();
        assert!(!DescriptorMap::sniff(&path));
        assert!(DescriptorMap::open(&path).is_err());
    }
}
