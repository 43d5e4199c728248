//! PLY point clouds (ascii, binary little and big endian, any property
//! layout) on the `ply-rs-bw` crate, and their rasterization to an elevation
//! grid.
//!
//! Only the `vertex` element is read (reading stops after it). Every scalar
//! vertex property is kept as an f64 column, so any property can filter the
//! points (`classification = 2` for ground). Rasterization follows the
//! thesis's `numpy.histogram2d` method: a cell is the mean z of the points that
//! fall in it, on the grid `x0 = floor(min_x / res) * res`,
//! `y0 = ceil(max_y / res) * res`, `col = floor((x - x0) / res)`,
//! `row = floor((y0 - y) / res)`; cells without points are NaN.

use crate::error::{ParseError, parse_bail};
use crate::raster::{GeoTransform, Raster};
use ply_rs_bw::parser::{Parser, Reader};
use ply_rs_bw::ply::{ElementDef, Encoding, Property, PropertyType, ScalarType};

/// Borrowed x, y and z columns.
type Xyz<'a> = (&'a [f64], &'a [f64], &'a [f64]);

/// The vertices of a PLY file as columns of f64.
#[derive(Debug, Clone)]
pub struct PointCloud {
    names: Vec<String>,
    columns: Vec<Vec<f64>>,
    len: usize,
    /// The header's `comment` and `obj_info` lines.
    comments: Vec<String>,
}

impl PointCloud {
    /// Number of points.
    pub fn len(&self) -> usize {
        self.len
    }

    /// Whether the cloud holds no point.
    pub fn is_empty(&self) -> bool {
        self.len == 0
    }

    /// Names of the scalar vertex properties, in file order.
    pub fn property_names(&self) -> &[String] {
        &self.names
    }

    /// One property's values, one per point.
    pub fn column(&self, name: &str) -> Option<&[f64]> {
        self.names
            .iter()
            .position(|n| n == name)
            .map(|i| self.columns[i].as_slice())
    }

    /// The CRS the header names, as the first `EPSG:CODE` of its
    /// `comment` or `obj_info` lines (PLY has no CRS field; this is how
    /// converters such as the Quebec file's record one), or `None`.
    pub fn crs(&self) -> Option<crate::raster::Crs> {
        self.comments.iter().find_map(|c| {
            let at = c.find("EPSG:")? + 5;
            let digits: String = c[at..].chars().take_while(char::is_ascii_digit).collect();
            digits.parse().ok().map(super::geotiff::epsg_crs)
        })
    }

    fn xyz(&self) -> Result<Xyz<'_>, ParseError> {
        match (self.column("x"), self.column("y"), self.column("z")) {
            (Some(x), Some(y), Some(z)) => Ok((x, y, z)),
            _ => parse_bail!(
                "vertex element lacks x, y and z (has: {})",
                self.names.join(", ")
            ),
        }
    }
}

/// Keeps the points whose property `name` equals `value`.
#[derive(Debug, Clone, PartialEq)]
pub struct PointFilter {
    /// The vertex property compared (for example `classification`).
    pub property: String,
    /// The value a point must have to be kept.
    pub value: f64,
}

impl PointFilter {
    /// The ground filter of ASPRS LAS classes: `classification = 2`.
    pub fn ground() -> Self {
        Self {
            property: "classification".into(),
            value: 2.0,
        }
    }

    /// Parses `PROP=VALUE`.
    pub fn parse(s: &str) -> Result<Self, String> {
        let (p, v) = s
            .split_once('=')
            .ok_or_else(|| format!("filter {s:?} is not PROP=VALUE"))?;
        let value = v
            .trim()
            .parse::<f64>()
            .map_err(|_| format!("filter value {v:?} is not a number"))?;
        Ok(Self {
            property: p.trim().to_string(),
            value,
        })
    }
}

fn scalar(p: &Property) -> Option<f64> {
    Some(match *p {
        Property::Char(v) => v.into(),
        Property::UChar(v) => v.into(),
        Property::Short(v) => v.into(),
        Property::UShort(v) => v.into(),
        Property::Int(v) => v.into(),
        Property::UInt(v) => v.into(),
        Property::Float(v) => v.into(),
        Property::Double(v) => v,
        _ => return None,
    })
}

fn scalar_size(t: &ScalarType) -> u64 {
    match t {
        ScalarType::Char | ScalarType::UChar => 1,
        ScalarType::Short | ScalarType::UShort => 2,
        ScalarType::Int | ScalarType::UInt | ScalarType::Float => 4,
        ScalarType::Double => 8,
    }
}

/// The fewest bytes one element can take in the payload (at least one, so a
/// huge count of property-less elements cannot make the reader spin).
fn min_element_bytes(def: &ElementDef, encoding: &Encoding) -> u64 {
    let bytes: u64 = def
        .properties
        .values()
        .map(|p| match (&p.data_type, encoding) {
            (_, Encoding::Ascii) => 2,
            (PropertyType::Scalar(t), _) => scalar_size(t),
            (PropertyType::List(count, _), _) => scalar_size(count),
        })
        .sum();
    bytes.max(1)
}

/// One element's scalar properties in header order (lists become NaN). The
/// parser sets properties in header order, so pushing keeps the columns
/// aligned without a per-element map.
struct Row(Vec<f64>);

impl ply_rs_bw::ply::PropertyAccess for Row {
    fn new() -> Self {
        Row(Vec::with_capacity(8))
    }

    fn set_property(
        &mut self,
        _name: &str,
        property: Property,
    ) -> ply_rs_bw::ply::PropertyAccessResult {
        self.0.push(scalar(&property).unwrap_or(f64::NAN));
        ply_rs_bw::ply::PropertyAccessResult::Set
    }
}

/// Reads the vertex element of a PLY file held in memory.
pub fn read_points(bytes: &[u8]) -> Result<PointCloud, ParseError> {
    let parser = Parser::<Row>::new();
    let mut reader = Reader::new(bytes);
    let header = parser
        .read_header(&mut reader)
        .map_err(|e| ParseError(format!("bad header: {e}")))?;
    // Refuse counts the file cannot hold before reading anything.
    let mut needed = 0u64;
    for (name, def) in &header.elements {
        needed = needed.saturating_add(
            (def.count as u64).saturating_mul(min_element_bytes(def, &header.encoding)),
        );
        if needed > bytes.len() as u64 {
            parse_bail!(
                "header declares {} {name} elements, more than the {} bytes of the file can hold",
                def.count,
                bytes.len()
            );
        }
        if name == "vertex" {
            break;
        }
    }
    for (name, def) in &header.elements {
        let elements = parser
            .read_payload_for_element(&mut reader, def, &header)
            .map_err(|e| ParseError(format!("bad {name} data: {e}")))?;
        if name != "vertex" {
            continue;
        }
        let all: Vec<(&String, bool)> = def
            .properties
            .iter()
            .map(|(n, p)| (n, matches!(p.data_type, PropertyType::Scalar(_))))
            .collect();
        let names: Vec<String> = all
            .iter()
            .filter(|(_, s)| *s)
            .map(|(n, _)| (*n).clone())
            .collect();
        let mut columns = vec![Vec::with_capacity(elements.len()); names.len()];
        for e in &elements {
            let mut k = 0;
            for (i, (_, is_scalar)) in all.iter().enumerate() {
                if *is_scalar {
                    columns[k].push(e.0.get(i).copied().unwrap_or(f64::NAN));
                    k += 1;
                }
            }
        }
        let cloud = PointCloud {
            names,
            columns,
            len: elements.len(),
            comments: header
                .comments
                .iter()
                .chain(&header.obj_infos)
                .cloned()
                .collect(),
        };
        cloud.xyz()?;
        return Ok(cloud);
    }
    parse_bail!("no vertex element")
}

/// A rasterized cloud: the elevation grid and, when the points carry
/// red/green/blue, the mean colour of each cell (RGB, row-major, black where
/// empty).
#[derive(Debug, Clone)]
pub struct Rasterized {
    /// Mean z per cell, NaN where no point fell.
    pub raster: Raster,
    /// Mean colour per cell, when the cloud has red, green and blue.
    pub color: Option<Vec<[u8; 3]>>,
    /// Number of points used (after filtering).
    pub points_used: usize,
}

/// Rasterizes `cloud` at `resolution_m`, keeping only points that pass
/// `filter`; `max_cells` bounds the grid.
pub fn rasterize(
    cloud: &PointCloud,
    resolution_m: f64,
    filter: Option<&PointFilter>,
    max_cells: usize,
) -> Result<Rasterized, ParseError> {
    if !(resolution_m.is_finite() && resolution_m > 0.0) {
        parse_bail!("resolution must be positive, got {resolution_m}");
    }
    let (xs, ys, zs) = cloud.xyz()?;
    let keep: Vec<usize> = match filter {
        Some(f) => {
            let col = cloud.column(&f.property).ok_or_else(|| {
                ParseError(format!(
                    "no vertex property {:?} to filter on (has: {})",
                    f.property,
                    cloud.names.join(", ")
                ))
            })?;
            (0..cloud.len).filter(|&i| col[i] == f.value).collect()
        }
        None => (0..cloud.len).collect(),
    };
    let keep: Vec<usize> = keep
        .into_iter()
        .filter(|&i| xs[i].is_finite() && ys[i].is_finite() && zs[i].is_finite())
        .collect();
    if keep.is_empty() {
        match filter {
            Some(f) => parse_bail!("no point has {} = {}", f.property, f.value),
            None => parse_bail!("the point cloud has no point with finite x, y, z"),
        }
    }
    let (mut min_x, mut max_x, mut max_y, mut min_y) = (f64::MAX, f64::MIN, f64::MIN, f64::MAX);
    for &i in &keep {
        min_x = min_x.min(xs[i]);
        max_x = max_x.max(xs[i]);
        min_y = min_y.min(ys[i]);
        max_y = max_y.max(ys[i]);
    }
    let x0 = (min_x / resolution_m).floor() * resolution_m;
    let y0 = (max_y / resolution_m).ceil() * resolution_m;
    // Rounding in x0 or y0 can put the grid corner a hair past the extreme
    // point for huge coordinates; at least one cell either way.
    let w = ((max_x - x0) / resolution_m).floor().max(0.0) + 1.0;
    let h = ((y0 - min_y) / resolution_m).floor().max(0.0) + 1.0;
    if w * h > max_cells as f64 || !(w * h).is_finite() {
        parse_bail!(
            "a {w} x {h} grid at {resolution_m} m exceeds the limit of {max_cells} cells; use a coarser resolution"
        );
    }
    // Sums (f64) and counts (u32) per cell while binning, then the raster (f32).
    if let Err(e) = crate::raster::check_working_memory(w * h * 16.0, || {
        format!("a {w} x {h} grid at {resolution_m} m")
    }) {
        parse_bail!("{e}; use a coarser --resolution");
    }
    let (w, h) = (w as usize, h as usize);
    let mut sum = vec![0.0f64; w * h];
    let mut count = vec![0u32; w * h];
    let rgb = match (
        cloud.column("red"),
        cloud.column("green"),
        cloud.column("blue"),
    ) {
        (Some(r), Some(g), Some(b)) => Some((r, g, b)),
        _ => None,
    };
    let mut csum = rgb.map(|_| vec![[0.0f64; 3]; w * h]);
    for &i in &keep {
        let c = (((xs[i] - x0) / resolution_m).floor() as usize).min(w - 1);
        let r = (((y0 - ys[i]) / resolution_m).floor() as usize).min(h - 1);
        let k = r * w + c;
        sum[k] += zs[i];
        count[k] += 1;
        if let (Some((rr, gg, bb)), Some(cs)) = (rgb, csum.as_mut()) {
            cs[k][0] += rr[i];
            cs[k][1] += gg[i];
            cs[k][2] += bb[i];
        }
    }
    let data = sum
        .iter()
        .zip(&count)
        .map(|(&s, &n)| {
            if n == 0 {
                f32::NAN
            } else {
                (s / n as f64) as f32
            }
        })
        .collect();
    let color = csum.map(|cs| {
        cs.iter()
            .zip(&count)
            .map(|(c, &n)| {
                if n == 0 {
                    [0, 0, 0]
                } else {
                    c.map(|v| (v / n as f64).round().clamp(0.0, 255.0) as u8)
                }
            })
            .collect()
    });
    let transform = GeoTransform::new(x0, y0, resolution_m, resolution_m)
        .map_err(|e| ParseError(e.to_string()))?;
    let raster = Raster::new(w, h, data, transform).map_err(|e| ParseError(e.to_string()))?;
    Ok(Rasterized {
        raster,
        color,
        points_used: keep.len(),
    })
}

/// PLY magic.
pub(crate) fn sniff(bytes: &[u8], _ext: &str) -> bool {
    bytes.starts_with(b"ply")
}

/// Reads a PLY point cloud, rasterized as `opts` says.
pub(crate) fn read(
    path: &std::path::Path,
    bytes: &[u8],
    opts: &super::ReadOptions,
) -> crate::error::Result<super::Dem> {
    let cloud = read_points(bytes).map_err(|e| e.at(path, "PLY"))?;
    let r = rasterize(
        &cloud,
        opts.point_resolution_m,
        opts.point_filter.as_ref(),
        opts.max_cells,
    )
    .map_err(|e| e.at(path, "PLY"))?;
    Ok(super::Dem {
        raster: r.raster.with_crs(cloud.crs()),
        format: super::DemFormat::Ply,
        georeferenced: true,
        nodata: None,
        sample_type: format!("{} points", r.points_used),
        color: r.color,
        points_used: Some(r.points_used),
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    const ASCII: &str = "ply\nformat ascii 1.0\nelement vertex 4\nproperty float x\nproperty float y\n\
        property float z\nproperty uchar classification\nelement face 1\nproperty list uchar int vertex_indices\n\
        end_header\n0.5 0.5 1 2\n0.7 0.2 3 2\n2.5 1.5 10 1\n-0.5 1.9 5 2\n3 0 1 2\n";

    #[test]
    fn ascii_cloud_rasterizes_to_cell_means() {
        let cloud = read_points(ASCII.as_bytes()).unwrap();
        assert_eq!(cloud.len(), 4);
        assert_eq!(cloud.property_names(), ["x", "y", "z", "classification"]);
        let r = rasterize(&cloud, 1.0, None, 1 << 20).unwrap();
        // x0 = -1, y0 = 2: 4 x 2 cells.
        let t = r.raster.transform();
        assert_eq!((t.origin_x(), t.origin_y()), (-1.0, 2.0));
        assert_eq!((r.raster.width(), r.raster.height()), (4, 2));
        assert_eq!(r.raster.get(1, 1), 2.0); // mean of 1 and 3
        assert_eq!(r.raster.get(3, 0), 10.0);
        assert_eq!(r.raster.get(0, 0), 5.0);
        assert!(r.raster.get(2, 0).is_nan());
        let g = rasterize(&cloud, 1.0, Some(&PointFilter::ground()), 1 << 20).unwrap();
        assert_eq!(g.points_used, 3);
        assert_eq!(g.raster.stats().valid, 2);
        assert!(r.color.is_none());
    }

    #[test]
    fn a_crs_named_in_the_header_is_kept_through_a_geotiff() {
        let named = ASCII.replace(
            "format ascii 1.0\n",
            "format ascii 1.0\ncomment lidar (NAD83(CSRS) / MTM zone 7, EPSG:2949), intensity\n",
        );
        let cloud = read_points(named.as_bytes()).unwrap();
        assert_eq!(cloud.crs().unwrap().text, "EPSG:2949");
        assert!(read_points(ASCII.as_bytes()).unwrap().crs().is_none());
        let dir = tempfile::tempdir().unwrap();
        let (ply, tif) = (dir.path().join("c.ply"), dir.path().join("c.tif"));
        std::fs::write(&ply, &named).unwrap();
        let dem = crate::io::read_dem(&ply, &crate::io::ReadOptions::default()).unwrap();
        assert_eq!(dem.raster.crs().unwrap().text, "EPSG:2949");
        crate::io::write_raster(&dem.raster, &tif).unwrap();
        let back = crate::io::read_dem(&tif, &crate::io::ReadOptions::default()).unwrap();
        assert_eq!(back.raster.crs().unwrap().text, "EPSG:2949");
        // A geographic code is written as one.
        let geo = super::super::geotiff::epsg_crs(4326);
        assert_eq!(geo.geokeys.unwrap().directory[4..8], [1024, 0, 1, 2]);
    }

    #[test]
    fn binary_big_endian_with_colour() {
        let mut bytes = b"ply\nformat binary_big_endian 1.0\nelement vertex 2\nproperty double x\n\
            property double y\nproperty double z\nproperty uchar red\nproperty uchar green\nproperty uchar blue\nend_header\n"
            .to_vec();
        for (x, y, z, c) in [(10.2f64, 20.7f64, 5.0f64, 100u8), (10.8, 20.1, 7.0, 200)] {
            bytes.extend_from_slice(&x.to_be_bytes());
            bytes.extend_from_slice(&y.to_be_bytes());
            bytes.extend_from_slice(&z.to_be_bytes());
            bytes.extend_from_slice(&[c, c, c]);
        }
        let cloud = read_points(&bytes).unwrap();
        let r = rasterize(&cloud, 1.0, None, 100).unwrap();
        assert_eq!(r.raster.data(), &[6.0]);
        assert_eq!(r.color.unwrap(), vec![[150, 150, 150]]);
    }

    #[test]
    fn huge_coordinates_still_give_one_cell() {
        // Found by fuzz/run.sh ply: rounding put the corner past the only point.
        let text = "ply\nformat ascii 1.0\nelement vertex 1\nproperty double x\nproperty double y\nproperty double z\nend_header\n1e17 -3e16 5\n";
        let cloud = read_points(text.as_bytes()).unwrap();
        for res in [0.37, 1.0, 3.3] {
            let r = rasterize(&cloud, res, None, 100).unwrap();
            assert_eq!(r.raster.stats().valid, 1);
        }
    }

    #[test]
    fn missing_xyz_filter_property_and_huge_grids_are_errors() {
        let no_z = "ply\nformat ascii 1.0\nelement vertex 1\nproperty float x\nproperty float y\nend_header\n1 2\n";
        assert!(
            read_points(no_z.as_bytes())
                .unwrap_err()
                .0
                .contains("lacks x, y and z")
        );
        let cloud = read_points(ASCII.as_bytes()).unwrap();
        let f = PointFilter::parse("intensity=3").unwrap();
        assert!(rasterize(&cloud, 1.0, Some(&f), 100).is_err());
        assert!(rasterize(&cloud, 1e-6, None, 1000).is_err());
        assert!(PointFilter::parse("classification").is_err());
        assert!(
            read_points(&b"ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\n"[..])
                .is_err()
        );
        // Found by fuzz/run.sh ply: a huge count of property-less elements made the reader spin.
        let spin = b"ply\nformat binary_little_endian 1.0\nelement junk 3333333333333\nelement vertex 1\nproperty float x\nend_header\n";
        assert!(read_points(spin).unwrap_err().0.contains("more than"));
    }
}
