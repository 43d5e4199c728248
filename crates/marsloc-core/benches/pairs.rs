//! Training-pair throughput: 80 x 80 local/global pairs with noise, warp and
//! occlusion from `gale_hirise_1m.tif`, on 1 and 2 threads; and occlusion
//! alone, the sweep against per-ray marching. Prints a Markdown table.
//! `bench/pairs.sh` runs it beside the Python reimplementation of the
//! thesis's generator on the same DEM.

use marsloc_core::io::{ReadOptions, read_dem};
use marsloc_core::sim::occlusion::{OcclusionPlan, visible_brute_force};
use marsloc_core::sim::pairs::{PairGenerator, SimConfig};
use marsloc_core::window::sub_pixel_window;
use std::hint::black_box;
use std::path::PathBuf;
use std::time::Instant;

fn data(name: &str) -> PathBuf {
    std::env::var_os("MARSLOC_SHARED_DATA")
        .map(PathBuf::from)
        .unwrap_or_else(|| PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../../shared/data"))
        .join(name)
}

fn main() {
    // `cargo bench` passes --bench; a bare number sets the pair count.
    let count: usize = std::env::args()
        .filter_map(|a| a.parse().ok())
        .next()
        .unwrap_or(20_000);
    let dem = read_dem(data("gale_hirise_1m.tif"), &ReadOptions::default())
        .unwrap()
        .raster;
    let generator = PairGenerator::new(&dem, SimConfig::default()).unwrap();
    println!("| measurement (gale_hirise_1m.tif, 80 x 80, noise + warp + occlusion) | value |");
    println!("|---|---|");
    for threads in [1usize, 2] {
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(threads)
            .build()
            .unwrap();
        pool.install(|| {
            black_box(generator.batch(1, 0, 256).unwrap()); // warm up
            let start = Instant::now();
            let mut made = 0;
            while made < count {
                let n = 512.min(count - made);
                black_box(generator.batch(7, made as u64, n).unwrap());
                made += n;
            }
            let secs = start.elapsed().as_secs_f64();
            println!(
                "| marsloc pairs/s, {threads} thread{} | {:.0} |",
                if threads == 1 { "" } else { "s" },
                count as f64 / secs
            );
        });
    }
    // Occlusion alone, on real patches.
    let patches: Vec<_> = (0..64)
        .map(|k| {
            sub_pixel_window(
                &dem,
                45.0 + (k % 8) as f64 * 32.0,
                45.0 + (k / 8) as f64 * 31.0,
                80,
                80,
            )
            .unwrap()
        })
        .collect();
    let plan = OcclusionPlan::centered(80, 80).unwrap();
    let mut horizon = Vec::new();
    let reps = 50;
    let start = Instant::now();
    for _ in 0..reps {
        for p in &patches {
            let mut z = p.data().to_vec();
            let zs = plan.sensor_elevation(&z, 2.0).unwrap();
            plan.apply(&mut z, 1.0, zs, None, &mut horizon);
            black_box(&z);
        }
    }
    let sweep_us = start.elapsed().as_secs_f64() * 1e6 / (reps * patches.len()) as f64;
    let start = Instant::now();
    for p in patches.iter().take(8) {
        let zs = plan.sensor_elevation(p.data(), 2.0).unwrap();
        black_box(visible_brute_force(p, (39.5, 39.5), zs, 0.5));
    }
    let brute_us = start.elapsed().as_secs_f64() * 1e6 / 8.0;
    println!("| occlusion sweep per patch, 1 thread | {sweep_us:.1} us |");
    println!(
        "| occlusion per-ray marching (0.5-cell steps) per patch, 1 thread | {brute_us:.0} us |"
    );
}
