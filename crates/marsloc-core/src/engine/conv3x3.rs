//! A full 3 x 3 convolution (every input channel to every output channel),
//! stride 1, zero "same" padding, on one channels-first image, with its two
//! gradients: the layer of the dense matcher's branches as training runs it.
//!
//! With the image zero-padded by one cell on each side, output cell
//! `(r, c)` and its tap `(ky, kx)` read padded cell `(r + ky, c + kx)`. In
//! the padded plane's row-major order that is the output's own index
//! `q = r (w + 2) + c` plus the constant `ky (w + 2) + kx`, so each tap is
//! one matrix product of the `cout x cin` tap weights with a shifted view of
//! the padded planes (the output computed on the padded row pitch, whose
//! two extra columns per row are dropped). Nine products give the layer;
//! the input gradient is the same nine products with the weights transposed
//! and the view shifted the other way, the weight gradient nine products of
//! the output gradient with the transposed views. No im2col copy is made.
//!
//! Written here because burn-flex builds a convolution as im2col copies and
//! its input gradient as a transposed convolution with their own copies,
//! which took about two thirds of a dense training step
//! (`perf` on `marsloc train`, 2026-12-18). Every product is one
//! single-threaded [`matmul_strided`] call in a fixed order, so the results
//! do not depend on how a caller spreads images over threads.

use super::kernels::matmul_strided;

/// The shape of one layer on one image.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Conv3x3 {
    /// Input channels.
    pub cin: usize,
    /// Output channels.
    pub cout: usize,
    /// Rows.
    pub h: usize,
    /// Columns.
    pub w: usize,
}

impl Conv3x3 {
    /// The padded row pitch.
    fn pitch(&self) -> usize {
        self.w + 2
    }

    /// Values in one padded plane.
    pub fn padded_plane(&self) -> usize {
        (self.h + 2) * self.pitch()
    }

    /// Output positions on the padded pitch: up to the last real cell.
    fn positions(&self) -> usize {
        self.h * self.pitch() - 2
    }

    /// Where tap `t` (row-major in the 3 x 3 kernel) reads, relative to the
    /// output position.
    fn offset(&self, t: usize) -> usize {
        (t / 3) * self.pitch() + t % 3
    }

    /// Values in a `[cout, cin, 3, 3]` weight.
    pub fn weight_len(&self) -> usize {
        self.cout * self.cin * 9
    }

    fn check(&self, what: &str, got: usize, want: usize) {
        assert!(
            got == want && self.h > 0 && self.w > 0,
            "conv3x3: {what} has {got} values, not {want} ({self:?})"
        );
    }
}

/// `x` (`cin x h x w`) with one cell of zeros around every plane:
/// `cin x (h + 2) x (w + 2)`, the layout the other functions read.
pub fn pad(s: &Conv3x3, x: &[f32]) -> Vec<f32> {
    s.check("the input", x.len(), s.cin * s.h * s.w);
    let (p, pp) = (s.pitch(), s.padded_plane());
    let mut out = vec![0.0f32; s.cin * pp];
    for (plane, src) in out.chunks_mut(pp).zip(x.chunks(s.h * s.w)) {
        for (r, row) in src.chunks(s.w).enumerate() {
            plane[(r + 1) * p + 1..][..s.w].copy_from_slice(row);
        }
    }
    out
}

/// The layer's output `y` (`cout x h x w`, no bias) from the padded input
/// `xp` ([`pad`]) and `weight` (`[cout, cin, 3, 3]`, burn's layout).
pub fn forward(s: &Conv3x3, xp: &[f32], weight: &[f32], y: &mut [f32]) {
    s.check("the padded input", xp.len(), s.cin * s.padded_plane());
    s.check("the weight", weight.len(), s.weight_len());
    s.check("the output", y.len(), s.cout * s.h * s.w);
    let (q, pp) = (s.positions(), s.padded_plane());
    let mut lin = vec![0.0f32; s.cout * q];
    for t in 0..9 {
        // lin[o][q] += sum_i weight[o][i][t] * xp[i][q + offset(t)].
        matmul_strided(
            (s.cout, q, s.cin),
            (&weight[t..], s.cin * 9, 9),
            (&xp[s.offset(t)..], pp, 1),
            (&mut lin, q, 1),
            t > 0,
        );
    }
    for (dst, src) in y.chunks_mut(s.h * s.w).zip(lin.chunks(q)) {
        for (r, row) in dst.chunks_mut(s.w).enumerate() {
            row.copy_from_slice(&src[r * s.pitch()..][..s.w]);
        }
    }
}

/// The gradients of a loss from `gy` (its gradient with respect to the
/// output, `cout x h x w`): with respect to the input into `gx` (`cin x h x
/// w`, overwritten) and with respect to the weight added to `gw` (`[cout,
/// cin, 3, 3]`, accumulated, so a caller sums a batch). `xp` is the padded
/// input ([`pad`]); each gradient is computed only where asked.
pub fn gradients(
    s: &Conv3x3,
    xp: &[f32],
    weight: &[f32],
    gy: &[f32],
    gx: Option<&mut [f32]>,
    gw: Option<&mut [f32]>,
) {
    s.check("the padded input", xp.len(), s.cin * s.padded_plane());
    s.check("the weight", weight.len(), s.weight_len());
    s.check("the output gradient", gy.len(), s.cout * s.h * s.w);
    let (q, pp, p) = (s.positions(), s.padded_plane(), s.pitch());
    // The output gradient on the padded pitch, zero in the dropped columns
    // so that they pass nothing back.
    let mut lin = vec![0.0f32; s.cout * q];
    for (dst, src) in lin.chunks_mut(q).zip(gy.chunks(s.h * s.w)) {
        for (r, row) in src.chunks(s.w).enumerate() {
            dst[r * p..][..s.w].copy_from_slice(row);
        }
    }
    if let Some(gx) = gx {
        s.check("the input gradient", gx.len(), s.cin * s.h * s.w);
        let mut gxp = vec![0.0f32; s.cin * pp];
        for t in 0..9 {
            // gxp[i][q + offset(t)] += sum_o weight[o][i][t] * lin[o][q].
            matmul_strided(
                (s.cin, q, s.cout),
                (&weight[t..], 9, s.cin * 9),
                (&lin, q, 1),
                (&mut gxp[s.offset(t)..], pp, 1),
                true,
            );
        }
        for (dst, src) in gx.chunks_mut(s.h * s.w).zip(gxp.chunks(pp)) {
            for (r, row) in dst.chunks_mut(s.w).enumerate() {
                row.copy_from_slice(&src[(r + 1) * p + 1..][..s.w]);
            }
        }
    }
    if let Some(gw) = gw {
        s.check("the weight gradient", gw.len(), s.weight_len());
        for t in 0..9 {
            // gw[o][i][t] += sum_q lin[o][q] * xp[i][q + offset(t)].
            matmul_strided(
                (s.cout, s.cin, q),
                (&lin, q, 1),
                (&xp[s.offset(t)..], 1, pp),
                (&mut gw[t..], s.cin * 9, 9),
                true,
            );
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{RngExt, SeedableRng};

    fn random(n: usize, seed: u64) -> Vec<f32> {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
        (0..n).map(|_| rng.random_range(-1.0f32..1.0)).collect()
    }

    /// The layer by its definition, in f64.
    fn reference(s: &Conv3x3, x: &[f32], weight: &[f32]) -> Vec<f64> {
        let mut y = vec![0.0f64; s.cout * s.h * s.w];
        for o in 0..s.cout {
            for r in 0..s.h {
                for c in 0..s.w {
                    let mut acc = 0.0f64;
                    for i in 0..s.cin {
                        for t in 0..9 {
                            let (yy, xx) = ((r + t / 3) as isize - 1, (c + t % 3) as isize - 1);
                            if yy < 0 || xx < 0 || yy >= s.h as isize || xx >= s.w as isize {
                                continue;
                            }
                            let v = x[(i * s.h + yy as usize) * s.w + xx as usize];
                            acc += f64::from(weight[(o * s.cin + i) * 9 + t]) * f64::from(v);
                        }
                    }
                    y[(o * s.h + r) * s.w + c] = acc;
                }
            }
        }
        y
    }

    #[test]
    fn the_layer_and_its_gradients_follow_the_definition() {
        for (k, s) in [
            Conv3x3 {
                cin: 3,
                cout: 5,
                h: 7,
                w: 6,
            },
            Conv3x3 {
                cin: 4,
                cout: 2,
                h: 1,
                w: 9,
            },
            Conv3x3 {
                cin: 1,
                cout: 1,
                h: 5,
                w: 1,
            },
        ]
        .into_iter()
        .enumerate()
        {
            let k = k as u64 * 10;
            let x = random(s.cin * s.h * s.w, k + 1);
            let weight = random(s.weight_len(), k + 2);
            let xp = pad(&s, &x);
            let mut y = vec![0.0f32; s.cout * s.h * s.w];
            forward(&s, &xp, &weight, &mut y);
            for (a, b) in y.iter().zip(reference(&s, &x, &weight)) {
                assert!((f64::from(*a) - b).abs() < 1e-5, "{s:?}: {a} {b}");
            }
            // The gradients are the adjoints: <gy, y(x, w)> is linear in
            // each, so its gradient is exactly what a unit step measures.
            let gy = random(y.len(), k + 3);
            let mut gx = vec![7.0f32; x.len()];
            let mut gw = vec![0.5f32; weight.len()];
            gradients(&s, &xp, &weight, &gy, Some(&mut gx), Some(&mut gw));
            let dot = |x: &[f32], w: &[f32]| {
                reference(&s, x, w)
                    .iter()
                    .zip(&gy)
                    .map(|(a, b)| a * f64::from(*b))
                    .sum::<f64>()
            };
            let base = dot(&x, &weight);
            for j in 0..x.len() {
                let mut e = x.clone();
                e[j] += 1.0;
                let want = dot(&e, &weight) - base;
                assert!((f64::from(gx[j]) - want).abs() < 1e-4, "{s:?} x {j}");
            }
            for j in 0..weight.len() {
                let mut e = weight.clone();
                e[j] += 1.0;
                // Accumulated onto the 0.5 already there.
                let want = dot(&x, &e) - base + 0.5;
                assert!((f64::from(gw[j]) - want).abs() < 1e-4, "{s:?} w {j}");
            }
        }
    }

    #[test]
    #[should_panic(expected = "conv3x3: the weight has 8 values")]
    fn a_weight_of_another_shape_is_refused() {
        let s = Conv3x3 {
            cin: 1,
            cout: 1,
            h: 3,
            w: 3,
        };
        let mut y = vec![0.0; 9];
        forward(&s, &pad(&s, &[0.0; 9]), &[0.0; 8], &mut y);
    }
}
