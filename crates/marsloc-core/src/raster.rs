//! The elevation raster: f32 cells in row-major order, NaN for no data, placed
//! on the ground by a north-up geotransform.
//!
//! A [`Raster`] always holds `width * height > 0` cells and a geotransform with
//! positive, finite pixel sizes; both are checked once at construction so that
//! the algorithms below never re-check them. Row 0 is the north edge; world `y`
//! decreases as the row index grows.

use crate::error::{Error, Result};
use serde::Serialize;

/// North-up placement of a raster: the world coordinates of the upper-left
/// corner of pixel (0, 0) and the pixel size along each axis (both positive).
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct GeoTransform {
    origin_x: f64,
    origin_y: f64,
    pixel_width: f64,
    pixel_height: f64,
}

impl GeoTransform {
    /// A geotransform with the upper-left corner at (`origin_x`, `origin_y`)
    /// and square or rectangular pixels; sizes must be positive and finite.
    pub fn new(origin_x: f64, origin_y: f64, pixel_width: f64, pixel_height: f64) -> Result<Self> {
        if !(origin_x.is_finite() && origin_y.is_finite()) {
            return Err(Error::invalid(format!(
                "geotransform origin ({origin_x}, {origin_y}) is not finite"
            )));
        }
        let positive = |v: f64| v.is_finite() && v > 0.0;
        if !(positive(pixel_width) && positive(pixel_height)) {
            return Err(Error::invalid(format!(
                "pixel size {pixel_width} x {pixel_height} must be positive and finite"
            )));
        }
        Ok(Self {
            origin_x,
            origin_y,
            pixel_width,
            pixel_height,
        })
    }

    /// Square pixels of `resolution_m` metres with the corner at (0, 0): the
    /// placement of rasters that come without georeferencing.
    pub fn with_resolution(resolution_m: f64) -> Result<Self> {
        Self::new(0.0, 0.0, resolution_m, resolution_m)
    }

    /// World x of the upper-left corner.
    pub fn origin_x(&self) -> f64 {
        self.origin_x
    }

    /// World y of the upper-left corner.
    pub fn origin_y(&self) -> f64 {
        self.origin_y
    }

    /// Pixel size along x (world units per column).
    pub fn pixel_width(&self) -> f64 {
        self.pixel_width
    }

    /// Pixel size along y (world units per row, positive; y decreases with rows).
    pub fn pixel_height(&self) -> f64 {
        self.pixel_height
    }

    /// The ground size of one cell for square pixels (the mean of both sizes
    /// otherwise), in world units (metres for every DEM marsloc reads).
    pub fn resolution_m(&self) -> f64 {
        0.5 * (self.pixel_width + self.pixel_height)
    }

    /// World coordinates of a continuous pixel position, where (0, 0) is the
    /// upper-left corner of the first pixel and (0.5, 0.5) its centre.
    pub fn pixel_to_world(&self, col: f64, row: f64) -> (f64, f64) {
        (
            self.origin_x + col * self.pixel_width,
            self.origin_y - row * self.pixel_height,
        )
    }

    /// The continuous pixel position (corner convention, as [`Self::pixel_to_world`])
    /// of a world point.
    pub fn world_to_pixel(&self, x: f64, y: f64) -> (f64, f64) {
        (
            (x - self.origin_x) / self.pixel_width,
            (self.origin_y - y) / self.pixel_height,
        )
    }

    /// World coordinates of the centre of cell (`col`, `row`).
    pub fn cell_center(&self, col: usize, row: usize) -> (f64, f64) {
        self.pixel_to_world(col as f64 + 0.5, row as f64 + 0.5)
    }

    /// The geotransform of a sub-grid whose corner is at continuous pixel
    /// position (`col`, `row`) of this one and whose pixels are `scale_x` and
    /// `scale_y` times larger.
    pub fn sub_grid(&self, col: f64, row: f64, scale_x: f64, scale_y: f64) -> Result<Self> {
        let (x, y) = self.pixel_to_world(col, row);
        Self::new(
            x,
            y,
            self.pixel_width * scale_x,
            self.pixel_height * scale_y,
        )
    }
}

/// GeoTIFF georeferencing keys, kept verbatim so that a GeoTIFF read and
/// written again names the same coordinate reference system.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct GeoKeys {
    /// The GeoKeyDirectoryTag (34735) values.
    pub directory: Vec<u16>,
    /// The GeoDoubleParamsTag (34736) values.
    pub doubles: Vec<f64>,
    /// The GeoAsciiParamsTag (34737) text.
    pub ascii: String,
}

/// The coordinate reference system of a raster as its source file gave it.
///
/// marsloc does not reproject; it carries the CRS through so that outputs are
/// placed where their inputs were.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct Crs {
    /// Human-readable description: a WKT string for PDS3 labels, the GeoTIFF
    /// citation or EPSG code for GeoTIFFs.
    pub text: String,
    /// The GeoTIFF keys, when the source was a GeoTIFF.
    pub geokeys: Option<GeoKeys>,
}

/// Summary statistics over the valid (non-NaN) cells of a raster.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct Stats {
    /// Number of cells.
    pub cells: usize,
    /// Number of valid cells.
    pub valid: usize,
    /// `valid / cells`.
    pub valid_fraction: f64,
    /// Smallest valid value (NaN when no cell is valid).
    pub min: f64,
    /// Largest valid value (NaN when no cell is valid).
    pub max: f64,
    /// Mean of the valid values, accumulated in f64 (NaN when none is valid).
    pub mean: f64,
    /// Population standard deviation of the valid values.
    pub std: f64,
}

impl Stats {
    /// Statistics of a slice of cells, NaN meaning no data.
    pub fn of(cells: &[f32]) -> Self {
        let mut valid = 0usize;
        let mut min = f64::INFINITY;
        let mut max = f64::NEG_INFINITY;
        let mut sum = 0.0f64;
        for &v in cells {
            if v.is_nan() {
                continue;
            }
            let v = f64::from(v);
            valid += 1;
            min = min.min(v);
            max = max.max(v);
            sum += v;
        }
        if valid == 0 {
            return Self {
                cells: cells.len(),
                valid: 0,
                valid_fraction: 0.0,
                min: f64::NAN,
                max: f64::NAN,
                mean: f64::NAN,
                std: f64::NAN,
            };
        }
        let mean = sum / valid as f64;
        let var = cells
            .iter()
            .filter(|v| !v.is_nan())
            .map(|&v| (f64::from(v) - mean).powi(2))
            .sum::<f64>()
            / valid as f64;
        Self {
            cells: cells.len(),
            valid,
            valid_fraction: valid as f64 / cells.len() as f64,
            min,
            max,
            mean,
            std: var.sqrt(),
        }
    }
}

/// The most working memory one raster operation may plan to use (4 GiB):
/// rasterizing a point cloud, resampling, synthesizing terrain. Sizes are
/// estimated before any allocation, so an absurd `--resolution` is a clear
/// error instead of an abort or a machine swapping for an hour.
pub const MAX_WORKING_BYTES: f64 = 4.0 * (1u64 << 30) as f64;

/// Refuses an operation whose estimated working memory, `bytes`, is past
/// [`MAX_WORKING_BYTES`] (or not finite); `what` names it in the error.
pub fn check_working_memory(bytes: f64, what: impl FnOnce() -> String) -> Result<()> {
    if bytes.is_finite() && bytes <= MAX_WORKING_BYTES {
        return Ok(());
    }
    Err(Error::invalid(format!(
        "{} would need about {} of memory, over the limit of 4 GiB",
        what(),
        if bytes.is_finite() {
            format!("{:.1} GB", bytes / 1e9)
        } else {
            "unbounded".to_string()
        }
    )))
}

/// An elevation raster: `width x height` f32 cells, row-major from the north
/// edge, NaN where there is no data. Every constructor turns an infinite
/// value into NaN, so every operation can take "not NaN" for "a real
/// elevation" (an infinite cell had made `dem render` and `sim traverse`
/// run without end).
#[derive(Debug, Clone, PartialEq)]
pub struct Raster {
    width: usize,
    height: usize,
    data: Vec<f32>,
    transform: GeoTransform,
    crs: Option<Crs>,
}

impl Raster {
    /// Wraps `data` (row-major, `width * height` cells) as a raster;
    /// infinite cells become no data (NaN).
    pub fn new(
        width: usize,
        height: usize,
        mut data: Vec<f32>,
        transform: GeoTransform,
    ) -> Result<Self> {
        if width == 0 || height == 0 {
            return Err(Error::invalid(format!(
                "a raster needs at least one cell, got {width} x {height}"
            )));
        }
        let cells = width
            .checked_mul(height)
            .ok_or_else(|| Error::invalid(format!("raster {width} x {height} is too large")))?;
        if data.len() != cells {
            return Err(Error::invalid(format!(
                "raster {width} x {height} needs {cells} cells, got {}",
                data.len()
            )));
        }
        // A select rather than a filter, so that the pass vectorises.
        for v in data.iter_mut() {
            *v = if v.is_infinite() { f32::NAN } else { *v };
        }
        Ok(Self {
            width,
            height,
            data,
            transform,
            crs: None,
        })
    }

    /// A raster with every cell set to `value`.
    pub fn filled(
        width: usize,
        height: usize,
        value: f32,
        transform: GeoTransform,
    ) -> Result<Self> {
        let cells = width
            .checked_mul(height)
            .ok_or_else(|| Error::invalid(format!("raster {width} x {height} is too large")))?;
        Self::new(width, height, vec![value; cells], transform)
    }

    /// A raster whose cell (col, row) is `f(col, row)`.
    pub fn from_fn(
        width: usize,
        height: usize,
        transform: GeoTransform,
        mut f: impl FnMut(usize, usize) -> f32,
    ) -> Result<Self> {
        let mut data = Vec::with_capacity(width.saturating_mul(height));
        for row in 0..height {
            for col in 0..width {
                data.push(f(col, row));
            }
        }
        Self::new(width, height, data, transform)
    }

    /// Returns the same raster with a coordinate reference system attached.
    pub fn with_crs(mut self, crs: Option<Crs>) -> Self {
        self.crs = crs;
        self
    }

    /// A raster of the same placement and CRS holding other cells.
    pub fn with_data(&self, data: Vec<f32>) -> Result<Self> {
        Ok(Self::new(self.width, self.height, data, self.transform)?.with_crs(self.crs.clone()))
    }

    /// Number of columns.
    pub fn width(&self) -> usize {
        self.width
    }

    /// Number of rows.
    pub fn height(&self) -> usize {
        self.height
    }

    /// All cells, row-major from the north edge.
    pub fn data(&self) -> &[f32] {
        &self.data
    }

    /// All cells, mutable.
    pub fn data_mut(&mut self) -> &mut [f32] {
        &mut self.data
    }

    /// Gives up the raster and returns its cells.
    pub fn into_data(self) -> Vec<f32> {
        self.data
    }

    /// One row of cells.
    pub fn row(&self, row: usize) -> &[f32] {
        &self.data[row * self.width..(row + 1) * self.width]
    }

    /// The cell at (`col`, `row`); panics when outside, like slice indexing.
    pub fn get(&self, col: usize, row: usize) -> f32 {
        assert!(
            col < self.width && row < self.height,
            "cell ({col}, {row}) outside raster"
        );
        self.data[row * self.width + col]
    }

    /// The cell at (`col`, `row`), or `None` outside the raster.
    pub fn try_get(&self, col: isize, row: isize) -> Option<f32> {
        if col < 0 || row < 0 || col as usize >= self.width || row as usize >= self.height {
            return None;
        }
        Some(self.data[row as usize * self.width + col as usize])
    }

    /// Sets the cell at (`col`, `row`).
    pub fn set(&mut self, col: usize, row: usize, value: f32) {
        assert!(
            col < self.width && row < self.height,
            "cell ({col}, {row}) outside raster"
        );
        self.data[row * self.width + col] = value;
    }

    /// Where the raster lies on the ground.
    pub fn transform(&self) -> &GeoTransform {
        &self.transform
    }

    /// Its coordinate reference system, when the source file named one.
    pub fn crs(&self) -> Option<&Crs> {
        self.crs.as_ref()
    }

    /// Ground size of one cell, in metres.
    pub fn resolution_m(&self) -> f64 {
        self.transform.resolution_m()
    }

    /// Statistics over the valid cells.
    pub fn stats(&self) -> Stats {
        Stats::of(&self.data)
    }

    /// Fraction of cells that are NaN.
    pub fn nan_fraction(&self) -> f64 {
        self.data.iter().filter(|v| v.is_nan()).count() as f64 / self.data.len() as f64
    }

    /// Continuous pixel position (corner convention) of a world point.
    pub fn world_to_pixel(&self, x: f64, y: f64) -> (f64, f64) {
        self.transform.world_to_pixel(x, y)
    }

    /// World coordinates of a continuous pixel position (corner convention).
    pub fn pixel_to_world(&self, col: f64, row: f64) -> (f64, f64) {
        self.transform.pixel_to_world(col, row)
    }

    /// Whether a world point lies on the raster's footprint.
    pub fn contains_world(&self, x: f64, y: f64) -> bool {
        let (c, r) = self.world_to_pixel(x, y);
        c >= 0.0 && r >= 0.0 && c < self.width as f64 && r < self.height as f64
    }

    /// Ground extent as `(min_x, min_y, max_x, max_y)`.
    pub fn extent(&self) -> (f64, f64, f64, f64) {
        let (x0, y0) = self.pixel_to_world(0.0, 0.0);
        let (x1, y1) = self.pixel_to_world(self.width as f64, self.height as f64);
        (x0, y1, x1, y0)
    }

    /// Subtracts the mean of the valid cells from every cell (NaN stays NaN)
    /// and returns the mean removed.
    pub fn subtract_mean(&mut self) -> f64 {
        crate::engine::input::remove_mean(&mut self.data)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn world_and_pixel_round_trip() {
        let t = GeoTransform::new(100.0, 50.0, 2.0, 0.5).unwrap();
        let (x, y) = t.pixel_to_world(3.25, 7.5);
        assert_eq!((x, y), (106.5, 46.25));
        let (c, r) = t.world_to_pixel(x, y);
        assert!((c - 3.25).abs() < 1e-12 && (r - 7.5).abs() < 1e-12);
        assert_eq!(t.cell_center(0, 0), (101.0, 49.75));
    }

    #[test]
    fn invalid_geotransform_and_shape_are_refused() {
        assert!(GeoTransform::new(0.0, 0.0, 0.0, 1.0).is_err());
        assert!(GeoTransform::new(0.0, f64::NAN, 1.0, 1.0).is_err());
        let t = GeoTransform::with_resolution(1.0).unwrap();
        assert!(Raster::new(0, 3, vec![], t).is_err());
        assert!(Raster::new(2, 2, vec![0.0; 3], t).is_err());
    }

    #[test]
    fn infinite_cells_become_no_data() {
        let t = GeoTransform::with_resolution(1.0).unwrap();
        let r = Raster::new(2, 2, vec![1.0, f32::INFINITY, f32::NEG_INFINITY, 4.0], t).unwrap();
        assert!(r.data()[1].is_nan() && r.data()[2].is_nan());
        let s = r.stats();
        assert_eq!((s.valid, s.min, s.max), (2, 1.0, 4.0));
        let again = r.with_data(vec![f32::INFINITY; 4]).unwrap();
        assert_eq!(again.stats().valid, 0);
    }

    #[test]
    fn stats_skip_nan() {
        let s = Stats::of(&[1.0, f32::NAN, 3.0, 5.0]);
        assert_eq!(s.valid, 3);
        assert_eq!(s.valid_fraction, 0.75);
        assert_eq!((s.min, s.max, s.mean), (1.0, 5.0, 3.0));
        assert!((s.std - (8.0f64 / 3.0).sqrt()).abs() < 1e-12);
        let none = Stats::of(&[f32::NAN]);
        assert_eq!(none.valid, 0);
        assert!(none.mean.is_nan());
    }

    #[test]
    fn extent_and_contains() {
        let t = GeoTransform::new(10.0, 20.0, 1.0, 1.0).unwrap();
        let r = Raster::filled(4, 3, 0.0, t).unwrap();
        assert_eq!(r.extent(), (10.0, 17.0, 14.0, 20.0));
        assert!(r.contains_world(10.0, 20.0));
        assert!(!r.contains_world(14.0, 19.0));
    }
}
