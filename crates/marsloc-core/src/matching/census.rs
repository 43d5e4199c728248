//! Census-transform matching: the family of method that localizes
//! Perseverance onboard today, here on gradient images as a stronger
//! classical baseline than NCC.
//!
//! The census transform replaces each cell by 24 bits, one per neighbour of
//! its 5 x 5 window: set where the neighbour exceeds the centre. It keeps only
//! the order of values, so it is blind to gain and offset differences between
//! the rover's map and the orbital map. Two census images are compared by the
//! Hamming distance of their codes; a placement's score is the mean fraction
//! of agreeing bits over the cells valid in both (a window holding no data
//! gives no code).

use super::ncc::Grid;
use super::{Matcher, ScoreMap, search_region};
use crate::error::{Error, Result};
use crate::gradient::sobel_magnitude;
use crate::raster::Raster;
use rayon::prelude::*;

/// Code of a cell whose window holds no data.
pub const INVALID: u32 = u32::MAX;

/// The 24 bits a valid code uses.
const CODE_MASK: u32 = 0x00ff_ffff;

/// The 5 x 5 census transform of a grid (NaN = no data); border cells and
/// cells with NaN in their window get [`INVALID`].
pub fn census_transform(g: &Grid) -> Vec<u32> {
    let (w, h) = (g.width, g.height);
    let mut out = vec![INVALID; w * h];
    if w < 5 || h < 5 {
        return out;
    }
    out.par_chunks_mut(w).enumerate().for_each(|(r, row)| {
        if r < 2 || r + 2 >= h {
            return;
        }
        for (c, slot) in row.iter_mut().enumerate().take(w - 2).skip(2) {
            let centre = g.data[r * w + c];
            if centre.is_nan() {
                continue;
            }
            let mut code = 0u32;
            let mut valid = true;
            for dr in 0..5 {
                for dc in 0..5 {
                    if dr == 2 && dc == 2 {
                        continue;
                    }
                    let v = g.data[(r + dr - 2) * w + c + dc - 2];
                    valid &= !v.is_nan();
                    code = (code << 1) | u32::from(v > centre);
                }
            }
            if valid {
                *slot = code;
            }
        }
    });
    out
}

/// Census similarity of `templ` over every placement inside `image`, both
/// already census-transformed: a `(iw - tw + 1) x (ih - th + 1)` map in
/// [0, 1], the fraction of agreeing bits over the cells valid in both,
/// shrunk toward 1/2 where part of the template falls on no data.
pub fn census_scores(
    image: &[u32],
    iw: usize,
    ih: usize,
    templ: &[u32],
    tw: usize,
    th: usize,
) -> Result<Vec<f32>> {
    if image.len() != iw * ih || templ.len() != tw * th || tw == 0 || th == 0 || tw > iw || th > ih
    {
        return Err(Error::invalid(format!(
            "template {tw} x {th} does not fit in image {iw} x {ih}"
        )));
    }
    let (ow, oh) = (iw - tw + 1, ih - th + 1);
    // Only the template's valid cells matter: list them once, by row.
    let cells: Vec<(usize, usize, u32)> = (0..tw * th)
        .filter(|&k| templ[k] != INVALID)
        .map(|k| (k / tw, k % tw, templ[k]))
        .collect();
    let mut out = vec![0.0f32; ow * oh];
    out.par_chunks_mut(ow).enumerate().for_each(|(y, row)| {
        // One output row at a time, one template cell at a time: the image
        // cells a template cell meets across the row are one contiguous
        // slice, so the inner loop is branch-free and vectorises. The sums
        // are the same integers as cell by cell, so the scores are exact.
        let mut agree = vec![0u32; ow];
        let mut n = vec![0u32; ow];
        row_sums(&cells, image, iw, y, &mut agree, &mut n);
        for ((v, &a), &k) in row.iter_mut().zip(&agree).zip(&n) {
            // Shrunk toward chance (1/2) by the fraction of the template's
            // valid cells that overlap valid image cells: a placement
            // reaching past the orbital map's edge is judged on fewer cells,
            // so without this its agreement is noisier and it wins by
            // chance. With full overlap the score is the plain agreement.
            *v = if k == 0 {
                0.5
            } else {
                let agreement = a as f32 / (24 * k) as f32;
                0.5 + (agreement - 0.5) * (k as f32 / cells.len() as f32)
            };
        }
    });
    Ok(out)
}

/// The sums of output row `y`: for each placement, the agreeing bits of
/// every template cell whose image code is valid, and how many such cells
/// there are. This is the hot spot of census matching; on x86-64 CPUs with
/// AVX2 it runs as a copy compiled for AVX2 (eight lanes, the popcount by
/// nibble lookup), chosen at run time, elsewhere as the portable code. Both
/// are the same integer arithmetic, so the scores are identical.
fn row_sums(
    cells: &[(usize, usize, u32)],
    image: &[u32],
    iw: usize,
    y: usize,
    agree: &mut [u32],
    n: &mut [u32],
) {
    #[cfg(target_arch = "x86_64")]
    if std::arch::is_x86_feature_detected!("avx2") {
        // SAFETY: `row_sums_avx2` only requires the CPU to support AVX2,
        // which was just detected; its body is the safe portable loop.
        unsafe { row_sums_avx2(cells, image, iw, y, agree, n) };
        return;
    }
    row_sums_portable(cells, image, iw, y, agree, n);
}

#[inline(always)]
fn row_sums_portable(
    cells: &[(usize, usize, u32)],
    image: &[u32],
    iw: usize,
    y: usize,
    agree: &mut [u32],
    n: &mut [u32],
) {
    let ow = agree.len();
    for &(tr, tc, code) in cells {
        let start = (y + tr) * iw + tc;
        let line = &image[start..start + ow];
        for ((a, k), &other) in agree.iter_mut().zip(n.iter_mut()).zip(line) {
            let valid = u32::from(other != INVALID);
            // Codes have 24 bits; the mask keeps an invalid neighbour's
            // difference in range too (it is then counted zero times).
            *a += valid * (24 - ((code ^ other) & CODE_MASK).count_ones());
            *k += valid;
        }
    }
}

/// [`row_sums_portable`] compiled for AVX2.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
fn row_sums_avx2(
    cells: &[(usize, usize, u32)],
    image: &[u32],
    iw: usize,
    y: usize,
    agree: &mut [u32],
    n: &mut [u32],
) {
    row_sums_portable(cells, image, iw, y, agree, n);
}

/// Census-transform score map over the same candidates as [`super::ncc_score_map`]:
/// census codes of both gradient-magnitude images (NaN kept as no data),
/// scored by the fraction of agreeing bits.
pub fn census_score_map(
    local: &Raster,
    global: &Raster,
    prior: (f64, f64),
    window_m: f64,
) -> Result<ScoreMap> {
    let (size, region) = search_region(local, global, prior, window_m, 0)?;
    let (lw, lh) = (local.width(), local.height());
    let image = sobel_magnitude(&region)?;
    let templ = sobel_magnitude(local)?;
    let ci = census_transform(&Grid {
        data: image.data(),
        width: region.width(),
        height: region.height(),
    });
    let ct = census_transform(&Grid {
        data: templ.data(),
        width: lw,
        height: lh,
    });
    let scores = census_scores(&ci, region.width(), region.height(), &ct, lw, lh)?;
    Ok(ScoreMap {
        size,
        step_m: global.resolution_m(),
        prior,
        scores,
    })
}

/// Census codes of the gradient images, scored by agreeing bits.
#[derive(Debug, Clone, Copy, Default)]
pub struct CensusMatcher;

impl Matcher for CensusMatcher {
    fn name(&self) -> &str {
        "census"
    }
    fn score_range(&self) -> (f32, f32) {
        (0.0, 1.0)
    }
    fn score_map(
        &self,
        local: &Raster,
        global: &Raster,
        prior: (f64, f64),
        window_m: f64,
    ) -> Result<ScoreMap> {
        census_score_map(local, global, prior, window_m)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn transform_orders_neighbours_and_marks_nan_windows() {
        let (w, h) = (9, 9);
        let mut data: Vec<f32> = (0..w * h).map(|k| k as f32).collect();
        let codes = census_transform(&Grid {
            data: &data,
            width: w,
            height: h,
        });
        // Row-major ramp: neighbours before the centre are smaller, after it larger.
        assert_eq!(codes[4 * w + 4], (1 << 12) - 1);
        assert_eq!(codes[0], INVALID);
        // Gain and offset do not change the code.
        let scaled: Vec<f32> = data.iter().map(|v| 3.0 * v - 7.0).collect();
        assert_eq!(
            census_transform(&Grid {
                data: &scaled,
                width: w,
                height: h
            }),
            codes
        );
        // A NaN invalidates exactly the windows that hold it.
        data[2 * w + 2] = f32::NAN;
        let holed = census_transform(&Grid {
            data: &data,
            width: w,
            height: h,
        });
        assert_eq!(holed[4 * w + 4], INVALID);
        assert_eq!(holed[5 * w + 5], codes[5 * w + 5]);
    }

    #[test]
    fn scores_peak_at_the_true_placement() {
        let (w, h) = (40, 36);
        let mut seed = 0x9e37_79b9u32;
        let data: Vec<f32> = (0..w * h)
            .map(|_| {
                seed ^= seed << 13;
                seed ^= seed >> 17;
                seed ^= seed << 5;
                (seed % 1000) as f32
            })
            .collect();
        let img = census_transform(&Grid {
            data: &data,
            width: w,
            height: h,
        });
        let (tx, ty, tw, th) = (9, 12, 15, 13);
        let tpl: Vec<u32> = (0..th)
            .flat_map(|r| (0..tw).map(move |c| (r, c)))
            .map(|(r, c)| img[(ty + r) * w + tx + c])
            .collect();
        let s = census_scores(&img, w, h, &tpl, tw, th).unwrap();
        let ow = w - tw + 1;
        let (k, best) = s
            .iter()
            .enumerate()
            .max_by(|a, b| a.1.total_cmp(b.1))
            .unwrap();
        assert_eq!((k % ow, k / ow), (tx, ty));
        assert_eq!(*best, 1.0);
        assert!(census_scores(&img, w, h, &tpl, 50, th).is_err());
    }

    #[test]
    fn a_placement_mostly_past_the_edge_cannot_win_on_a_few_cells() {
        let (w, h, tw, th) = (40, 36, 15, 13);
        let mut seed = 0x2545_f491u32;
        let mut img: Vec<u32> = (0..w * h)
            .map(|_| {
                seed ^= seed << 13;
                seed ^= seed >> 17;
                seed ^= seed << 5;
                seed & 0x00ff_ffff
            })
            .collect();
        // The rover's map: the image at (20, 12), 3 of 24 bits off everywhere.
        let (tx, ty) = (20, 12);
        let tpl: Vec<u32> = (0..th * tw)
            .map(|k| img[(ty + k / tw) * w + tx + k % tw] ^ 0b111)
            .collect();
        // West of column 14 is no data; column 14 holds the template's last
        // column exactly, so placement (0, 2) agrees perfectly on 13 cells.
        for r in 0..h {
            for c in 0..14 {
                img[r * w + c] = INVALID;
            }
        }
        for r in 0..th {
            img[(2 + r) * w + 14] = tpl[r * tw + tw - 1];
        }
        let s = census_scores(&img, w, h, &tpl, tw, th).unwrap();
        let ow = w - tw + 1;
        let best = (0..s.len()).max_by(|&a, &b| s[a].total_cmp(&s[b])).unwrap();
        assert_eq!((best % ow, best / ow), (tx, ty), "{}", s[best]);
        assert!((s[ty * ow + tx] - 21.0 / 24.0).abs() < 1e-6);
        let edge = s[2 * ow];
        assert!((edge - (0.5 + 0.5 * 13.0 / 195.0)).abs() < 1e-6, "{edge}");
    }

    /// The scores cell by cell, as they were first written: the reference
    /// the row-wise loop must equal exactly.
    fn reference_scores(
        image: &[u32],
        iw: usize,
        templ: &[u32],
        tw: usize,
        ow: usize,
        oh: usize,
    ) -> Vec<f32> {
        let cells: Vec<(usize, u32)> = (0..templ.len())
            .filter(|&k| templ[k] != INVALID)
            .map(|k| ((k / tw) * iw + k % tw, templ[k]))
            .collect();
        let mut out = vec![0.0f32; ow * oh];
        for y in 0..oh {
            for x in 0..ow {
                let (mut agree, mut n) = (0u32, 0u32);
                for &(off, code) in &cells {
                    let other = image[y * iw + x + off];
                    if other != INVALID {
                        agree += 24 - (code ^ other).count_ones();
                        n += 1;
                    }
                }
                out[y * ow + x] = if n == 0 {
                    0.5
                } else {
                    let agreement = agree as f32 / (24 * n) as f32;
                    0.5 + (agreement - 0.5) * (n as f32 / cells.len() as f32)
                };
            }
        }
        out
    }

    #[test]
    fn the_row_wise_scores_equal_the_cell_by_cell_ones_exactly() {
        let mut seed = 0x1234_5678u32;
        let mut next = move || {
            seed ^= seed << 13;
            seed ^= seed >> 17;
            seed ^= seed << 5;
            seed
        };
        for (iw, ih, tw, th) in [
            (40, 36, 15, 13),
            (31, 29, 31, 29),
            (50, 20, 7, 19),
            (9, 9, 1, 1),
        ] {
            // Invalid cells in both, about one in five.
            let mut codes = |n: usize| -> Vec<u32> {
                (0..n)
                    .map(|_| {
                        if next() % 5 == 0 {
                            INVALID
                        } else {
                            next() & 0x00ff_ffff
                        }
                    })
                    .collect()
            };
            let image = codes(iw * ih);
            let templ = codes(tw * th);
            let fast = census_scores(&image, iw, ih, &templ, tw, th).unwrap();
            let (ow, oh) = (iw - tw + 1, ih - th + 1);
            assert_eq!(
                fast,
                reference_scores(&image, iw, &templ, tw, ow, oh),
                "{iw}x{ih} {tw}x{th}"
            );
        }
    }
}
