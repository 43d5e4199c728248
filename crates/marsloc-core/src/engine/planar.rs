//! Depthwise 3 x 3 convolution and training-mode batch normalisation (with
//! ReLU6 fused) on one channel plane (row-major `h x w`, the layout of a
//! channels-first training tensor), with their gradients.
//!
//! Training (`marsloc-nn`) runs the network on channels-first tensors, where
//! each (image, channel) plane of a depthwise layer is independent: these
//! kernels do one plane, and the caller spreads planes over threads. The
//! padding is the engine's "same" rule ([`Geometry::same`]), so the trained
//! layer and the onboard one agree by construction.
//!
//! Written here because the generic framework path is slow for these
//! shapes: burn computes a grouped convolution's weight gradient one group
//! at a time, through a transposed copy of the input per group, and batch
//! statistics through transposed copies of the activation and of its
//! gradient (`../shared/notes/burn-on-cpu.md`). Each kernel walks a tap's rows as one
//! contiguous run of columns, which the compiler vectorises: at stride 2
//! the plane is first split into its even and then its odd columns, row by
//! row ([`split_columns`]), so that a tap's every other column is one run
//! there too. Every output value is computed by one loop in a
//! fixed order, so results do not depend on the thread count. Each kernel
//! is compiled twice, portable and for AVX2 + FMA, and picks one at run
//! time (`multiversion!`): a portable x86-64 build otherwise gets only
//! SSE2. Rust never contracts `a * b + c` into an FMA on its own, so both
//! builds compute bit-identical results.

use super::kernels::Geometry;
use std::ops::Range;

/// Defines `pub fn $name` from a body written once, compiled portable and
/// for AVX2 + FMA, the latter chosen at run time where the CPU has them.
macro_rules! multiversion {
    ($(#[$meta:meta])* pub fn $name:ident($($arg:ident: $ty:ty),* $(,)?) $body:block) => {
        $(#[$meta])*
        pub fn $name($($arg: $ty),*) {
            #[inline(always)]
            fn imp($($arg: $ty),*) $body
            #[cfg(target_arch = "x86_64")]
            if super::kernels::has_avx2_fma() {
                #[target_feature(enable = "avx2,fma")]
                fn avx2($($arg: $ty),*) {
                    imp($($arg),*)
                }
                // SAFETY: the CPU supports AVX2 and FMA (checked just
                // above), which is all `target_feature` requires; the body
                // is safe code.
                unsafe { avx2($($arg),*) };
                return;
            }
            imp($($arg),*)
        }
    };
}

/// The output positions (along one axis) whose tap `t` reads inside the
/// `n`-long input: those `o < out` with `0 <= o * stride + t - pad < n`.
#[inline(always)]
fn valid(t: usize, stride: usize, pad: usize, n: usize, out: usize) -> Range<usize> {
    let first = pad.saturating_sub(t).div_ceil(stride);
    let last = match (n + pad).checked_sub(t + 1) {
        Some(hi) => (hi / stride + 1).min(out),
        None => 0,
    };
    first..last.max(first)
}

/// The input index of output `o`, tap `t` (callers keep `o` in [`valid`]).
#[inline(always)]
fn src(o: usize, t: usize, stride: usize, pad: usize) -> usize {
    o * stride + t - pad
}

/// Calls `f(iy, oy, x0, cols, kv)` for every tap of the 3 x 3 kernel `k`
/// and output row `oy` whose tap reads inside the map: the tap reads input
/// row `iy` from column `x0` (every `g.stride`-th column) for the output
/// columns `cols`, with weight `kv`.
#[inline(always)]
fn for_each_tap(
    g: &Geometry,
    k: &[f32; 9],
    mut f: impl FnMut(usize, usize, usize, Range<usize>, f32),
) {
    for ky in 0..3 {
        for oy in valid(ky, g.stride, g.top, g.h, g.oh) {
            let iy = src(oy, ky, g.stride, g.top);
            for kx in 0..3 {
                let cols = valid(kx, g.stride, g.left, g.w, g.ow);
                if !cols.is_empty() {
                    let x0 = src(cols.start, kx, g.stride, g.left);
                    f(iy, oy, x0, cols, k[ky * 3 + kx]);
                }
            }
        }
    }
}

/// The index of column `c` in a `w`-wide row split into its even columns,
/// then its odd ones.
#[inline(always)]
fn split_index(c: usize, w: usize) -> usize {
    if c.is_multiple_of(2) {
        c / 2
    } else {
        w.div_ceil(2) + c / 2
    }
}

/// `x` (`h x w`) with each row's even columns first, then its odd ones
/// ([`split_index`]): the columns a stride-2 tap reads, `x0, x0 + 2, ...`,
/// are then one contiguous run from `split_index(x0)`.
#[inline(always)]
fn split_columns(x: &[f32], h: usize, w: usize) -> Vec<f32> {
    let mut out = Vec::with_capacity(h * w);
    for row in x[..h * w].chunks_exact(w) {
        out.extend(row.iter().step_by(2));
        out.extend(row.iter().skip(1).step_by(2));
    }
    out
}

/// The plane a tap walk reads contiguously, and where in a row the run of
/// a tap starting at column `x0` begins: `x` itself at stride 1, its
/// [`split_columns`] at stride 2. Other strides have no contiguous form and
/// walk `x` with `step_by`.
struct Runs<'a> {
    plane: std::borrow::Cow<'a, [f32]>,
    split: bool,
    w: usize,
}

impl<'a> Runs<'a> {
    #[inline(always)]
    fn new(g: &Geometry, x: &'a [f32]) -> Self {
        let split = g.stride == 2;
        let plane = if split {
            std::borrow::Cow::Owned(split_columns(x, g.h, g.w))
        } else {
            std::borrow::Cow::Borrowed(&x[..g.h * g.w])
        };
        Self {
            plane,
            split,
            w: g.w,
        }
    }

    /// The run of row `iy` that starts at column `x0`: at strides 1 and 2
    /// its consecutive values are the tap's consecutive columns; at other
    /// strides every `stride`-th value is.
    #[inline(always)]
    fn row(&self, iy: usize, x0: usize) -> &[f32] {
        let start = if self.split {
            split_index(x0, self.w)
        } else {
            x0
        };
        &self.plane[iy * self.w + start..(iy + 1) * self.w]
    }
}

multiversion! {
/// `out = x (*) k` on one plane: `x` is `g.h x g.w`, `out` is `g.oh x g.ow`
/// (overwritten), `k` is the 3 x 3 kernel, row-major.
pub fn depthwise_plane(g: &Geometry, x: &[f32], k: &[f32; 9], out: &mut [f32]) {
    assert!(x.len() >= g.h * g.w && out.len() >= g.oh * g.ow);
    out[..g.oh * g.ow].fill(0.0);
    let runs = Runs::new(g, x);
    let contiguous = g.stride <= 2;
    for_each_tap(g, k, |iy, oy, x0, cols, kv| {
        let (xs, o) = (runs.row(iy, x0), &mut out[oy * g.ow..][cols]);
        // A plain zip vectorises; `step_by` does not.
        if contiguous {
            o.iter_mut().zip(xs).for_each(|(o, &xv)| *o += kv * xv);
        } else {
            o.iter_mut().zip(xs.iter().step_by(g.stride)).for_each(|(o, &xv)| *o += kv * xv);
        }
    });
}
}

multiversion! {
/// The input gradient of [`depthwise_plane`]: `gx` (`g.h x g.w`,
/// overwritten) from the output gradient `gout` (`g.oh x g.ow`).
pub fn depthwise_plane_x_grad(g: &Geometry, k: &[f32; 9], gout: &[f32], gx: &mut [f32]) {
    assert!(gout.len() >= g.oh * g.ow && gx.len() >= g.h * g.w);
    let n = g.h * g.w;
    if g.stride == 2 {
        // Summed on the split columns, where each tap is one run, then put back in place.
        let mut split = vec![0.0f32; n];
        for_each_tap(g, k, |iy, oy, x0, cols, kv| {
            let start = iy * g.w + split_index(x0, g.w);
            let (xs, gr) = (&mut split[start..(iy + 1) * g.w], &gout[oy * g.ow..][cols]);
            xs.iter_mut().zip(gr).for_each(|(xv, &gv)| *xv += kv * gv);
        });
        for (dst, row) in gx[..n].chunks_exact_mut(g.w).zip(split.chunks_exact(g.w)) {
            let (e, o) = row.split_at(g.w.div_ceil(2));
            dst.iter_mut().step_by(2).zip(e).for_each(|(d, &v)| *d = v);
            dst.iter_mut().skip(1).step_by(2).zip(o).for_each(|(d, &v)| *d = v);
        }
        return;
    }
    gx[..n].fill(0.0);
    for_each_tap(g, k, |iy, oy, x0, cols, kv| {
        let (xs, gr) = (&mut gx[iy * g.w + x0..(iy + 1) * g.w], &gout[oy * g.ow..][cols]);
        if g.stride == 1 {
            xs.iter_mut().zip(gr).for_each(|(xv, &gv)| *xv += kv * gv);
        } else {
            xs.iter_mut().step_by(g.stride).zip(gr).for_each(|(xv, &gv)| *xv += kv * gv);
        }
    });
}
}

multiversion! {
/// The kernel gradient of [`depthwise_plane`] for one plane, added to
/// `acc` (row-major 3 x 3): `acc[t] += sum over outputs of gout * x at tap t`.
pub fn depthwise_plane_w_grad(g: &Geometry, x: &[f32], gout: &[f32], acc: &mut [f32; 9]) {
    assert!(x.len() >= g.h * g.w && gout.len() >= g.oh * g.ow);
    let runs = Runs::new(g, x);
    let contiguous = g.stride <= 2;
    for ky in 0..3 {
        for kx in 0..3 {
            let cols = valid(kx, g.stride, g.left, g.w, g.ow);
            if cols.is_empty() {
                continue;
            }
            let x0 = src(cols.start, kx, g.stride, g.left);
            let mut sum = 0.0f32;
            for oy in valid(ky, g.stride, g.top, g.h, g.oh) {
                let xrow = runs.row(src(oy, ky, g.stride, g.top), x0);
                let gr = &gout[oy * g.ow..][cols.clone()];
                sum += if contiguous {
                    dot(gr, xrow)
                } else {
                    gr.iter()
                        .zip(xrow.iter().step_by(g.stride))
                        .map(|(a, b)| a * b)
                        .sum::<f32>()
                };
            }
            acc[ky * 3 + kx] += sum;
        }
    }
}
}

/// A dot product in eight independent partial sums, so the compiler can
/// keep them in one vector register (a single running sum is a serial chain).
#[inline(always)]
fn dot(a: &[f32], b: &[f32]) -> f32 {
    let n = a.len().min(b.len());
    let (a, b) = (&a[..n], &b[..n]);
    let mut lanes = [0.0f32; 8];
    let (ac, ar) = a.as_chunks::<8>();
    let (bc, br) = b.as_chunks::<8>();
    for (x, y) in ac.iter().zip(bc) {
        for i in 0..8 {
            lanes[i] += x[i] * y[i];
        }
    }
    let tail: f32 = ar.iter().zip(br).map(|(x, y)| x * y).sum();
    lanes.iter().sum::<f32>() + tail
}

/// One channel's training-mode batch norm: its batch statistics and
/// affine parameters, and whether ReLU6 follows.
#[derive(Debug, Clone, Copy)]
pub struct ChannelNorm {
    /// Mean over the batch and the plane.
    pub mean: f32,
    /// `1 / sqrt(variance + epsilon)`.
    pub inv_std: f32,
    /// Scale.
    pub gamma: f32,
    /// Shift.
    pub beta: f32,
    /// Whether the output is clamped to [0, 6] (ReLU6 fused).
    pub relu6: bool,
}

impl ChannelNorm {
    /// The normalisation as `x * scale + shift`, the one form the forward
    /// pass and the activation's gate both evaluate.
    #[inline(always)]
    fn affine(&self) -> (f32, f32) {
        let scale = self.inv_std * self.gamma;
        (scale, self.beta - self.mean * scale)
    }

    /// The activation's gradient at input `x` as a multiplier, 0 or 1:
    /// ReLU6 passes it strictly inside (0, 6) of the normalised value,
    /// no activation everywhere. A multiply, not a branch, so the loops
    /// that use it vectorise.
    #[inline(always)]
    fn gate(&self) -> impl Fn(f32) -> f32 {
        let (scale, shift) = self.affine();
        let (lo, hi) = if self.relu6 {
            (0.0, 6.0)
        } else {
            (f32::NEG_INFINITY, f32::INFINITY)
        };
        move |x| {
            let p = x * scale + shift;
            ((p > lo) & (p < hi)) as u8 as f32
        }
    }
}

/// Mean and biased variance of one channel over its planes (two passes;
/// each plane is summed in eight f32 lanes, the planes in f64, so a large
/// batch loses nothing to rounding).
pub fn channel_moments<'a>(planes: impl Iterator<Item = &'a [f32]> + Clone) -> (f32, f32) {
    let (mut sum, mut count) = (0.0f64, 0usize);
    for p in planes.clone() {
        sum += lanes(p, |v| v) as f64;
        count += p.len();
    }
    let mean = (sum / count.max(1) as f64) as f32;
    let sq: f64 = planes
        .map(|p| lanes(p, |v| (v - mean) * (v - mean)) as f64)
        .sum();
    (mean, (sq / count.max(1) as f64) as f32)
}

/// The sum of `f` over `x` in eight independent partial sums (vectorisable).
#[inline(always)]
fn lanes(x: &[f32], f: impl Fn(f32) -> f32) -> f32 {
    let mut acc = [0.0f32; 8];
    let (chunks, rest) = x.as_chunks::<8>();
    let tail: f32 = rest.iter().map(|&v| f(v)).sum();
    for c in chunks {
        for i in 0..8 {
            acc[i] += f(c[i]);
        }
    }
    acc.iter().sum::<f32>() + tail
}

multiversion! {
/// Batch norm (then ReLU6 if `n.relu6`) of one plane into `out`.
pub fn batch_norm_plane(n: &ChannelNorm, x: &[f32], out: &mut [f32]) {
    let (scale, shift) = n.affine();
    for (o, &v) in out.iter_mut().zip(x) {
        let p = v * scale + shift;
        *o = if n.relu6 { p.clamp(0.0, 6.0) } else { p };
    }
}
}

multiversion! {
/// Adds one plane's share of the parameter gradients of [`batch_norm_plane`]
/// to `acc`: `acc[0] += sum of g` (beta's gradient) and `acc[1] += sum of
/// g * x_hat` (gamma's), where `g` is the output gradient passed by the
/// activation and `x_hat` the normalised input. The plane is summed in
/// eight f32 lanes without branches (the activation's mask is a select).
pub fn batch_norm_plane_sums(n: &ChannelNorm, x: &[f32], gout: &[f32], acc: &mut [f64; 2]) {
    let len = x.len().min(gout.len());
    let (x, gout) = (&x[..len], &gout[..len]);
    let gate = n.gate();
    let passed = |v: f32, g: f32| g * gate(v);
    let (mut sg, mut sgd) = ([0.0f32; 8], [0.0f32; 8]);
    let ((xc, xr), (gc, gr)) = (x.as_chunks::<8>(), gout.as_chunks::<8>());
    let (mut tg, mut tgd) = (0.0f32, 0.0f32);
    for (&v, &g) in xr.iter().zip(gr) {
        let g = passed(v, g);
        tg += g;
        tgd += g * (v - n.mean);
    }
    for (xv, gv) in xc.iter().zip(gc) {
        for i in 0..8 {
            let g = passed(xv[i], gv[i]);
            sg[i] += g;
            sgd[i] += g * (xv[i] - n.mean);
        }
    }
    acc[0] += (sg.iter().sum::<f32>() + tg) as f64;
    acc[1] += ((sgd.iter().sum::<f32>() + tgd) * n.inv_std) as f64;
}
}

multiversion! {
/// The input gradient of [`batch_norm_plane`] on one plane, from the
/// channel's sums ([`batch_norm_plane_sums`] over all its planes) and its
/// number of values `count`: `gx = gamma inv_std (g - (sum g + x_hat sum g
/// x_hat) / count)`.
pub fn batch_norm_plane_x_grad(
    n: &ChannelNorm,
    sums: &[f64; 2],
    count: usize,
    x: &[f32],
    gout: &[f32],
    gx: &mut [f32],
) {
    let k = n.gamma * n.inv_std;
    let gate = n.gate();
    let (mg, mgx) = (
        (sums[0] / count as f64) as f32,
        (sums[1] / count as f64) as f32,
    );
    for ((o, &v), &g) in gx.iter_mut().zip(x).zip(gout) {
        let g = g * gate(v);
        let xhat = (v - n.mean) * n.inv_std;
        *o = k * (g - mg - xhat * mgx);
    }
}
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The direct definition: out[oy][ox] = sum of k[ky][kx] x[iy][ix] over
    /// taps inside the map, at iy = oy * s + ky - top.
    fn direct(g: &Geometry, x: &[f32], k: &[f32; 9]) -> Vec<f32> {
        let mut out = vec![0.0; g.oh * g.ow];
        for oy in 0..g.oh {
            for ox in 0..g.ow {
                for ky in 0..3 {
                    for kx in 0..3 {
                        let iy = (oy * g.stride + ky) as isize - g.top as isize;
                        let ix = (ox * g.stride + kx) as isize - g.left as isize;
                        if (0..g.h as isize).contains(&iy) && (0..g.w as isize).contains(&ix) {
                            out[oy * g.ow + ox] +=
                                k[ky * 3 + kx] * x[iy as usize * g.w + ix as usize];
                        }
                    }
                }
            }
        }
        out
    }

    fn values(n: usize, seed: f32) -> Vec<f32> {
        (0..n).map(|i| (i as f32 * seed).sin()).collect()
    }

    fn shapes() -> Vec<Geometry> {
        let mut v = Vec::new();
        for (h, w) in [(1, 1), (2, 3), (5, 5), (6, 9), (10, 7), (40, 40)] {
            for stride in [1, 2] {
                v.push(Geometry::same(h, w, stride));
            }
        }
        v
    }

    #[test]
    fn the_forward_pass_is_the_direct_sum() {
        let k: [f32; 9] = std::array::from_fn(|i| (i as f32 * 0.7).cos());
        for g in shapes() {
            let x = values(g.h * g.w, 0.37);
            let mut out = vec![f32::NAN; g.oh * g.ow];
            depthwise_plane(&g, &x, &k, &mut out);
            let want = direct(&g, &x, &k);
            for (a, b) in out.iter().zip(&want) {
                assert!((a - b).abs() < 1e-5, "{g:?}: {a} against {b}");
            }
        }
    }

    /// Both gradients are the adjoint of the forward pass: for any `gout`,
    /// <gout, f(x)> = <x_grad(gout), x> and = <w_grad(x, gout), k>, since
    /// the convolution is linear in x and in k. Checked against the direct
    /// sum, so a wrong tap range or stride fails.
    #[test]
    fn the_gradients_are_the_adjoints_of_the_direct_sum() {
        let k: [f32; 9] = std::array::from_fn(|i| (i as f32 * 0.3).sin() - 0.2);
        for g in shapes() {
            let x = values(g.h * g.w, 0.41);
            let gout = values(g.oh * g.ow, 0.23);
            let fx = direct(&g, &x, &k);
            let lhs: f32 = gout.iter().zip(&fx).map(|(a, b)| a * b).sum();
            let mut gx = vec![f32::NAN; g.h * g.w];
            depthwise_plane_x_grad(&g, &k, &gout, &mut gx);
            let via_x: f32 = gx.iter().zip(&x).map(|(a, b)| a * b).sum();
            assert!(
                (lhs - via_x).abs() < 1e-3,
                "{g:?}: x grad {via_x} against {lhs}"
            );
            // Each input cell's gradient, one by one: a unit x picks it out.
            for (i, &gi) in gx.iter().enumerate() {
                let mut e = vec![0.0; g.h * g.w];
                e[i] = 1.0;
                let fe = direct(&g, &e, &k);
                let want: f32 = gout.iter().zip(&fe).map(|(a, b)| a * b).sum();
                assert!((gi - want).abs() < 1e-4, "{g:?} cell {i}");
            }
            let mut acc = [1.0f32; 9];
            depthwise_plane_w_grad(&g, &x, &gout, &mut acc);
            for t in 0..9 {
                let mut e = [0.0; 9];
                e[t] = 1.0;
                let fe = direct(&g, &x, &e);
                let want: f32 = 1.0 + gout.iter().zip(&fe).map(|(a, b)| a * b).sum::<f32>();
                assert!(
                    (acc[t] - want).abs() < 1e-3,
                    "{g:?} tap {t}: {} against {want}",
                    acc[t]
                );
            }
        }
    }

    #[test]
    fn tap_ranges_stay_inside_the_input() {
        for n in 1..12 {
            for stride in [1, 2] {
                let g = Geometry::same(n, n, stride);
                for t in 0..3 {
                    let r = valid(t, stride, g.top, n, g.oh);
                    for o in 0..g.oh {
                        let inside = (o * stride + t).checked_sub(g.top).is_some_and(|i| i < n);
                        assert_eq!(r.contains(&o), inside, "n {n} s {stride} t {t} o {o}");
                    }
                }
            }
        }
    }

    /// The batch-norm gradients against central differences of a scalar
    /// loss, sum(out * r), through the statistics (so the mean and variance
    /// terms are checked too), with and without ReLU6.
    #[test]
    fn batch_norm_gradients_match_finite_differences() {
        let (planes, len) = (3, 10);
        let x: Vec<f32> = (0..planes * len)
            .map(|i| (i as f32 * 0.77).sin() * 3.0 + 1.0)
            .collect();
        let r: Vec<f32> = (0..planes * len).map(|i| (i as f32 * 0.31).cos()).collect();
        // 14 of the 30 values are clipped by ReLU6, none within 0.03 of a kink,
        // so the differences below (step 2e-3) never cross one.
        let (gamma, beta, eps) = (3.1f32, 2.4f32, 1e-3f32);
        for relu6 in [false, true] {
            // The channel's norm with this batch's statistics, and the loss.
            let norm_of = |x: &[f32], gamma: f32, beta: f32| {
                let (mean, var) = channel_moments(x.chunks(len));
                let inv_std = 1.0 / (var + eps).sqrt();
                ChannelNorm {
                    mean,
                    inv_std,
                    gamma,
                    beta,
                    relu6,
                }
            };
            let weighted = |n: &ChannelNorm, x: &[f32]| -> f64 {
                let mut out = vec![0.0; len];
                x.chunks(len)
                    .zip(r.chunks(len))
                    .map(|(p, rp)| {
                        batch_norm_plane(n, p, &mut out);
                        out.iter().zip(rp).map(|(a, b)| (a * b) as f64).sum::<f64>()
                    })
                    .sum()
            };
            let loss = |x: &[f32]| weighted(&norm_of(x, gamma, beta), x);
            let n = norm_of(&x, gamma, beta);
            let mut sums = [0.0f64; 2];
            for (p, rp) in x.chunks(len).zip(r.chunks(len)) {
                batch_norm_plane_sums(&n, p, rp, &mut sums);
            }
            let mut gx = vec![0.0; planes * len];
            for ((p, rp), g) in x.chunks(len).zip(r.chunks(len)).zip(gx.chunks_mut(len)) {
                batch_norm_plane_x_grad(&n, &sums, planes * len, p, rp, g);
            }
            let h = 2e-3f32;
            for i in 0..x.len() {
                let (mut up, mut down) = (x.clone(), x.clone());
                up[i] += h;
                down[i] -= h;
                let fd = (loss(&up) - loss(&down)) / (2.0 * h as f64);
                assert!(
                    (gx[i] as f64 - fd).abs() < 2e-2,
                    "relu6 {relu6} x[{i}]: {} against {fd}",
                    gx[i]
                );
            }
            // beta's gradient is the passed-gradient sum, gamma's the sum
            // against x_hat: check both by differences in beta and gamma.
            // With the statistics held, as the parameters do not move them.
            let with = |g: f32, b: f32| {
                weighted(
                    &ChannelNorm {
                        gamma: g,
                        beta: b,
                        ..n
                    },
                    &x,
                )
            };
            let fd_beta = (with(gamma, beta + h) - with(gamma, beta - h)) / (2.0 * h as f64);
            let fd_gamma = (with(gamma + h, beta) - with(gamma - h, beta)) / (2.0 * h as f64);
            assert!(
                (sums[0] - fd_beta).abs() < 2e-2,
                "beta {} against {fd_beta}",
                sums[0]
            );
            assert!(
                (sums[1] - fd_gamma).abs() < 2e-2,
                "gamma {} against {fd_gamma}",
                sums[1]
            );
        }
    }
}
