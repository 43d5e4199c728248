//! NaN inpainting: fills holes smoothly from their border.
//!
//! The thesis's generator uses OpenCV's Navier-Stokes inpainting, which
//! propagates smoothness into the hole. Here each hole is filled with the
//! harmonic interpolant of its border (the solution of Laplace's equation with
//! the valid cells as boundary): smooth, free of overshoot, and the limit that
//! Navier-Stokes inpainting tends to on elevation data, which has no texture
//! edges to continue. It is solved multigrid-style: holes are first filled
//! on a half-resolution copy (recursively), then a few Gauss-Seidel sweeps
//! over the hole cells relax the upsampled guess. No crate offers NaN-aware
//! inpainting of f32 grids, hence the hand-written solver.

use crate::error::{Error, Result};
use crate::raster::Raster;

/// Gauss-Seidel sweeps per pyramid level.
const SWEEPS: usize = 30;

/// Returns a copy of `raster` with every NaN cell filled from its surroundings.
/// Fails when the raster holds no valid cell at all.
pub fn inpaint(raster: &Raster) -> Result<Raster> {
    let mut data = raster.data().to_vec();
    if !data.iter().any(|v| v.is_nan()) {
        return Ok(raster.clone());
    }
    if data.iter().all(|v| v.is_nan()) {
        return Err(Error::invalid("cannot inpaint a raster with no valid cell"));
    }
    fill(&mut data, raster.width(), raster.height());
    raster.with_data(data)
}

/// A NaN cell to fill: its index, row and column, which of its four
/// neighbours lie inside the raster (bits west, east, north, south), and
/// how many do, with its reciprocal. Worked out once, so the sweeps do no
/// index arithmetic.
struct Hole {
    i: usize,
    r: usize,
    c: usize,
    sides: u8,
    n: f32,
    inv_n: f32,
}

const WEST: u8 = 1;
const EAST: u8 = 2;
const NORTH: u8 = 4;
const SOUTH: u8 = 8;

/// Fills the NaN cells of `data` in place (at least one cell must be valid).
fn fill(data: &mut [f32], w: usize, h: usize) {
    let holes: Vec<Hole> = (0..h)
        .flat_map(|r| (0..w).map(move |c| (r, c)))
        .filter(|&(r, c)| data[r * w + c].is_nan())
        .map(|(r, c)| {
            let side = |inside: bool, bit: u8| if inside { bit } else { 0 };
            let sides = side(c > 0, WEST)
                | side(c + 1 < w, EAST)
                | side(r > 0, NORTH)
                | side(r + 1 < h, SOUTH);
            let n = sides.count_ones() as f32;
            Hole {
                i: r * w + c,
                r,
                c,
                sides,
                n,
                inv_n: 1.0 / n,
            }
        })
        .collect();
    if holes.is_empty() {
        return;
    }
    if w <= 2 && h <= 2 {
        let (s, n) = data
            .iter()
            .filter(|v| !v.is_nan())
            .fold((0.0f64, 0usize), |(s, n), &v| (s + v as f64, n + 1));
        let mean = (s / n as f64) as f32;
        for hole in &holes {
            data[hole.i] = mean;
        }
        return;
    }
    // Coarse level: NaN-aware 2 x 2 means, then fill it recursively.
    let cw = w.div_ceil(2);
    let ch = h.div_ceil(2);
    let mut coarse = vec![f32::NAN; cw * ch];
    for cr in 0..ch {
        for cc in 0..cw {
            let mut s = 0.0f32;
            let mut n = 0u32;
            for r in 2 * cr..(2 * cr + 2).min(h) {
                for c in 2 * cc..(2 * cc + 2).min(w) {
                    let v = data[r * w + c];
                    if !v.is_nan() {
                        s += v;
                        n += 1;
                    }
                }
            }
            if n > 0 {
                coarse[cr * cw + cc] = s / n as f32;
            }
        }
    }
    fill(&mut coarse, cw, ch);
    // Initial guess: bilinear from the coarse level (coarse cell k centred at fine 2k + 0.5).
    for &Hole { i, r, c, .. } in &holes {
        let x = ((c as f32 - 0.5) * 0.5).clamp(0.0, (cw - 1) as f32);
        let y = ((r as f32 - 0.5) * 0.5).clamp(0.0, (ch - 1) as f32);
        let (x0, y0) = (x.floor() as usize, y.floor() as usize);
        let (x1, y1) = ((x0 + 1).min(cw - 1), (y0 + 1).min(ch - 1));
        let (fx, fy) = (x - x0 as f32, y - y0 as f32);
        let top = coarse[y0 * cw + x0] * (1.0 - fx) + coarse[y0 * cw + x1] * fx;
        let bottom = coarse[y1 * cw + x0] * (1.0 - fx) + coarse[y1 * cw + x1] * fx;
        data[i] = top * (1.0 - fy) + bottom * fy;
    }
    // Relax: each hole cell becomes the mean of its in-raster 4-neighbours,
    // summed west, east, north, south. Each cell waits for its western
    // neighbour's new value, so the sweep runs at the speed of that chain:
    // dividing by 1, 2 or 4 is multiplying by the exact reciprocal (the
    // same rounded result, at a fraction of the latency), and only edge cells
    // (3 neighbours) divide.
    for _ in 0..SWEEPS {
        for &Hole {
            i, sides, n, inv_n, ..
        } in &holes
        {
            let mut s = 0.0f32;
            if sides & WEST != 0 {
                s += data[i - 1];
            }
            if sides & EAST != 0 {
                s += data[i + 1];
            }
            if sides & NORTH != 0 {
                s += data[i - w];
            }
            if sides & SOUTH != 0 {
                s += data[i + w];
            }
            data[i] = if n == 3.0 { s / n } else { s * inv_n };
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::raster::GeoTransform;

    #[test]
    fn fills_a_hole_in_a_plane_with_the_plane() {
        let t = GeoTransform::with_resolution(1.0).unwrap();
        let plane =
            Raster::from_fn(40, 30, t, |c, r| 0.3 * c as f32 - 0.2 * r as f32 + 5.0).unwrap();
        let mut holed = plane.clone();
        for r in 5..20 {
            for c in 8..30 {
                holed.set(c, r, f32::NAN);
            }
        }
        let filled = inpaint(&holed).unwrap();
        let worst = filled
            .data()
            .iter()
            .zip(plane.data())
            .map(|(a, b)| (a - b).abs())
            .fold(0.0f32, f32::max);
        // A plane is harmonic, so the exact fill is the plane itself.
        assert!(worst < 0.05, "worst error {worst}");
        assert_eq!(filled.nan_fraction(), 0.0);
    }

    #[test]
    fn fill_stays_within_border_range_and_edges_work() {
        let t = GeoTransform::with_resolution(1.0).unwrap();
        let mut r = Raster::from_fn(17, 9, t, |c, _| if c < 8 { 1.0 } else { 3.0 }).unwrap();
        for row in 0..9 {
            for c in 0..3 {
                r.set(c, row, f32::NAN); // a wedge along the west edge
            }
        }
        r.set(12, 4, f32::NAN);
        let f = inpaint(&r).unwrap();
        assert!(f.data().iter().all(|v| (1.0..=3.0).contains(v)));
        assert!((f.get(0, 4) - 1.0).abs() < 1e-3);
        assert!((f.get(12, 4) - 3.0).abs() < 1e-6);
    }

    #[test]
    fn all_nan_is_an_error() {
        let t = GeoTransform::with_resolution(1.0).unwrap();
        let r = Raster::filled(3, 3, f32::NAN, t).unwrap();
        assert!(inpaint(&r).is_err());
    }
}
