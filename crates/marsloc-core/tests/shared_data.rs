//! The readers against the real files in `../shared/data`, with the numbers
//! GDAL and numpy give for the same files.

use marsloc_core::io::{DemFormat, PointFilter, ReadOptions, read_dem};
use std::path::PathBuf;

fn data(name: &str) -> PathBuf {
    let root = std::env::var_os("MARSLOC_SHARED_DATA")
        .map(PathBuf::from)
        .unwrap_or_else(|| PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../../shared/data"));
    root.join(name)
}

fn close(a: f64, b: f64, tol: f64) -> bool {
    (a - b).abs() <= tol
}

#[test]
fn hirise_img_matches_gdal_and_the_geotiff() {
    let img = read_dem(data("gale_hirise_1m.IMG"), &ReadOptions::default()).unwrap();
    assert_eq!(img.format, DemFormat::Pds3);
    let r = &img.raster;
    assert_eq!((r.width(), r.height()), (348, 337));
    let t = r.transform();
    assert_eq!((t.origin_x(), t.origin_y()), (8142405.5, -276454.5));
    assert_eq!((t.pixel_width(), t.pixel_height()), (1.0, 1.0));
    let s = r.stats();
    assert_eq!(s.cells - s.valid, 820);
    assert!(close(s.valid_fraction, 0.993008, 5e-7));
    assert!(close(s.min, -4472.670, 5e-4) && close(s.max, -4437.883, 5e-4));
    assert!(close(s.mean, -4455.757, 5e-4));

    let tif = read_dem(data("gale_hirise_1m.tif"), &ReadOptions::default()).unwrap();
    let t2 = tif.raster.transform();
    assert_eq!((t2.origin_x(), t2.origin_y()), (8142406.0, -276455.0));
    let s2 = tif.raster.stats();
    assert_eq!(s2.valid, s2.cells);
    assert!(close(s2.mean, -4455.868, 5e-4));
    for (a, b) in r.data().iter().zip(tif.raster.data()) {
        assert!(
            a.is_nan() || a == b,
            "IMG cell {a} differs from GeoTIFF cell {b}"
        );
    }
}

#[test]
fn geotiffs_with_deflate_and_nodata() {
    let sth = read_dem(data("mtsthelens_10m.tif"), &ReadOptions::default()).unwrap();
    assert_eq!((sth.raster.width(), sth.raster.height()), (979, 1400));
    let s = sth.raster.stats();
    assert!(close(s.valid_fraction, 0.977625, 5e-7));
    assert!(close(s.mean, 1292.470, 5e-4));
    assert_eq!(sth.raster.resolution_m(), 10.0);
    assert!(sth.raster.crs().unwrap().text.contains("EPSG:26710"));

    let yard = read_dem(data("marsyard2021_0094m.tif"), &ReadOptions::default()).unwrap();
    let s = yard.raster.stats();
    assert_eq!(s.valid, s.cells);
    assert!(close(s.mean, 1.187, 5e-4));
    assert_eq!(yard.nodata, Some(-9999.0));
}

#[test]
fn lidar_point_cloud_rasterizes_like_histogram2d() {
    let path = data("quebec_lidar_points.ply");
    let all = read_dem(&path, &ReadOptions::default()).unwrap();
    let r = &all.raster;
    assert_eq!((r.width(), r.height()), (286, 286));
    assert_eq!(
        (r.transform().origin_x(), r.transform().origin_y()),
        (273357.0, 5274643.0)
    );
    let s = r.stats();
    assert_eq!(s.valid, 44_497);
    assert!(close(s.mean, 808.586, 5e-4));
    assert_eq!(all.points_used, Some(73_403));
    assert!(all.color.is_some());

    let ground = ReadOptions {
        point_filter: Some(PointFilter::ground()),
        ..ReadOptions::default()
    };
    let g = read_dem(&path, &ground).unwrap().raster.stats();
    assert_eq!(g.valid, 7_753);
    assert!(close(g.mean, 805.378, 5e-4));

    let coarse = ReadOptions {
        point_resolution_m: 3.0,
        ..ReadOptions::default()
    };
    let c = read_dem(&path, &coarse).unwrap().raster;
    assert_eq!((c.width(), c.height()), (96, 96));
    assert_eq!(c.stats().valid, 8_105);
}

#[test]
fn occlusion_sweep_agrees_with_brute_force_on_real_patches() {
    use marsloc_core::sim::occlusion::{OcclusionPlan, visible_brute_force};
    use marsloc_core::window::sub_pixel_window;
    let mut total = 0usize;
    let mut agree = 0usize;
    for (name, centres) in [
        (
            "gale_hirise_1m.tif",
            vec![(60.0, 60.0), (170.0, 170.0), (280.0, 250.0), (100.0, 270.0)],
        ),
        (
            "mtsthelens_10m.tif",
            vec![(300.0, 500.0), (500.0, 700.0), (700.0, 900.0)],
        ),
        (
            "marsyard2021_0094m.tif",
            vec![(250.0, 250.0), (150.0, 350.0)],
        ),
    ] {
        let dem = read_dem(data(name), &ReadOptions::default())
            .unwrap()
            .raster;
        for (c, r) in centres {
            let patch = sub_pixel_window(&dem, c, r, 80, 80).unwrap();
            assert_eq!(patch.nan_fraction(), 0.0, "{name} ({c}, {r})");
            let plan = OcclusionPlan::centered(80, 80).unwrap();
            let zs = plan.sensor_elevation(patch.data(), 2.0).unwrap();
            let mut z = patch.data().to_vec();
            plan.apply(&mut z, patch.resolution_m(), zs, None, &mut Vec::new());
            let reference = visible_brute_force(&patch, (39.5, 39.5), zs, 0.05);
            let same = z
                .iter()
                .zip(&reference)
                .filter(|(v, seen)| v.is_finite() == **seen)
                .count();
            let frac = same as f64 / z.len() as f64;
            assert!(
                frac > 0.95,
                "{name} ({c}, {r}): sweep agrees with brute force on {frac:.4}"
            );
            total += z.len();
            agree += same;
        }
    }
    let overall = agree as f64 / total as f64;
    eprintln!(
        "occlusion sweep vs brute force on 9 real patches: {:.4} of cells agree",
        overall
    );
    assert!(overall > 0.97, "{overall}");
}
