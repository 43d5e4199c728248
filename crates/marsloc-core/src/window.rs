//! Sub-pixel window extraction with bilinear interpolation.
//!
//! Follows OpenCV's `getRectSubPix`: the output cell (i, j) of a `w x h` window
//! centred at index position (cx, cy) samples the source at
//! (cx - (w - 1) / 2 + i, cy - (h - 1) / 2 + j), where integer index positions
//! are cell centres. Two departures, both because a DEM is not a photograph:
//! outside the raster is no data (OpenCV replicates the border, which would
//! invent terrain), and NaN neighbours drop out of the bilinear weights. A
//! sample is NaN when less than half of its interpolation weight falls on
//! valid cells, so the no-data boundary stays where nearest-neighbour would
//! put it.

use crate::error::{Error, Result};
use crate::raster::Raster;

/// NaN-aware bilinear sample at index position (`x`, `y`) (cell centres at
/// integers); NaN outside the raster or when most of the weight is missing.
pub fn sample_bilinear(raster: &Raster, x: f64, y: f64) -> f32 {
    let w = raster.width() as isize;
    let h = raster.height() as isize;
    if !(x > -1.0 && y > -1.0 && x < w as f64 && y < h as f64) {
        return f32::NAN;
    }
    let x0f = x.floor();
    let y0f = y.floor();
    let fx = (x - x0f) as f32;
    let fy = (y - y0f) as f32;
    let x0 = x0f as isize;
    let y0 = y0f as isize;
    let data = raster.data();
    let at = |c: isize, r: isize| -> f32 {
        if c < 0 || r < 0 || c >= w || r >= h {
            f32::NAN
        } else {
            data[(r * w + c) as usize]
        }
    };
    let v = [
        at(x0, y0),
        at(x0 + 1, y0),
        at(x0, y0 + 1),
        at(x0 + 1, y0 + 1),
    ];
    let wts = [
        (1.0 - fx) * (1.0 - fy),
        fx * (1.0 - fy),
        (1.0 - fx) * fy,
        fx * fy,
    ];
    if v.iter().all(|v| !v.is_nan()) {
        return v[0] * wts[0] + v[1] * wts[1] + v[2] * wts[2] + v[3] * wts[3];
    }
    let mut sum = 0.0f32;
    let mut wsum = 0.0f32;
    for k in 0..4 {
        if wts[k] > 0.0 && !v[k].is_nan() {
            sum += v[k] * wts[k];
            wsum += wts[k];
        }
    }
    if wsum >= 0.5 { sum / wsum } else { f32::NAN }
}

/// Extracts a `width x height` window centred at index position
/// (`center_col`, `center_row`), with `getRectSubPix` semantics (see the
/// module doc). The result is placed on the ground accordingly.
pub fn sub_pixel_window(
    raster: &Raster,
    center_col: f64,
    center_row: f64,
    width: usize,
    height: usize,
) -> Result<Raster> {
    if width == 0 || height == 0 {
        return Err(Error::invalid("a window needs at least one cell"));
    }
    if !(center_col.is_finite() && center_row.is_finite()) {
        return Err(Error::invalid("window centre is not finite"));
    }
    let x0 = center_col - (width as f64 - 1.0) * 0.5;
    let y0 = center_row - (height as f64 - 1.0) * 0.5;
    // Every sample shares the same fractional offset, so the four weights are
    // computed once; cells whose four neighbours are inside and valid take
    // the fast path, the rest the general NaN-aware sampler.
    let (bx, by) = (x0.floor(), y0.floor());
    let (fx, fy) = ((x0 - bx) as f32, (y0 - by) as f32);
    let wts = [
        (1.0 - fx) * (1.0 - fy),
        fx * (1.0 - fy),
        (1.0 - fx) * fy,
        fx * fy,
    ];
    let (sw, sh) = (raster.width() as i64, raster.height() as i64);
    let (bx, by) = (bx as i64, by as i64);
    let src = raster.data();
    let mut data = vec![0.0f32; width * height];
    if bx >= 0 && by >= 0 && bx + (width as i64) < sw && by + (height as i64) < sh {
        // The whole window and its interpolation neighbours are inside: plain
        // row arithmetic the compiler vectorises, then NaN cells redone.
        let sw = sw as usize;
        for (j, out) in data.chunks_exact_mut(width).enumerate() {
            let k = (by as usize + j) * sw + bx as usize;
            let (r0, r1) = (&src[k..k + width + 1], &src[k + sw..k + sw + width + 1]);
            for i in 0..width {
                out[i] = r0[i] * wts[0] + r0[i + 1] * wts[1] + r1[i] * wts[2] + r1[i + 1] * wts[3];
            }
        }
        for (k, v) in data.iter_mut().enumerate() {
            if v.is_nan() {
                *v = sample_bilinear(raster, x0 + (k % width) as f64, y0 + (k / width) as f64);
            }
        }
        let transform = raster.transform().sub_grid(x0, y0, 1.0, 1.0)?;
        return Ok(Raster::new(width, height, data, transform)?.with_crs(raster.crs().cloned()));
    }
    for (j, out) in data.chunks_exact_mut(width).enumerate() {
        let sy = by + j as i64;
        let rows_inside = sy >= 0 && sy + 1 < sh;
        for (i, v) in out.iter_mut().enumerate() {
            let sx = bx + i as i64;
            if rows_inside && sx >= 0 && sx + 1 < sw {
                let k = (sy * sw + sx) as usize;
                let (a, b, c, d) = (
                    src[k],
                    src[k + 1],
                    src[k + sw as usize],
                    src[k + sw as usize + 1],
                );
                let fast = a * wts[0] + b * wts[1] + c * wts[2] + d * wts[3];
                if !fast.is_nan() {
                    *v = fast;
                    continue;
                }
            }
            *v = sample_bilinear(raster, x0 + i as f64, y0 + j as f64);
        }
    }
    // Output cell (0, 0) is centred at index x0, so its corner is at continuous x0.
    let transform = raster.transform().sub_grid(x0, y0, 1.0, 1.0)?;
    Ok(Raster::new(width, height, data, transform)?.with_crs(raster.crs().cloned()))
}

/// Extracts a `width x height` window centred on the world point (`x`, `y`).
pub fn window_at_world(
    raster: &Raster,
    x: f64,
    y: f64,
    width: usize,
    height: usize,
) -> Result<Raster> {
    let (c, r) = raster.world_to_pixel(x, y);
    sub_pixel_window(raster, c - 0.5, r - 0.5, width, height)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::raster::GeoTransform;

    fn ramp() -> Raster {
        let t = GeoTransform::new(0.0, 10.0, 1.0, 1.0).unwrap();
        Raster::from_fn(10, 10, t, |c, r| c as f32 + 10.0 * r as f32).unwrap()
    }

    #[test]
    fn integer_centre_copies_cells() {
        let r = ramp();
        let w = sub_pixel_window(&r, 4.0, 5.0, 3, 3).unwrap();
        assert_eq!(
            w.data(),
            &[43.0, 44.0, 45.0, 53.0, 54.0, 55.0, 63.0, 64.0, 65.0]
        );
        // Cell (0, 0) of the window is cell (3, 4) of the source.
        assert_eq!(w.transform().origin_x(), 3.0);
        assert_eq!(w.transform().origin_y(), 6.0);
    }

    #[test]
    fn even_size_and_fraction_interpolate_linearly() {
        let r = ramp();
        // getRectSubPix with an even size at an integer centre samples half-way.
        let w = sub_pixel_window(&r, 4.0, 4.0, 2, 2).unwrap();
        assert_eq!(w.data(), &[38.5, 39.5, 48.5, 49.5]);
        let v = sample_bilinear(&r, 2.25, 3.75);
        assert!((v - (2.25 + 37.5)).abs() < 1e-5);
    }

    #[test]
    fn nan_neighbours_drop_out_and_outside_is_nan() {
        let mut r = ramp();
        r.set(3, 3, f32::NAN);
        // Mostly on the valid cell (2, 3): value of the valid neighbours.
        let v = sample_bilinear(&r, 2.2, 3.0);
        assert_eq!(v, 32.0);
        // Mostly on the NaN cell: NaN.
        assert!(sample_bilinear(&r, 2.8, 3.0).is_nan());
        assert!(sample_bilinear(&r, -1.5, 0.0).is_nan());
        let w = sub_pixel_window(&r, 0.0, 0.0, 3, 3).unwrap();
        assert!(w.get(0, 0).is_nan() && w.get(1, 1) == 0.0);
    }

    #[test]
    fn world_window_is_centred() {
        let r = ramp();
        // World (4.5, 5.5) is the centre of cell (4, 4).
        let w = window_at_world(&r, 4.5, 5.5, 1, 1).unwrap();
        assert_eq!(w.data(), &[44.0]);
        assert_eq!(w.transform().pixel_to_world(0.5, 0.5), (4.5, 5.5));
    }
}
