//! NaN-aware area-averaging resample, OpenCV `INTER_AREA` style.
//!
//! Downsampling averages every source cell a target cell covers, weighted by
//! the overlap area; the weights are separable, so the work is one horizontal
//! and one vertical pass over running sums of value and valid weight (a NaN
//! cell contributes to neither). A target cell is NaN when less than half of
//! its footprint is valid data. Upsampling is bilinear, as OpenCV does for
//! `INTER_AREA` with scale factors below one.

use crate::error::{Error, Result};
use crate::raster::Raster;
use crate::window::sample_bilinear;
use rayon::prelude::*;

/// Source cells and overlap weights of each target index along one axis.
fn axis_weights(src_len: usize, scale: f64, dst_len: usize) -> Vec<Vec<(usize, f32)>> {
    (0..dst_len)
        .map(|j| {
            let start = j as f64 * scale;
            let end = start + scale;
            let first = start.floor().max(0.0) as usize;
            let last = (end.ceil() as usize).min(src_len);
            (first..last)
                .filter_map(|i| {
                    let overlap = (end.min(i as f64 + 1.0) - start.max(i as f64)) as f32;
                    (overlap > 1e-7).then_some((i, overlap))
                })
                .collect()
        })
        .collect()
}

/// Resamples `raster` to square cells of `resolution_m`. The output keeps the
/// upper-left corner and has `round(extent / resolution_m)` cells per axis.
pub fn resample_area(raster: &Raster, resolution_m: f64) -> Result<Raster> {
    if !(resolution_m.is_finite() && resolution_m > 0.0) {
        return Err(Error::invalid(format!(
            "resolution must be positive, got {resolution_m}"
        )));
    }
    let t = raster.transform();
    let sx = resolution_m / t.pixel_width();
    let sy = resolution_m / t.pixel_height();
    let (fw, fh) = (
        (raster.width() as f64 / sx).round().max(1.0),
        (raster.height() as f64 / sy).round().max(1.0),
    );
    crate::raster::check_working_memory(fw * fh * 4.0, || {
        format!("resampling to {resolution_m} m (a {fw} x {fh} raster)")
    })?;
    let (out_w, out_h) = (fw as usize, fh as usize);
    let transform = t.sub_grid(0.0, 0.0, sx, sy)?;
    let data = if sx >= 1.0 && sy >= 1.0 {
        downsample(raster, sx, sy, out_w, out_h)
    } else {
        upsample(raster, sx, sy, out_w, out_h)
    };
    Ok(Raster::new(out_w, out_h, data, transform)?.with_crs(raster.crs().cloned()))
}

/// `raster` at square cells of `resolution_m`: itself (borrowed) when it
/// already has them, else [`resample_area`]'s copy. Whoever needs a map at
/// given cells (a matcher's local map, an evaluation's orbital map, a pair
/// generator's DEMs) asks here.
pub fn at_resolution(raster: &Raster, resolution_m: f64) -> Result<std::borrow::Cow<'_, Raster>> {
    if (raster.resolution_m() - resolution_m).abs() <= 1e-6 * resolution_m {
        Ok(std::borrow::Cow::Borrowed(raster))
    } else {
        resample_area(raster, resolution_m).map(std::borrow::Cow::Owned)
    }
}

/// Bilinear upsampling; the column taps are shared by every row, and cells
/// whose four neighbours are valid skip the NaN-aware sampler.
fn upsample(raster: &Raster, sx: f64, sy: f64, out_w: usize, out_h: usize) -> Vec<f32> {
    let (w, h) = (raster.width(), raster.height());
    let src = raster.data();
    let taps = |i: usize, scale: f64, n: usize| -> Option<(usize, f32)> {
        let x = (i as f64 + 0.5) * scale - 0.5;
        let x0 = x.floor();
        (x0 >= 0.0 && (x0 as usize) + 1 < n).then_some((x0 as usize, (x - x0) as f32))
    };
    let cols: Vec<Option<(usize, f32)>> = (0..out_w).map(|i| taps(i, sx, w)).collect();
    let mut data = vec![0.0f32; out_w * out_h];
    data.par_chunks_mut(out_w).enumerate().for_each(|(j, row)| {
        let y = (j as f64 + 0.5) * sy - 0.5;
        let ry = taps(j, sy, h);
        for (i, v) in row.iter_mut().enumerate() {
            if let (Some((y0, ty)), Some((x0, tx))) = (ry, cols[i]) {
                let k = y0 * w + x0;
                let (a, b, c, d) = (src[k], src[k + 1], src[k + w], src[k + w + 1]);
                let top = a + (b - a) * tx;
                let bottom = c + (d - c) * tx;
                let fast = top + (bottom - top) * ty;
                if !fast.is_nan() {
                    *v = fast;
                    continue;
                }
            }
            *v = sample_bilinear(raster, (i as f64 + 0.5) * sx - 0.5, y);
        }
    });
    data
}

fn downsample(raster: &Raster, sx: f64, sy: f64, out_w: usize, out_h: usize) -> Vec<f32> {
    let w = raster.width();
    let wx = axis_weights(w, sx, out_w);
    let wy = axis_weights(raster.height(), sy, out_h);
    let footprint = (sx * sy) as f32;
    // Horizontal pass: per source row, weighted sums of value and of valid weight.
    let mut sums = vec![0.0f32; out_w * raster.height()];
    let mut weights = vec![0.0f32; out_w * raster.height()];
    sums.par_chunks_mut(out_w)
        .zip(weights.par_chunks_mut(out_w))
        .enumerate()
        .for_each(|(r, (srow, wrow))| {
            let src = raster.row(r);
            for (j, taps) in wx.iter().enumerate() {
                let mut s = 0.0f32;
                let mut ws = 0.0f32;
                for &(i, wt) in taps {
                    let v = src[i];
                    if !v.is_nan() {
                        s += v * wt;
                        ws += wt;
                    }
                }
                srow[j] = s;
                wrow[j] = ws;
            }
        });
    // Vertical pass.
    let mut out = vec![0.0f32; out_w * out_h];
    out.par_chunks_mut(out_w).enumerate().for_each(|(j, orow)| {
        let mut s = vec![0.0f32; out_w];
        let mut ws = vec![0.0f32; out_w];
        for &(r, wt) in &wy[j] {
            let srow = &sums[r * out_w..(r + 1) * out_w];
            let wrow = &weights[r * out_w..(r + 1) * out_w];
            for k in 0..out_w {
                s[k] += srow[k] * wt;
                ws[k] += wrow[k] * wt;
            }
        }
        for k in 0..out_w {
            orow[k] = if ws[k] >= 0.5 * footprint {
                s[k] / ws[k]
            } else {
                f32::NAN
            };
        }
    });
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::raster::GeoTransform;

    #[test]
    fn halving_averages_blocks() {
        let t = GeoTransform::new(0.0, 4.0, 1.0, 1.0).unwrap();
        let r = Raster::from_fn(4, 4, t, |c, r| (c + 4 * r) as f32).unwrap();
        let d = resample_area(&r, 2.0).unwrap();
        assert_eq!((d.width(), d.height()), (2, 2));
        assert_eq!(d.data(), &[2.5, 4.5, 10.5, 12.5]);
        assert_eq!(d.transform().pixel_width(), 2.0);
        assert_eq!(d.transform().origin_y(), 4.0);
    }

    #[test]
    fn fractional_scale_weights_by_overlap() {
        let t = GeoTransform::with_resolution(1.0).unwrap();
        let r = Raster::new(3, 1, vec![0.0, 3.0, 6.0], t).unwrap();
        // 1.5 m cells: the first covers cell 0 and half of cell 1.
        let d = resample_area(&r, 1.5).unwrap();
        assert_eq!(d.width(), 2);
        assert!((d.data()[0] - 1.0).abs() < 1e-6);
        assert!((d.data()[1] - 5.0).abs() < 1e-6);
    }

    #[test]
    fn nan_is_skipped_until_most_of_the_footprint_is_missing() {
        let t = GeoTransform::with_resolution(1.0).unwrap();
        let r = Raster::new(
            4,
            2,
            vec![1.0, f32::NAN, f32::NAN, f32::NAN, 3.0, 5.0, f32::NAN, 7.0],
            t,
        )
        .unwrap();
        let d = resample_area(&r, 2.0).unwrap();
        assert_eq!(d.data()[0], 3.0);
        assert!(d.data()[1].is_nan());
    }

    #[test]
    fn upsampling_is_bilinear_and_keeps_constants() {
        let t = GeoTransform::with_resolution(2.0).unwrap();
        let r = Raster::filled(3, 3, 7.0, t).unwrap();
        let u = resample_area(&r, 1.0).unwrap();
        assert_eq!((u.width(), u.height()), (6, 6));
        assert!(u.data()[7..11].iter().all(|&v| v == 7.0));
        assert!(resample_area(&r, 0.0).is_err());
    }
}
