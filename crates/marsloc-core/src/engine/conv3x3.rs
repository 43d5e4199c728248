//! A full 3 x 3 convolution (every input channel to every output channel),
//! zero "same" padding at stride 1 or more ([`Geometry::same`], the rule
//! of TensorFlow and burn), on one channels-first image, with its two
//! gradients: the layers of the dense matcher's branches and the thesis
//! network's stem as training runs them.
//!
//! Each input plane is first laid out zero-padded in polyphase form: at
//! stride `s`, `s x s` sub-planes, sub-plane `(py, px)` holding the padded
//! plane's rows `py, py + s, ...` and columns `px, px + s, ...` (at stride 1
//! the one sub-plane is the padded plane itself). Output cell `(r, c)` and
//! its tap `(ky, kx)` then read sub-plane `(ky % s, kx % s)` at `(r + ky / s,
//! c + kx / s)`: in the sub-plane's row-major order, the output's own index
//! `q = r * pitch + c` plus a constant per tap. So each tap is one matrix
//! product of the `cout x cin` tap weights with a shifted view of the laid
//! out planes (the output computed on the sub-plane's row pitch, whose
//! extra columns per row are dropped). Nine products give the layer; the
//! input gradient is the same nine products with the weights transposed
//! and the view shifted the other way, the weight gradient nine products of
//! the output gradient with the transposed views. No im2col copy is made.
//!
//! Written here because burn-flex builds a convolution as im2col copies and
//! its input gradient as a transposed convolution with their own copies,
//! which took about two thirds of a dense training step
//! (`perf` on `marsloc train`, 2026-12-18). Every product is one
//! single-threaded [`matmul_strided`] call in a fixed order, so the results
//! do not depend on how a caller spreads images over threads.

use super::kernels::{Geometry, matmul_strided};
use super::planar::Phases;

/// The shape of one layer on one image.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Conv3x3 {
    /// Input channels.
    pub cin: usize,
    /// Output channels.
    pub cout: usize,
    /// Input rows.
    pub h: usize,
    /// Input columns.
    pub w: usize,
    /// Stride (1 or more), in both directions.
    pub stride: usize,
}

impl Conv3x3 {
    /// The padding and output size ("same").
    pub fn geometry(&self) -> Geometry {
        Geometry::same(self.h, self.w, self.stride)
    }

    /// The polyphase layout of one input plane (the depthwise kernels' own).
    fn phases(&self) -> Phases {
        Phases::new(&self.geometry())
    }

    /// Values in one laid out plane (all its sub-planes).
    pub fn padded_plane(&self) -> usize {
        self.phases().len()
    }

    /// Values in one output plane.
    pub fn out_plane(&self) -> usize {
        let g = self.geometry();
        g.oh * g.ow
    }

    /// Values in a `[cout, cin, 3, 3]` weight.
    pub fn weight_len(&self) -> usize {
        self.cout * self.cin * 9
    }

    fn check(&self, what: &str, got: usize, want: usize) {
        assert!(
            got == want && self.h > 0 && self.w > 0 && self.stride > 0,
            "conv3x3: {what} has {got} values, not {want} ({self:?})"
        );
    }
}

/// `x` (`cin x h x w`) laid out zero-padded in polyphase form, plane by
/// plane (`cin x padded_plane`): the layout the other functions read.
pub fn pad(s: &Conv3x3, x: &[f32]) -> Vec<f32> {
    s.check("the input", x.len(), s.cin * s.h * s.w);
    let (g, ph) = (s.geometry(), s.phases());
    let mut out = vec![0.0f32; s.cin * ph.len()];
    for (plane, src) in out.chunks_mut(ph.len()).zip(x.chunks(s.h * s.w)) {
        ph.split_into(&g, src, plane);
    }
    out
}

/// The layer's output `y` (`cout x oh x ow`, no bias) from the laid out
/// input `xp` ([`pad`]) and `weight` (`[cout, cin, 3, 3]`, burn's layout).
pub fn forward(s: &Conv3x3, xp: &[f32], weight: &[f32], y: &mut [f32]) {
    s.check("the padded input", xp.len(), s.cin * s.padded_plane());
    s.check("the weight", weight.len(), s.weight_len());
    s.check("the output", y.len(), s.cout * s.out_plane());
    let (g, ph) = (s.geometry(), s.phases());
    // Output positions on the laid out pitch, up to the last real cell.
    let (q, pp, ow) = (ph.walk(&g), ph.len(), g.ow);
    let mut lin = vec![0.0f32; s.cout * q];
    for t in 0..9 {
        // lin[o][q] += sum_i weight[o][i][t] * xp[i][q + tap(t)].
        matmul_strided(
            (s.cout, q, s.cin),
            (&weight[t..], s.cin * 9, 9),
            (&xp[ph.tap(t)..], pp, 1),
            (&mut lin, q, 1),
            t > 0,
        );
    }
    for (dst, src) in y.chunks_mut(s.out_plane()).zip(lin.chunks(q)) {
        for (r, row) in dst.chunks_mut(ow).enumerate() {
            row.copy_from_slice(&src[r * ph.pitch()..][..ow]);
        }
    }
}

/// The gradients of a loss from `gy` (its gradient with respect to the
/// output, `cout x oh x ow`): with respect to the input into `gx` (`cin x
/// h x w`, overwritten) and with respect to the weight added to `gw`
/// (`[cout, cin, 3, 3]`, accumulated, so a caller sums a batch). `xp` is
/// the laid out input ([`pad`]); each gradient is computed only where
/// asked.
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
    s.check("the output gradient", gy.len(), s.cout * s.out_plane());
    let (g, ph) = (s.geometry(), s.phases());
    let (q, pp, p, ow) = (ph.walk(&g), ph.len(), ph.pitch(), g.ow);
    // The output gradient on the laid out pitch, zero in the dropped
    // columns so that they pass nothing back.
    let mut lin = vec![0.0f32; s.cout * q];
    for (dst, src) in lin.chunks_mut(q).zip(gy.chunks(s.out_plane())) {
        for (r, row) in src.chunks(ow).enumerate() {
            dst[r * p..][..ow].copy_from_slice(row);
        }
    }
    if let Some(gx) = gx {
        s.check("the input gradient", gx.len(), s.cin * s.h * s.w);
        let mut gxp = vec![0.0f32; s.cin * pp];
        for t in 0..9 {
            // gxp[i][q + tap(t)] += sum_o weight[o][i][t] * lin[o][q].
            matmul_strided(
                (s.cin, q, s.cout),
                (&weight[t..], 9, s.cin * 9),
                (&lin, q, 1),
                (&mut gxp[ph.tap(t)..], pp, 1),
                true,
            );
        }
        // Each input cell takes its laid out gradient (0 where no tap reads it).
        for (dst, src) in gx.chunks_mut(s.h * s.w).zip(gxp.chunks(pp)) {
            ph.gather(&g, src, dst);
        }
    }
    if let Some(gw) = gw {
        s.check("the weight gradient", gw.len(), s.weight_len());
        for t in 0..9 {
            // gw[o][i][t] += sum_q lin[o][q] * xp[i][q + tap(t)].
            matmul_strided(
                (s.cout, s.cin, q),
                (&lin, q, 1),
                (&xp[ph.tap(t)..], 1, pp),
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

    /// The layer by its definition, in f64: output `(r, c)`'s tap `(ky,
    /// kx)` reads input `(r s + ky - top, c s + kx - left)`.
    fn reference(s: &Conv3x3, x: &[f32], weight: &[f32]) -> Vec<f64> {
        let g = s.geometry();
        let mut y = vec![0.0f64; s.cout * s.out_plane()];
        for o in 0..s.cout {
            for r in 0..g.oh {
                for c in 0..g.ow {
                    let mut acc = 0.0f64;
                    for i in 0..s.cin {
                        for t in 0..9 {
                            let yy = (r * s.stride + t / 3) as isize - g.top as isize;
                            let xx = (c * s.stride + t % 3) as isize - g.left as isize;
                            if yy < 0 || xx < 0 || yy >= s.h as isize || xx >= s.w as isize {
                                continue;
                            }
                            let v = x[(i * s.h + yy as usize) * s.w + xx as usize];
                            acc += f64::from(weight[(o * s.cin + i) * 9 + t]) * f64::from(v);
                        }
                    }
                    y[(o * g.oh + r) * g.ow + c] = acc;
                }
            }
        }
        y
    }

    /// At strides 1, 2 and 3, on maps of odd and even sizes, one of them
    /// narrower than the kernel.
    #[test]
    fn the_layer_and_its_gradients_follow_the_definition() {
        let shapes = [
            (3, 5, 7, 6),
            (4, 2, 1, 9),
            (1, 1, 5, 1),
            (3, 4, 8, 8),
            (2, 3, 6, 5),
        ];
        let cases = shapes.iter().flat_map(|&(cin, cout, h, w)| {
            [1, 2, 3].map(|stride| Conv3x3 {
                cin,
                cout,
                h,
                w,
                stride,
            })
        });
        for (k, s) in cases.enumerate() {
            let k = k as u64 * 10;
            let x = random(s.cin * s.h * s.w, k + 1);
            let weight = random(s.weight_len(), k + 2);
            let xp = pad(&s, &x);
            let mut y = vec![0.0f32; s.cout * s.out_plane()];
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
            stride: 1,
        };
        let mut y = vec![0.0; 9];
        forward(&s, &pad(&s, &[0.0; 9]), &[0.0; 8], &mut y);
    }
}
