//! GA SLAM's NCC over a full 100 x 100 candidate grid with an 80 x 80
//! gradient template on one thread: the FFT path against the direct sum,
//! and census on the same grid, for a fully observed map (summed by FFT)
//! and a quarter-observed one (summed directly); and the learned network's
//! correlation comparison over the same grid (the shipped model's 10 x 10
//! x 16 feature maps, each candidate's map made up, as a search reads it
//! from the embedding cache). Prints a Markdown table. The terrain is generated (seeded synthesis).
//! `bench/ncc.sh` runs it beside OpenCV's `matchTemplate` on the same arrays.

use marsloc_core::engine::correlate::Correlation;
use marsloc_core::gradient::sobel_magnitude;
use marsloc_core::matching::census::{census_scores, census_transform};
use marsloc_core::matching::ncc::{CcorrPlan, Grid, ccorr_normed, ccorr_normed_direct};
use marsloc_core::sim::terrain::{TerrainConfig, synthesize};
use marsloc_core::window::sub_pixel_window;
use std::hint::black_box;
use std::time::Instant;

fn main() {
    // One thread, as the comparison with OpenCV is on one thread.
    let _ = rayon::ThreadPoolBuilder::new()
        .num_threads(1)
        .build_global();
    let dem = synthesize(&TerrainConfig {
        width: 400,
        height: 400,
        seed: 1,
        ..Default::default()
    })
    .unwrap();
    // 179 x 179 region: 100 x 100 placements of an 80 x 80 template.
    let region = sobel_magnitude(&sub_pixel_window(&dem, 200.0, 200.0, 179, 179).unwrap()).unwrap();
    let local = sobel_magnitude(&sub_pixel_window(&dem, 205.0, 195.0, 80, 80).unwrap()).unwrap();
    let image = Grid {
        data: region.data(),
        width: 179,
        height: 179,
    };
    let templ = Grid {
        data: local.data(),
        width: 80,
        height: 80,
    };
    let time = |f: &dyn Fn() -> Vec<f32>, reps: usize| {
        black_box(f());
        let start = Instant::now();
        for _ in 0..reps {
            black_box(f());
        }
        start.elapsed().as_secs_f64() * 1e3 / reps as f64
    };
    let fft_ms = time(
        &|| {
            CcorrPlan::new(179, 179)
                .ccorr_normed(&image, &templ)
                .unwrap()
        },
        200,
    );
    let plan = CcorrPlan::new(179, 179);
    let planned_ms = time(&|| plan.ccorr_normed(&image, &templ).unwrap(), 500);
    let direct_ms = time(&|| ccorr_normed_direct(&image, &templ).unwrap(), 5);
    let ci = census_transform(&image);
    let ct = census_transform(&templ);
    let transform_ms = time(
        &|| {
            let mut codes = census_transform(&image);
            codes.extend(census_transform(&templ));
            codes.iter().map(|&c| c as f32).take(1).collect()
        },
        100,
    );
    let census_ms = time(&|| census_scores(&ci, 179, 179, &ct, 80, 80).unwrap(), 200);
    // A rover's partial map: only its top-left 40 x 40 cells observed.
    let sparse: Vec<u32> = (0..80 * 80)
        .map(|k| {
            if k / 80 < 40 && k % 80 < 40 {
                ct[k]
            } else {
                u32::MAX
            }
        })
        .collect();
    let sparse_ms = time(
        &|| census_scores(&ci, 179, 179, &sparse, 80, 80).unwrap(),
        40,
    );
    // The shipped network's comparison: 10 x 10 cells of 16 channels,
    // offsets up to 5 cells each way; 64 distinct candidate maps cycled.
    let (side, channels) = (10, 16);
    let corr = Correlation::new(side, channels, &[2.0f32.ln(), 0.0]);
    let value = |i: usize, k: usize| (((i * 37 + k * 53) % 101) as f32 - 50.0) / 50.0;
    let local_map: Vec<f32> = (0..side * side * channels).map(|i| value(i, 0)).collect();
    let candidates: Vec<Vec<f32>> = (1..=64)
        .map(|k| (0..side * side * channels).map(|i| value(i, k)).collect())
        .collect();
    let correlation_ms = time(
        &|| {
            (0..100 * 100)
                .map(|i| corr.distance(&local_map, &candidates[i % 64]))
                .collect()
        },
        5,
    );
    println!(
        "| NCC (TM_CCORR_NORMED), 100 x 100 grid, 80 x 80 template, 1 thread | ms per full grid |"
    );
    println!("|---|---|");
    println!("| marsloc FFT, plan reused (a rover's repeated fixes) | {planned_ms:.2} |");
    println!("| marsloc FFT, planned per call | {fft_ms:.2} |");
    println!("| marsloc direct sum (f64) | {direct_ms:.1} |");
    println!(
        "| marsloc census (5 x 5 codes, Hamming), codes precomputed, plan shared | {census_ms:.2} |"
    );
    println!(
        "| census over NCC (plan reused), this run | {:.1}x |",
        census_ms / planned_ms
    );
    println!(
        "| marsloc census, a quarter of the map observed (summed directly) | {sparse_ms:.1} |"
    );
    println!("| census transforms of the window and the map | {transform_ms:.2} |");
    println!(
        "| the network's correlation comparison (10 x 10 x 16 maps, 121 offsets), every candidate | {correlation_ms:.1} |"
    );
    // Inputs and scores for bench/ncc_opencv.py, which times OpenCV on the same arrays.
    if let Some(dir) = std::env::var_os("MARSLOC_NCC_DUMP") {
        let dir = std::path::PathBuf::from(dir);
        let scores = ccorr_normed(&image, &templ).unwrap();
        marsloc_core::io::npy::write_npy_f32(dir.join("ncc_image.npy"), &[179, 179], image.data)
            .unwrap();
        marsloc_core::io::npy::write_npy_f32(dir.join("ncc_templ.npy"), &[80, 80], templ.data)
            .unwrap();
        marsloc_core::io::npy::write_npy_f32(dir.join("ncc_scores.npy"), &[100, 100], &scores)
            .unwrap();
    }
}
