//! Terrain I/O and raster operations on one core.
//!
//! Reads the real 979 x 1400 deflate GeoTIFF and the 73k-point PLY from
//! `../shared/data`, and resamples and differentiates a 4096 x 4096 raster.
//! The large raster is generated (a sum of incommensurate sine waves, so every
//! cell differs) because the shared files are small. Rayon runs on a single
//! thread so the numbers are per core.

use criterion::{BenchmarkId, Criterion, criterion_group, criterion_main};
use marsloc_core::gradient::{slope, sobel, sobel_magnitude};
use marsloc_core::io::{ReadOptions, read_dem};
use marsloc_core::resample::resample_area;
use marsloc_core::{GeoTransform, Raster};
use std::hint::black_box;
use std::path::PathBuf;

fn data(name: &str) -> PathBuf {
    std::env::var_os("MARSLOC_SHARED_DATA")
        .map(PathBuf::from)
        .unwrap_or_else(|| PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../../shared/data"))
        .join(name)
}

fn big_raster(n: usize) -> Raster {
    let t = GeoTransform::new(0.0, n as f64, 1.0, 1.0).unwrap();
    Raster::from_fn(n, n, t, |c, r| {
        let (x, y) = (c as f32, r as f32);
        (x * 0.013).sin() * 20.0 + (y * 0.021).cos() * 15.0 + ((x + y) * 0.37).sin() * 0.5
    })
    .unwrap()
}

fn single_thread() {
    // Ignore the error when another benchmark already built the pool.
    let _ = rayon::ThreadPoolBuilder::new()
        .num_threads(1)
        .build_global();
}

fn readers(c: &mut Criterion) {
    single_thread();
    let mut g = c.benchmark_group("read");
    g.sample_size(20);
    let tif = data("mtsthelens_10m.tif");
    g.bench_function("geotiff_979x1400_deflate", |b| {
        b.iter(|| black_box(read_dem(&tif, &ReadOptions::default()).unwrap()))
    });
    let ply = data("quebec_lidar_points.ply");
    g.bench_function("ply_73k_points_rasterize_1m", |b| {
        b.iter(|| black_box(read_dem(&ply, &ReadOptions::default()).unwrap()))
    });
    g.finish();
}

fn raster_ops(c: &mut Criterion) {
    single_thread();
    let r = big_raster(4096);
    eprintln!("raster ops on a generated 4096 x 4096 raster (the shared files are smaller)");
    let mut g = c.benchmark_group("raster_4096");
    g.sample_size(10);
    for res in [2.0, 1.5, 0.5] {
        g.bench_with_input(
            BenchmarkId::new("resample_area_to_m", res),
            &res,
            |b, &res| b.iter(|| black_box(resample_area(&r, res).unwrap())),
        );
    }
    g.bench_function("sobel", |b| b.iter(|| black_box(sobel(&r).unwrap())));
    g.bench_function("sobel_magnitude", |b| {
        b.iter(|| black_box(sobel_magnitude(&r).unwrap()))
    });
    g.bench_function("slope", |b| b.iter(|| black_box(slope(&r).unwrap())));
    g.finish();
}

criterion_group!(benches, readers, raster_ops);
criterion_main!(benches);
