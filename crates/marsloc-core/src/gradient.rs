//! Sobel gradients and slope.
//!
//! The 3 x 3 Sobel kernels as OpenCV's `Sobel(ksize = 3)` applies them, with
//! OpenCV's default border (reflect-101), so that the gradient images match
//! those GA SLAM's matcher computes. `gx` grows to the east (increasing
//! column), `gy` to the south (increasing row). A cell is NaN when any cell
//! with non-zero kernel weight is NaN.

use crate::error::Result;
use crate::raster::Raster;
use crate::simd::multiversion;
use rayon::prelude::*;

/// Horizontal and vertical Sobel responses of a raster (unnormalised kernel
/// sums, as OpenCV returns them).
#[derive(Debug, Clone)]
pub struct Gradients {
    /// Response of `[[-1, 0, 1], [-2, 0, 2], [-1, 0, 1]]`.
    pub gx: Raster,
    /// Response of `[[-1, -2, -1], [0, 0, 0], [1, 2, 1]]`.
    pub gy: Raster,
}

/// Reflect-101 index (…, 2, 1 | 0, 1, 2, …, n-2, n-1 | n-2, …).
#[inline]
fn reflect101(i: isize, n: usize) -> usize {
    let n = n as isize;
    if n == 1 {
        return 0;
    }
    let mut i = i;
    if i < 0 {
        i = -i;
    }
    if i >= n {
        i = 2 * n - 2 - i;
    }
    i.clamp(0, n - 1) as usize
}

/// Sobel gradients of `raster`.
pub fn sobel(raster: &Raster) -> Result<Gradients> {
    Ok(Gradients {
        gx: sobel_with(raster, Response::X)?,
        gy: sobel_with(raster, Response::Y)?,
    })
}

/// What [`sobel_with`] writes for a cell's Sobel responses `(gx, gy)`.
#[derive(Debug, Clone, Copy)]
enum Response {
    /// `gx`.
    X,
    /// `gy`.
    Y,
    /// `magnitude(gx, gy)`.
    Magnitude,
    /// `magnitude(gx * kx, gy * ky)`.
    Scaled(f32, f32),
}

/// A raster of `what` for each cell of `raster`: one pass, so that a map
/// derived from both responses (magnitude, slope) is written once, without
/// rasters of the responses.
fn sobel_with(raster: &Raster, what: Response) -> Result<Raster> {
    let w = raster.width();
    let h = raster.height();
    let data = raster.data();
    let mut out = vec![0.0f32; w * h];
    let edges = [0, w - 1].map(|c| {
        (
            c,
            reflect101(c as isize - 1, w),
            reflect101(c as isize + 1, w),
        )
    });
    out.par_chunks_mut(w).enumerate().for_each(|(r, row)| {
        let up = &data[reflect101(r as isize - 1, h) * w..][..w];
        let mid = &data[r * w..][..w];
        let down = &data[reflect101(r as isize + 1, h) * w..][..w];
        sobel_row(up, mid, down, edges, what, row);
    });
    raster.with_data(out)
}

multiversion! {
/// One output row of [`sobel_with`] from the rows above, at and below it
/// (reflected at the raster's edges); `edges` are the first and last
/// columns with their reflected left and right neighbours. One loop per
/// kind of response, so that none branches inside, in AVX2 where the CPU
/// has it (four f64 square roots an instruction where baseline x86-64 has
/// two).
fn sobel_row(
    up: &[f32],
    mid: &[f32],
    down: &[f32],
    edges: [(usize, usize, usize); 2],
    what: Response,
    row: &mut [f32],
) {
    let rows = (up, mid, down);
    match what {
        Response::X => sobel_cells(rows, edges, row, |x, _| x),
        Response::Y => sobel_cells(rows, edges, row, |_, y| y),
        Response::Magnitude => sobel_cells(rows, edges, row, magnitude),
        Response::Scaled(kx, ky) => {
            sobel_cells(rows, edges, row, |x, y| magnitude(x * kx, y * ky))
        }
    }
}
}

/// The body of [`sobel_row`] for one kind of response `f`.
#[inline(always)]
fn sobel_cells(
    (up, mid, down): (&[f32], &[f32], &[f32]),
    edges: [(usize, usize, usize); 2],
    row: &mut [f32],
    f: impl Fn(f32, f32) -> f32,
) {
    let w = row.len();
    // Interior columns over windows of the three rows, which the compiler
    // vectorises (indexing the whole rows cell by cell it did not).
    if w >= 3 {
        let windows = up.windows(3).zip(mid.windows(3)).zip(down.windows(3));
        for (v, ((u, m), d)) in row[1..w - 1].iter_mut().zip(windows) {
            let (x, y) = responses((u, m, d), (0, 1, 2));
            *v = f(x, y);
        }
    }
    for (c, l, rt) in edges {
        let (x, y) = responses((up, mid, down), (l, c, rt));
        row[c] = f(x, y);
    }
}

/// The Sobel responses `(gx, gy)` of column `c` of the middle of three
/// rows, whose left and right neighbours are columns `l` and `rt`.
#[inline(always)]
fn responses(
    (up, mid, down): (&[f32], &[f32], &[f32]),
    (l, c, rt): (usize, usize, usize),
) -> (f32, f32) {
    (
        (up[rt] - up[l]) + 2.0 * (mid[rt] - mid[l]) + (down[rt] - down[l]),
        (down[l] - up[l]) + 2.0 * (down[c] - up[c]) + (down[rt] - up[rt]),
    )
}

/// Gradient magnitude `sqrt(gx^2 + gy^2)` of the raw Sobel responses: the
/// image GA SLAM correlates.
pub fn sobel_magnitude(raster: &Raster) -> Result<Raster> {
    sobel_with(raster, Response::Magnitude)
}

/// `x.hypot(y)`, bit for bit where libm is glibc's (whose `hypotf` is this
/// computation in double precision: exact squares, one rounded sum, a
/// correctly rounded square root; a test holds them equal), but inline, so
/// that a map of magnitudes vectorises instead of calling libm per cell
/// (`hypotf` was 3 % of a census evaluation in `perf`). An infinite
/// component gives infinity even beside NaN, as `hypot` does.
#[inline]
pub fn magnitude(x: f32, y: f32) -> f32 {
    let (a, b) = (f64::from(x), f64::from(y));
    let m = (a * a + b * b).sqrt() as f32;
    // `|`, not `||`: a select without a branch, so that maps vectorise.
    if x.is_infinite() | y.is_infinite() {
        f32::INFINITY
    } else {
        m
    }
}

/// Slope as rise over run (metres per metre): the Sobel gradient divided by
/// `8 * pixel size`, which is Horn's finite difference.
pub fn slope(raster: &Raster) -> Result<Raster> {
    let t = raster.transform();
    let kx = 1.0 / (8.0 * t.pixel_width()) as f32;
    let ky = 1.0 / (8.0 * t.pixel_height()) as f32;
    sobel_with(raster, Response::Scaled(kx, ky))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::raster::GeoTransform;

    #[test]
    fn magnitude_is_hypot_bit_for_bit() {
        let mut state = 0x9e37_79b9_7f4a_7c15u64;
        let mut next = || {
            state ^= state << 13;
            state ^= state >> 7;
            state ^= state << 17;
            state
        };
        let special = [
            0.0,
            -0.0,
            1.0,
            f32::MIN_POSITIVE,
            1e-45,
            f32::MAX,
            f32::INFINITY,
            f32::NEG_INFINITY,
            f32::NAN,
        ];
        let mut pairs: Vec<(f32, f32)> = special
            .iter()
            .flat_map(|&x| special.iter().map(move |&y| (x, y)))
            .collect();
        for k in 0..200_000 {
            let bits = next();
            let (x, y) = if k % 2 == 0 {
                // Any bit pattern: every exponent, subnormals, NaN.
                (
                    f32::from_bits(bits as u32),
                    f32::from_bits((bits >> 32) as u32),
                )
            } else {
                // Gradient-like values.
                (
                    (bits as i32) as f32 * 1e-6,
                    ((bits >> 32) as i32) as f32 * 1e-7,
                )
            };
            pairs.push((x, y));
        }
        for (x, y) in pairs {
            let (want, got) = (x.hypot(y), magnitude(x, y));
            assert!(
                want.to_bits() == got.to_bits() || (want.is_nan() && got.is_nan()),
                "hypot({x:e}, {y:e}) = {want:e}, magnitude {got:e}"
            );
        }
    }

    #[test]
    fn every_response_equals_the_cell_by_cell_kernels() {
        // Each cell's kernels read by reflect-101 indices, as first
        // written; narrow rasters (one and two columns: every cell an edge),
        // rows shorter and longer than a vector, NaN and infinity.
        let mut state = 0x2545_f491_4f6c_dd1du64;
        let mut next = || {
            state ^= state << 13;
            state ^= state >> 7;
            state ^= state << 17;
            state
        };
        let t = GeoTransform::new(0.0, 0.0, 2.0, 0.5).unwrap();
        for (w, h) in [(1, 1), (1, 4), (2, 3), (3, 3), (9, 5), (17, 6)] {
            let r = Raster::from_fn(w, h, t, |_, _| match next() % 50 {
                0 => f32::NAN,
                1 => f32::INFINITY,
                k => (k as f32 - 25.0) * 0.37,
            })
            .unwrap();
            let z = |c: isize, row: isize| r.data()[reflect101(row, h) * w + reflect101(c, w)];
            let (g, m, s) = (
                sobel(&r).unwrap(),
                sobel_magnitude(&r).unwrap(),
                slope(&r).unwrap(),
            );
            let (kx, ky) = (1.0 / 16.0f32, 1.0 / 4.0f32);
            let same = |a: f32, b: f32| a.to_bits() == b.to_bits() || (a.is_nan() && b.is_nan());
            for row in 0..h as isize {
                for c in 0..w as isize {
                    let x = (z(c + 1, row - 1) - z(c - 1, row - 1))
                        + 2.0 * (z(c + 1, row) - z(c - 1, row))
                        + (z(c + 1, row + 1) - z(c - 1, row + 1));
                    let y = (z(c - 1, row + 1) - z(c - 1, row - 1))
                        + 2.0 * (z(c, row + 1) - z(c, row - 1))
                        + (z(c + 1, row + 1) - z(c + 1, row - 1));
                    let (col, rw) = (c as usize, row as usize);
                    // Rasters hold no infinity (it becomes NaN).
                    let held = |v: f32| if v.is_infinite() { f32::NAN } else { v };
                    let want = [
                        held(x),
                        held(y),
                        held(magnitude(x, y)),
                        held(magnitude(x * kx, y * ky)),
                    ];
                    let got = [
                        g.gx.get(col, rw),
                        g.gy.get(col, rw),
                        m.get(col, rw),
                        s.get(col, rw),
                    ];
                    for (k, (&a, &b)) in want.iter().zip(&got).enumerate() {
                        assert!(
                            same(a, b),
                            "{w} x {h} ({c}, {row}) response {k}: {a} against {b}"
                        );
                    }
                }
            }
        }
    }

    #[test]
    fn plane_has_constant_gradient() {
        let t = GeoTransform::with_resolution(2.0).unwrap();
        // z = 0.5 * x_m - 0.25 * y_m with x_m = 2 col, y_m = -2 row (north up).
        let r =
            Raster::from_fn(6, 5, t, |c, row| (1.0 * c as f64 + 0.5 * row as f64) as f32).unwrap();
        let g = sobel(&r).unwrap();
        // Interior: gx = 8 * dz/dcol = 8, gy = 8 * dz/drow = 4.
        assert_eq!(g.gx.get(2, 2), 8.0);
        assert_eq!(g.gy.get(2, 2), 4.0);
        // Reflect-101 at the border cancels the difference, as OpenCV does.
        assert_eq!(g.gx.get(0, 2), 0.0);
        let s = slope(&r).unwrap();
        assert!((s.get(3, 2) - (0.5f32.hypot(0.25))).abs() < 1e-6);
        let m = sobel_magnitude(&r).unwrap();
        assert!((m.get(3, 2) - 80f32.sqrt()).abs() < 1e-5);
    }

    #[test]
    fn nan_spreads_to_its_neighbours_only() {
        let t = GeoTransform::with_resolution(1.0).unwrap();
        let mut r = Raster::filled(7, 7, 1.0, t).unwrap();
        r.set(3, 3, f32::NAN);
        let g = sobel(&r).unwrap();
        assert!(g.gx.get(2, 3).is_nan() && g.gy.get(3, 2).is_nan());
        // The centre column has zero weight in gx.
        assert!(!g.gx.get(3, 3).is_nan());
        assert_eq!(g.gx.get(0, 0), 0.0);
        assert_eq!(g.gx.get(5, 3), 0.0);
    }

    #[test]
    fn reflect101_matches_opencv() {
        assert_eq!(reflect101(-1, 5), 1);
        assert_eq!(reflect101(5, 5), 3);
        assert_eq!(reflect101(-1, 1), 0);
        assert_eq!(reflect101(2, 2), 0);
    }
}
