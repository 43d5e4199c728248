//! Local-map distortion: smooth simplex noise and a small perspective warp.
//!
//! A rover's map is never the orbital map. The thesis adds imgaug simplex
//! noise scaled to 0.2 m (smooth, so it adds no unnatural pixel-to-pixel
//! gradients) and a small random perspective transform. Noise comes from the
//! `noise` crate's simplex generator, evaluated once into a [`NoiseTexture`]
//! on a lattice at a third of the feature size; each patch reads a randomly
//! offset region of it, interpolated bilinearly (the noise is smooth at that
//! scale), so making a patch's noise costs a few microseconds.

use noise::{NoiseFn, Simplex};
use rand_distr::{Distribution, StandardNormal};

/// A precomputed tile of smooth simplex noise in [0, 1], sampled on a
/// lattice at a third of the feature size. Patches read it at random lattice
/// offsets and interpolate bilinearly, so a patch costs no noise evaluation
/// at all; a 1024 x 1024 lattice holds about a million distinct patches'
/// worth of noise.
#[derive(Debug, Clone)]
pub struct NoiseTexture {
    size: usize,
    spacing_cells: f64,
    data: Vec<f32>,
}

impl NoiseTexture {
    /// Lattice points per side.
    pub const SIZE: usize = 1024;

    /// Noise with features of `feature_m` metres for cells `resolution_m` wide.
    pub fn new(feature_m: f64, resolution_m: f64, seed: u32) -> Self {
        let spacing_cells = (feature_m / resolution_m / 3.0).max(1.0);
        let step = spacing_cells * resolution_m / feature_m.max(1e-12);
        let noise = Simplex::new(seed);
        let size = Self::SIZE;
        let mut data = Vec::with_capacity(size * size);
        for j in 0..size {
            for i in 0..size {
                let v = noise.get([i as f64 * step, j as f64 * step]);
                data.push(((v + 1.0) * 0.5) as f32);
            }
        }
        Self {
            size,
            spacing_cells,
            data,
        }
    }

    /// Adds noise scaled to `[0, amplitude_m]` to a `w x h` patch, read from
    /// the tile at lattice offset `offset` (wrapped into the tile).
    pub fn add_to(
        &self,
        z: &mut [f32],
        w: usize,
        h: usize,
        amplitude_m: f64,
        offset: (usize, usize),
    ) {
        if amplitude_m == 0.0 {
            return;
        }
        let inv = 1.0 / self.spacing_cells;
        let lw = (w as f64 * inv).ceil() as usize + 2;
        let lh = (h as f64 * inv).ceil() as usize + 2;
        let ox = offset.0 % (self.size - lw);
        let oy = offset.1 % (self.size - lh);
        let amp = amplitude_m as f32;
        let cols: Vec<(usize, f32)> = (0..w)
            .map(|c| {
                let fx = c as f64 * inv;
                (ox + fx as usize, (fx - fx.floor()) as f32)
            })
            .collect();
        for (r, out) in z.chunks_exact_mut(w).enumerate().take(h) {
            let fy = r as f64 * inv;
            let y0 = oy + fy as usize;
            let ty = (fy - fy.floor()) as f32;
            let row0 = &self.data[y0 * self.size..(y0 + 1) * self.size];
            let row1 = &self.data[(y0 + 1) * self.size..(y0 + 2) * self.size];
            for (v, &(x0, tx)) in out.iter_mut().zip(&cols) {
                let top = row0[x0] + (row0[x0 + 1] - row0[x0]) * tx;
                let bottom = row1[x0] + (row1[x0 + 1] - row1[x0]) * tx;
                *v += (top + (bottom - top) * ty) * amp;
            }
        }
    }
}

/// A 3 x 3 homography, row-major, mapping output pixel positions to input ones.
pub type Homography = [f64; 9];

/// Solves the homography taking the four `src` points to `dst`
/// (direct linear transform with h33 = 1, Gaussian elimination).
pub fn homography(src: [(f64, f64); 4], dst: [(f64, f64); 4]) -> Option<Homography> {
    let mut a = [[0.0f64; 9]; 8];
    for k in 0..4 {
        let (x, y) = src[k];
        let (u, v) = dst[k];
        a[2 * k] = [x, y, 1.0, 0.0, 0.0, 0.0, -u * x, -u * y, u];
        a[2 * k + 1] = [0.0, 0.0, 0.0, x, y, 1.0, -v * x, -v * y, v];
    }
    for col in 0..8 {
        let pivot = (col..8).max_by(|&i, &j| a[i][col].abs().total_cmp(&a[j][col].abs()))?;
        if a[pivot][col].abs() < 1e-12 {
            return None;
        }
        a.swap(col, pivot);
        let pivot_row = a[col];
        for (r, row) in a.iter_mut().enumerate() {
            if r != col {
                let f = row[col] / pivot_row[col];
                for (v, p) in row.iter_mut().zip(&pivot_row).skip(col) {
                    *v -= f * p;
                }
            }
        }
    }
    let mut h = [0.0; 9];
    for i in 0..8 {
        h[i] = a[i][8] / a[i][i];
    }
    h[8] = 1.0;
    Some(h)
}

/// Where homography `h` takes the point `(x, y)`.
pub fn apply_homography(h: &Homography, (x, y): (f64, f64)) -> (f64, f64) {
    let d = h[6] * x + h[7] * y + h[8];
    (
        (h[0] * x + h[1] * y + h[2]) / d,
        (h[3] * x + h[4] * y + h[5]) / d,
    )
}

/// A random perspective warp in the manner of imgaug's `PerspectiveTransform`:
/// each corner moves by a normal offset of `scale` times the patch size.
///
/// The warp then keeps the patch's centre where it was. A local map is
/// built around the rover, which sits at its centre, so a mapping error
/// distorts the terrain around the rover and does not move the rover within
/// its own map. imgaug's warp moves the centre too (by about `scale / 2`
/// of the patch, per axis, one standard deviation), which would put an error
/// in the truth itself: a perfect matcher would be called several metres
/// off under strong warps.
pub fn random_perspective(
    rng: &mut impl rand::Rng,
    w: usize,
    h: usize,
    scale: f64,
) -> Option<Homography> {
    if scale <= 0.0 {
        return None;
    }
    let (fw, fh) = ((w - 1) as f64, (h - 1) as f64);
    let corners = [(0.0, 0.0), (fw, 0.0), (fw, fh), (0.0, fh)];
    let mut moved = corners;
    for c in &mut moved {
        let nx: f64 = StandardNormal.sample(rng);
        let ny: f64 = StandardNormal.sample(rng);
        c.0 += nx * scale * fw;
        c.1 += ny * scale * fh;
    }
    // Output corners `corners` read the input at the displaced corners.
    let free = homography(corners, moved)?;
    // Translating every displaced corner by the centre's displacement composes
    // the warp with that translation, so the centre then maps to itself.
    let centre = (fw / 2.0, fh / 2.0);
    let (cx, cy) = apply_homography(&free, centre);
    for c in &mut moved {
        c.0 += centre.0 - cx;
        c.1 += centre.1 - cy;
    }
    homography(corners, moved)
}

/// Resamples `src` (`w x h`) through `hmg` bilinearly into `dst`; cells that
/// map outside `src` take the nearest edge value, as a warp of a larger map
/// would have data there.
pub fn warp(src: &[f32], dst: &mut [f32], w: usize, h: usize, hmg: &Homography) {
    let hm = hmg.map(|v| v as f32);
    // Clamping just inside the last cell keeps x0 + 1 and y0 + 1 in range.
    let (maxx, maxy) = ((w - 1) as f32 - 1e-3, (h - 1) as f32 - 1e-3);
    if w < 2 || h < 2 {
        dst.copy_from_slice(src);
        return;
    }
    for r in 0..h {
        let y = r as f32;
        // Numerators and denominator are linear along a row.
        let (mut nx, mut ny, mut den) = (hm[1] * y + hm[2], hm[4] * y + hm[5], hm[7] * y + hm[8]);
        for c in 0..w {
            let inv = 1.0 / den;
            let sx = (nx * inv).clamp(0.0, maxx);
            let sy = (ny * inv).clamp(0.0, maxy);
            nx += hm[0];
            ny += hm[3];
            den += hm[6];
            let (x0, y0) = (sx as usize, sy as usize);
            let (tx, ty) = (sx - x0 as f32, sy - y0 as f32);
            let k = y0 * w + x0;
            let (a, b) = (src[k], src[k + 1]);
            let (cc, d) = (src[k + w], src[k + w + 1]);
            let top = a + (b - a) * tx;
            let bottom = cc + (d - cc) * tx;
            dst[r * w + c] = top + (bottom - top) * ty;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;

    #[test]
    fn noise_is_bounded_and_smooth() {
        let tex = NoiseTexture::new(8.0, 1.0, 0);
        let mut z = vec![0.0f32; 80 * 80];
        tex.add_to(&mut z, 80, 80, 0.2, (13, 7));
        assert!(z.iter().all(|&v| (0.0..=0.2 + 1e-6).contains(&v)));
        let spread =
            z.iter().cloned().fold(f32::MIN, f32::max) - z.iter().cloned().fold(f32::MAX, f32::min);
        assert!(spread > 0.05, "noise too flat: {spread}");
        // Neighbouring cells differ by much less than the amplitude.
        let worst = z
            .chunks(80)
            .flat_map(|row| row.windows(2).map(|p| (p[1] - p[0]).abs()))
            .fold(0.0f32, f32::max);
        assert!(worst < 0.06, "noise not smooth: {worst}");
        // Another offset gives other noise.
        let mut other = vec![0.0f32; 80 * 80];
        tex.add_to(&mut other, 80, 80, 0.2, (500, 300));
        assert_ne!(z, other);
    }

    #[test]
    fn homography_maps_the_corners() {
        let src = [(0.0, 0.0), (10.0, 0.0), (10.0, 10.0), (0.0, 10.0)];
        let dst = [(1.0, 0.5), (9.0, -0.2), (10.5, 10.0), (-0.3, 9.0)];
        let h = homography(src, dst).unwrap();
        for k in 0..4 {
            let (u, v) = apply_homography(&h, src[k]);
            assert!((u - dst[k].0).abs() < 1e-9 && (v - dst[k].1).abs() < 1e-9);
        }
    }

    #[test]
    fn random_warps_keep_the_rover_at_the_centre_and_still_distort() {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(3);
        let w = 80;
        let centre = (39.5, 39.5);
        let mut corner_moves = 0.0f64;
        for _ in 0..50 {
            let h = random_perspective(&mut rng, w, w, 0.03).unwrap();
            let (u, v) = apply_homography(&h, centre);
            assert!((u - centre.0).abs() < 1e-9 && (v - centre.1).abs() < 1e-9);
            let (u, v) = apply_homography(&h, (0.0, 0.0));
            corner_moves = corner_moves.max(u.hypot(v));
        }
        // The terrain around the rover is still warped (0.03 of 79 cells
        // is 2.4 cells per axis, one standard deviation).
        assert!(corner_moves > 2.0, "{corner_moves}");
    }

    #[test]
    fn identity_warp_copies_and_small_warps_stay_close() {
        let w = 20;
        let src: Vec<f32> = (0..w * w).map(|i| (i % w) as f32 * 0.5).collect();
        let mut dst = vec![0.0; w * w];
        let id = [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0];
        warp(&src, &mut dst, w, w, &id);
        // Exact but for the last row and column, clamped 1e-3 cells inside.
        let worst = src
            .iter()
            .zip(&dst)
            .map(|(a, b)| (a - b).abs())
            .fold(0.0f32, f32::max);
        assert!(worst < 1e-3, "{worst}");
        assert_eq!(
            src[..w * (w - 1)]
                .iter()
                .zip(&dst)
                .filter(|(a, b)| a != b)
                .count(),
            w - 1
        );
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(1);
        let h = random_perspective(&mut rng, w, w, 0.01).unwrap();
        warp(&src, &mut dst, w, w, &h);
        let worst = src
            .iter()
            .zip(&dst)
            .map(|(a, b)| (a - b).abs())
            .fold(0.0f32, f32::max);
        assert!(worst > 0.0 && worst < 1.0, "{worst}");
    }
}
