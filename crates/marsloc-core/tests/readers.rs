//! The readers on small files made with GDAL (`gdal_translate` crops of the
//! shared DEMs in other sample types, compressions, predictors and layouts)
//! and by hand (PDS3, PLY), against the values GDAL reports for the same
//! files. These files are also the fuzzers' seeds.

use marsloc_core::io::{ReadOptions, read_dem};
use std::path::PathBuf;

fn testdata(name: &str) -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("tests/data")
        .join(name)
}

/// (file, width, height, origin x, origin y, pixel, valid cells, mean) from GDAL.
type GdalRow = (&'static str, usize, usize, f64, f64, f64, usize, f64);

const GDAL: &[GdalRow] = &[
    (
        "f32_deflate_pred3_tiled.tif",
        32,
        32,
        8142506.0,
        -276555.0,
        1.0,
        1024,
        -4466.74969625473,
    ),
    (
        "f64_nodata.tif",
        10,
        10,
        -23.5,
        21.5,
        0.094,
        100,
        0.1322387151606381,
    ),
    (
        "int16_lzw_pred2.tif",
        24,
        20,
        558815.0,
        5120985.0,
        10.0,
        480,
        991.4833333333333,
    ),
    (
        "int32_point.tif",
        10,
        8,
        557865.0,
        5121935.0,
        10.0,
        30,
        901.0666666666667,
    ),
    (
        "uint16_strips.tif",
        16,
        12,
        557815.0,
        5121985.0,
        10.0,
        32,
        898.9375,
    ),
    ("msb_int16.IMG", 8, 6, 199.5, -99.5, 1.0, 47, 101.0),
];

#[test]
fn readers_agree_with_gdal() {
    for &(name, w, h, ox, oy, px, valid, mean) in GDAL {
        let d = read_dem(testdata(name), &ReadOptions::default()).unwrap();
        let r = &d.raster;
        let t = r.transform();
        assert_eq!((r.width(), r.height()), (w, h), "{name}");
        assert!(
            (t.origin_x() - ox).abs() < 1e-9 && (t.origin_y() - oy).abs() < 1e-9,
            "{name}: {t:?}"
        );
        assert!((t.pixel_width() - px).abs() < 1e-12, "{name}");
        let s = r.stats();
        assert_eq!(s.valid, valid, "{name}");
        assert!(
            (s.mean - mean).abs() < 1e-4,
            "{name}: mean {} vs GDAL {mean}",
            s.mean
        );
    }
}

#[test]
fn tiled_predictor_file_equals_the_source_window() {
    // f32_deflate_pred3_tiled.tif is gale_hirise_1m.tif[100..132, 100..132].
    let tile = read_dem(
        testdata("f32_deflate_pred3_tiled.tif"),
        &ReadOptions::default(),
    )
    .unwrap();
    let src =
        PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../../shared/data/gale_hirise_1m.tif");
    let full = read_dem(src, &ReadOptions::default()).unwrap();
    for r in 0..32 {
        for c in 0..32 {
            assert_eq!(tile.raster.get(c, r), full.raster.get(100 + c, 100 + r));
        }
    }
}

#[test]
fn hirise_layout_drops_missing_constant_and_values_below_valid_minimum() {
    // GDAL counts 47 valid cells: it honours MISSING_CONSTANT but not VALID_MINIMUM.
    let d = read_dem(testdata("hirise_like_lsb.IMG"), &ReadOptions::default()).unwrap();
    let s = d.raster.stats();
    assert_eq!(s.valid, 46);
    assert_eq!(s.min, -2.0);
    assert!(d.raster.get(0, 0).is_nan() && d.raster.get(1, 0).is_nan());
}

#[test]
fn ply_encodings_agree() {
    let le = read_dem(testdata("points_le.ply"), &ReadOptions::default()).unwrap();
    let be = read_dem(testdata("points_be.ply"), &ReadOptions::default()).unwrap();
    assert_eq!(le.raster.transform(), be.raster.transform());
    let same = le
        .raster
        .data()
        .iter()
        .zip(be.raster.data())
        .all(|(a, b)| a == b || (a.is_nan() && b.is_nan()));
    assert!(same);
    assert_eq!(le.raster.stats().valid, 4);
    let ascii = read_dem(testdata("points_ascii.ply"), &ReadOptions::default()).unwrap();
    let colour = ascii.color.unwrap();
    // The point at (2.5, 2.5) is black; cell (3, 0) with x0 = -1, y0 = 3.
    assert_eq!(colour[3], [0, 0, 0]);
    assert_eq!(ascii.raster.get(3, 0), 10.0);
}

#[test]
fn fuzz_regressions_round_trip() {
    // Found by fuzz/run.sh geotiff: GeoAscii text with non-ASCII bytes made writing fail.
    let bytes = std::fs::read(testdata("regression_nonascii_geokeys.tif")).unwrap();
    let (raster, _) = marsloc_core::io::geotiff::decode(&bytes, 1 << 20).unwrap();
    let again = marsloc_core::io::geotiff::encode(&raster).unwrap();
    let (back, _) = marsloc_core::io::geotiff::decode(&again, 1 << 20).unwrap();
    assert_eq!(
        (back.width(), back.height()),
        (raster.width(), raster.height())
    );
}

#[test]
fn fuzz_regression_ply_grid_rounding() {
    // Found by fuzz/run.sh ply: a zero-width grid from rounding at huge coordinates.
    let bytes = std::fs::read(testdata("regression_ply_rounding.ply")).unwrap();
    let cloud = marsloc_core::io::ply::read_points(&bytes[..]).unwrap();
    for res in [1.0, 0.37] {
        let filter = marsloc_core::io::PointFilter::ground();
        let _ = marsloc_core::io::ply::rasterize(&cloud, res, Some(&filter), 1 << 20);
        let _ = marsloc_core::io::ply::rasterize(&cloud, res, None, 1 << 20);
    }
}

#[test]
fn fuzz_regression_ply_huge_element_count() {
    // Found by fuzz/run.sh ply (a timeout): 3.3e12 elements without properties.
    let bytes = std::fs::read(testdata("regression_ply_spin.ply")).unwrap();
    assert!(marsloc_core::io::ply::read_points(&bytes).is_err());
}
