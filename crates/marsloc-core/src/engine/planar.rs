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
//! gradient (`../shared/notes/burn-on-cpu.md`). Each depthwise kernel first
//! lays the plane out in polyphase form, zero-padded (`Phases`): at stride
//! `s`, `s x s` sub-planes of every `s`-th row and column, so that every tap
//! of every output is one constant shift of a flat index. A kernel is then
//! nine contiguous walks over the whole plane, which the compiler
//! vectorises however narrow the rows are (the deep layers' 5 x 5 and
//! 3 x 3 maps, where walking row by row spent its time on bounds), with no
//! edge cases. A worker reuses its layout buffers across planes
//! ([`PlaneScratch`]). Batch norm's backward pass applies the activation's
//! gate (a 0/1 factor) to a plane in place first and sums afterwards,
//! since the compiler vectorises the gate in a map but not inside a sum. Every
//! output value is computed by one loop in a
//! fixed order, so results do not depend on the thread count. Each kernel
//! is compiled twice, portable and for AVX2 + FMA, and picks one at run
//! time (`crate::simd::multiversion!`): a portable x86-64 build otherwise gets only
//! SSE2. Rust never contracts `a * b + c` into an FMA on its own, so both
//! builds compute bit-identical results.

use super::kernels::Geometry;
use crate::simd::multiversion;

/// Reusable buffers for the depthwise kernels, so that a worker thread
/// walking many small planes allocates once (`for_each_init`), not per plane.
#[derive(Debug, Default)]
pub struct PlaneScratch {
    phases: Vec<f32>,
    walk: Vec<f32>,
}

/// The polyphase layout of one plane for a 3 x 3 tap walk at stride `s`:
/// `s x s` sub-planes of `rows x cols`, sub-plane `(py, px)` holding the
/// zero-padded plane's rows `py, py + s, ...` and columns `px, px + s, ...`.
/// Output `(oy, ox)`'s tap `(ky, kx)` reads sub-plane `(ky % s, kx % s)` at
/// `(oy + ky / s, ox + kx / s)`, so over the flat index `oy * cols + ox`
/// every tap is one constant shift: the whole plane is one contiguous,
/// vectorised walk per tap however narrow its rows (the deep layers' 5 x 5
/// and 3 x 3 maps), with no edge cases (the padding reads zeros). The
/// full convolution's products read the same layout
/// ([`super::conv3x3`]).
pub(super) struct Phases {
    s: usize,
    rows: usize,
    cols: usize,
    /// Where a row's cells go: `(ix0, offset, count)` puts columns `ix0,
    /// ix0 + s, ...` (`count` of them) at `offset, offset + 1, ...` from
    /// the row's start in sub-plane column phase 0. One run per column
    /// phase a tap reads (at most 3: a 3 x 3 tap reads phases below 3).
    runs: [(usize, usize, usize); 3],
    nruns: usize,
}

impl Phases {
    /// The layout for `g`.
    #[inline(always)]
    pub(super) fn new(g: &Geometry) -> Self {
        let s = g.stride;
        assert!(s >= 1, "3 x 3 layout: stride 0");
        // The farthest tap reaches 2 / s cells past the last output.
        let (rows, cols) = (g.oh + 2 / s, g.ow + 2 / s);
        let mut runs = [(0, 0, 0); 3];
        let mut nruns = 0;
        for px in 0..s.min(3) {
            // The first column whose padded index is px modulo s.
            let ix0 = (px + s - g.left % s) % s;
            let b0 = (ix0 + g.left) / s;
            if ix0 < g.w && b0 < cols {
                let count = (g.w - ix0).div_ceil(s).min(cols - b0);
                runs[nruns] = (ix0, px * rows * cols + b0, count);
                nruns += 1;
            }
        }
        Self {
            s,
            rows,
            cols,
            runs,
            nruns,
        }
    }

    /// Where each input row's cells start in the layout (sub-plane column
    /// phase 0), or `None` for a row no tap reads; add a run's offset.
    #[inline(always)]
    fn row_starts(&self, g: &Geometry) -> impl Iterator<Item = Option<usize>> + '_ {
        let (mut py, mut a) = (g.top % self.s, g.top / self.s);
        (0..g.h).map(move |_| {
            let start =
                (py < 3 && a < self.rows).then(|| py * self.s * self.plane() + a * self.cols);
            py += 1;
            if py == self.s {
                (py, a) = (0, a + 1);
            }
            start
        })
    }

    /// Values in one sub-plane.
    #[inline(always)]
    fn plane(&self) -> usize {
        self.rows * self.cols
    }

    /// Values in the whole layout (every sub-plane).
    #[inline(always)]
    pub(super) fn len(&self) -> usize {
        self.s * self.s * self.plane()
    }

    /// The row pitch of the layout (a sub-plane's columns).
    #[inline(always)]
    pub(super) fn pitch(&self) -> usize {
        self.cols
    }

    /// Where tap `t` (row-major in the 3 x 3 kernel) starts in the buffer.
    #[inline(always)]
    pub(super) fn tap(&self, t: usize) -> usize {
        let (ky, kx, s) = (t / 3, t % 3, self.s);
        ((ky % s) * s + kx % s) * self.plane() + (ky / s) * self.cols + kx / s
    }

    /// The flat positions a walk covers: every output, and the `cols - ow`
    /// positions between rows (discarded).
    #[inline(always)]
    pub(super) fn walk(&self, g: &Geometry) -> usize {
        if g.oh * g.ow == 0 {
            0
        } else {
            (g.oh - 1) * self.cols + g.ow
        }
    }

    /// `x` (`g.h x g.w`) laid out in `buf`.
    #[inline(always)]
    fn split(&self, g: &Geometry, x: &[f32], buf: &mut Vec<f32>) {
        buf.clear();
        buf.resize(self.len(), 0.0);
        self.split_into(g, x, buf);
    }

    /// `x` (`g.h x g.w`) laid out in `buf` ([`Self::len`] values, zero
    /// where no cell goes: the padding).
    #[inline(always)]
    pub(super) fn split_into(&self, g: &Geometry, x: &[f32], buf: &mut [f32]) {
        let rows = x[..g.h * g.w].chunks_exact(g.w.max(1));
        for (row, start) in rows.zip(self.row_starts(g)) {
            let Some(start) = start else { continue };
            for &(ix0, offset, count) in &self.runs[..self.nruns] {
                let dst = &mut buf[start + offset..][..count];
                if self.s == 1 {
                    // One run of contiguous cells: a copy (a stride of 1
                    // through `step_by` is a scalar loop).
                    dst.copy_from_slice(&row[ix0..][..count]);
                } else {
                    let src = row[ix0..].iter().step_by(self.s);
                    dst.iter_mut().zip(src).for_each(|(d, &v)| *d = v);
                }
            }
        }
    }

    /// The adjoint of [`Self::split_into`]: each cell of `x` (`g.h x g.w`,
    /// overwritten) takes its value in the layout `buf`, 0 for a cell no
    /// tap reads.
    #[inline(always)]
    pub(super) fn gather(&self, g: &Geometry, buf: &[f32], x: &mut [f32]) {
        let rows = x[..g.h * g.w].chunks_exact_mut(g.w.max(1));
        for (row, start) in rows.zip(self.row_starts(g)) {
            row.fill(0.0);
            let Some(start) = start else { continue };
            for &(ix0, offset, count) in &self.runs[..self.nruns] {
                let src = &buf[start + offset..][..count];
                if self.s == 1 {
                    row[ix0..][..count].copy_from_slice(src);
                } else {
                    let dst = row[ix0..].iter_mut().step_by(self.s);
                    dst.zip(src).for_each(|(d, &v)| *d = v);
                }
            }
        }
    }
}

/// `out[i] = sum over taps t of k_t * x_t[i]` for `N` taps `(k_t, x_t)`,
/// summed in the given order from zero (the order of the direct
/// definition), in one pass: each output written once, every tap read
/// beside it.
#[inline(always)]
fn tap_sum<const N: usize>(taps: [(f32, &[f32]); N], out: &mut [f32]) {
    let n = out.len();
    let k = taps.map(|(k, _)| k);
    let x = taps.map(|(_, x)| &x[..n]);
    for (i, o) in out.iter_mut().enumerate() {
        let mut acc = 0.0f32;
        for t in 0..N {
            acc += k[t] * x[t][i];
        }
        *o = acc;
    }
}

/// [`tap_sum`] for however many taps (at most nine) a sub-plane has, each
/// count compiled with its taps unrolled.
#[inline(always)]
fn tap_sum_of(taps: &[(f32, &[f32])], out: &mut [f32]) {
    fn first<'a, const N: usize>(taps: &[(f32, &'a [f32])]) -> [(f32, &'a [f32]); N] {
        std::array::from_fn(|t| taps[t])
    }
    match taps.len() {
        0 => out.fill(0.0),
        1 => tap_sum::<1>(first(taps), out),
        2 => tap_sum::<2>(first(taps), out),
        3 => tap_sum::<3>(first(taps), out),
        4 => tap_sum::<4>(first(taps), out),
        5 => tap_sum::<5>(first(taps), out),
        6 => tap_sum::<6>(first(taps), out),
        7 => tap_sum::<7>(first(taps), out),
        8 => tap_sum::<8>(first(taps), out),
        9 => tap_sum::<9>(first(taps), out),
        n => panic!("a 3 x 3 kernel has nine taps, not {n}"),
    }
}

multiversion! {
/// `out = x (*) k` on one plane: `x` is `g.h x g.w`, `out` is `g.oh x g.ow`
/// (overwritten), `k` is the 3 x 3 kernel, row-major.
pub fn depthwise_plane(
    g: &Geometry,
    x: &[f32],
    k: &[f32; 9],
    out: &mut [f32],
    scratch: &mut PlaneScratch,
) {
    assert!(x.len() >= g.h * g.w && out.len() >= g.oh * g.ow);
    let ph = Phases::new(g);
    ph.split(g, x, &mut scratch.phases);
    let walk = ph.walk(g);
    scratch.walk.resize(walk, 0.0);
    let buf = &scratch.phases;
    let taps = std::array::from_fn(|t| (k[t], &buf[ph.tap(t)..]));
    tap_sum::<9>(taps, &mut scratch.walk[..walk]);
    for (oy, row) in out[..g.oh * g.ow].chunks_exact_mut(g.ow.max(1)).enumerate() {
        row.copy_from_slice(&scratch.walk[oy * ph.cols..][..g.ow]);
    }
}
}

multiversion! {
/// The input gradient of [`depthwise_plane`]: `gx` (`g.h x g.w`,
/// overwritten) from the output gradient `gout` (`g.oh x g.ow`).
///
/// The adjoint walk: each polyphase sub-plane of the padded input's
/// gradient gathers, at a constant shift each, the output gradients of
/// the taps that read it (`gout` set in rows of the layout's width with a
/// margin of zeros), then every input cell takes its value from its
/// sub-plane.
pub fn depthwise_plane_x_grad(
    g: &Geometry,
    k: &[f32; 9],
    gout: &[f32],
    gx: &mut [f32],
    scratch: &mut PlaneScratch,
) {
    assert!(gout.len() >= g.oh * g.ow && gx.len() >= g.h * g.w);
    let ph = Phases::new(g);
    x_grad_margin(g, &ph, gout, scratch);
    x_grad_from_margin(g, &ph, k, gx, scratch);
}
}

multiversion! {
/// [`depthwise_plane_x_grad`] at stride 1, where the input and output
/// planes have one shape, in place: `plane` holds the output gradient and
/// becomes the input gradient (the gradient is copied into the walk's
/// layout before any cell is written), so a layer's input gradient needs
/// no buffer of its own.
pub fn depthwise_plane_x_grad_in_place(
    g: &Geometry,
    k: &[f32; 9],
    plane: &mut [f32],
    scratch: &mut PlaneScratch,
) {
    assert!(g.stride == 1, "in place needs stride 1, not {}", g.stride);
    assert!(plane.len() >= g.h * g.w);
    let ph = Phases::new(g);
    x_grad_margin(g, &ph, plane, scratch);
    x_grad_from_margin(g, &ph, k, plane, scratch);
}
}

/// `gout[oy][ox]` into `scratch.walk` at `(oy + d, ox + d)` in rows of the
/// layout's width, `d = 2 / s`, zeros around: a read past a row's end
/// lands in the next row's leading zeros.
#[inline(always)]
fn x_grad_margin(g: &Geometry, ph: &Phases, gout: &[f32], scratch: &mut PlaneScratch) {
    let (d, cols) = (2 / ph.s, ph.cols);
    let margin = &mut scratch.walk;
    margin.clear();
    margin.resize((ph.rows + d + 1) * cols + d, 0.0);
    for (oy, row) in gout[..g.oh * g.ow].chunks_exact(g.ow.max(1)).enumerate() {
        margin[(oy + d) * cols + d..][..g.ow].copy_from_slice(row);
    }
}

/// The input gradient `gx` from the output gradient laid out by
/// [`x_grad_margin`]: each sub-plane's taps summed, then each input cell
/// taken from its sub-plane.
#[inline(always)]
fn x_grad_from_margin(
    g: &Geometry,
    ph: &Phases,
    k: &[f32; 9],
    gx: &mut [f32],
    scratch: &mut PlaneScratch,
) {
    let (s, d, cols) = (ph.s, 2 / ph.s, ph.cols);
    let margin = &scratch.walk;
    // Every sub-plane is overwritten below, so a reused buffer needs no zeroing.
    let phases = &mut scratch.phases;
    let len = ph.len();
    if phases.len() < len {
        phases.resize(len, 0.0);
    }
    let phases = &mut phases[..len];
    for (p, sub) in phases.chunks_exact_mut(ph.plane().max(1)).enumerate() {
        let (py, px) = (p / s, p % s);
        // The taps reading this sub-plane, in kernel order, at their shifts.
        let mut taps: [(f32, &[f32]); 9] = [(0.0, &[]); 9];
        let mut count = 0;
        for (t, &kv) in k.iter().enumerate() {
            let (ky, kx) = (t / 3, t % 3);
            if ky % s == py && kx % s == px {
                taps[count] = (kv, &margin[(d - ky / s) * cols + (d - kx / s)..]);
                count += 1;
            }
        }
        tap_sum_of(&taps[..count], sub);
    }
    ph.gather(g, phases, gx);
}

multiversion! {
/// The kernel gradient of [`depthwise_plane`] for one plane, added to
/// `acc` (row-major 3 x 3): `acc[t] += sum over outputs of gout * x at tap t`.
/// One pass over the plane for all nine taps, each summed in eight lanes
/// (`gout` set in rows of the layout's width, zeros between).
pub fn depthwise_plane_w_grad(
    g: &Geometry,
    x: &[f32],
    gout: &[f32],
    acc: &mut [f32; 9],
    scratch: &mut PlaneScratch,
) {
    assert!(x.len() >= g.h * g.w && gout.len() >= g.oh * g.ow);
    let ph = Phases::new(g);
    ph.split(g, x, &mut scratch.phases);
    let walk = ph.walk(g);
    let wide = &mut scratch.walk;
    wide.clear();
    wide.resize(walk, 0.0);
    for (oy, row) in gout[..g.oh * g.ow].chunks_exact(g.ow.max(1)).enumerate() {
        wide[oy * ph.cols..][..g.ow].copy_from_slice(row);
    }
    let buf = &scratch.phases;
    let taps: [&[f32]; 9] = std::array::from_fn(|t| &buf[ph.tap(t)..][..walk]);
    let mut lanes = [[0.0f32; 8]; 9];
    let (chunks, rest) = wide.as_chunks::<8>();
    for (c, gv) in chunks.iter().enumerate() {
        for t in 0..9 {
            let xv = &taps[t][c * 8..][..8];
            for l in 0..8 {
                lanes[t][l] += gv[l] * xv[l];
            }
        }
    }
    let tail = chunks.len() * 8;
    for t in 0..9 {
        let rest_sum: f32 = rest.iter().zip(&taps[t][tail..]).map(|(a, b)| a * b).sum();
        acc[t] += lanes[t].iter().sum::<f32>() + rest_sum;
    }
}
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

    /// The activation's gradient as a factor: `gate(x)` is 1 where the
    /// activation passes the output gradient at input `x` (ReLU6 strictly
    /// inside (0, 6) of the normalised value; no activation everywhere) and
    /// 0 where it does not. A factor, not a select of the gradient itself,
    /// so applying it in place ([`batch_norm_plane_pass`]) compiles to plain
    /// vector stores: a select between a value and itself becomes a
    /// conditional store, which AVX2 runs as a masked store, slow on AMD.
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
            if (p > lo) & (p < hi) { 1.0 } else { 0.0 }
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
/// The output gradient of one plane of [`batch_norm_plane`] passed back
/// through its activation, in place: `g` (the output gradient) becomes
/// `g` where the activation passes it at `x` and 0 elsewhere (a zero may
/// carry `g`'s sign, and a non-finite `g` stays non-finite). A map of its own, since the compiler
/// vectorises the activation's gate in a map but not inside a sum; in
/// place, so the layer's input gradient needs no buffer of its own.
pub fn batch_norm_plane_pass(n: &ChannelNorm, x: &[f32], g: &mut [f32]) {
    let gate = n.gate();
    for (o, &v) in g.iter_mut().zip(x) {
        *o *= gate(v);
    }
}
}

multiversion! {
/// Adds one plane's share of the parameter gradients of [`batch_norm_plane`]
/// to `acc`: `acc[0] += sum of g` (beta's gradient) and `acc[1] += sum of
/// g * x_hat` (gamma's), where `g` is the output gradient passed by the
/// activation ([`batch_norm_plane_pass`]) and `x_hat` the normalised input.
/// The plane is summed in eight f32 lanes.
pub fn batch_norm_plane_sums(n: &ChannelNorm, x: &[f32], passed: &[f32], acc: &mut [f64; 2]) {
    let len = x.len().min(passed.len());
    let (x, passed) = (&x[..len], &passed[..len]);
    let mean = n.mean;
    let (mut sg, mut sgd) = ([0.0f32; 8], [0.0f32; 8]);
    let ((xc, xr), (gc, gr)) = (x.as_chunks::<8>(), passed.as_chunks::<8>());
    let (mut tg, mut tgd) = (0.0f32, 0.0f32);
    for (&v, &g) in xr.iter().zip(gr) {
        tg += g;
        tgd += g * (v - mean);
    }
    for (xv, gv) in xc.iter().zip(gc) {
        for i in 0..8 {
            sg[i] += gv[i];
            sgd[i] += gv[i] * (xv[i] - mean);
        }
    }
    acc[0] += (sg.iter().sum::<f32>() + tg) as f64;
    acc[1] += ((sgd.iter().sum::<f32>() + tgd) * n.inv_std) as f64;
}
}

multiversion! {
/// The input gradient of [`batch_norm_plane`] on one plane, in place:
/// `g` holds the passed output gradient ([`batch_norm_plane_pass`]) and
/// becomes `gamma inv_std (g - (sum g + x_hat sum g x_hat) / count)`,
/// from the channel's sums ([`batch_norm_plane_sums`] over all its
/// planes) and its number of values `count`.
pub fn batch_norm_plane_x_grad(
    n: &ChannelNorm,
    sums: &[f64; 2],
    count: usize,
    x: &[f32],
    g: &mut [f32],
) {
    let k = n.gamma * n.inv_std;
    let (mean, inv_std) = (n.mean, n.inv_std);
    let (mg, mgx) = (
        (sums[0] / count as f64) as f32,
        (sums[1] / count as f64) as f32,
    );
    for (o, &v) in g.iter_mut().zip(x) {
        let xhat = (v - mean) * inv_std;
        *o = k * (*o - mg - xhat * mgx);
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
        for (h, w) in [(1, 1), (2, 3), (3, 1), (5, 5), (6, 9), (10, 7), (40, 40)] {
            for stride in [1, 2, 3] {
                v.push(Geometry::same(h, w, stride));
            }
        }
        v
    }

    /// Against the direct sum, with one scratch carried across every shape
    /// and each shape run twice on different inputs, so a value the layout
    /// kept from an earlier plane would show.
    #[test]
    fn the_forward_pass_is_the_direct_sum() {
        let k: [f32; 9] = std::array::from_fn(|i| (i as f32 * 0.7).cos());
        let mut scratch = PlaneScratch::default();
        for (g, seed) in shapes().into_iter().flat_map(|g| [(g, 0.37), (g, 0.53)]) {
            let x = values(g.h * g.w, seed);
            let mut out = vec![f32::NAN; g.oh * g.ow];
            depthwise_plane(&g, &x, &k, &mut out, &mut scratch);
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
        let (mut sx, mut sw) = (PlaneScratch::default(), PlaneScratch::default());
        for (g, seed) in shapes().into_iter().flat_map(|g| [(g, 0.23), (g, 0.29)]) {
            let x = values(g.h * g.w, 0.41 + seed);
            let gout = values(g.oh * g.ow, seed);
            let fx = direct(&g, &x, &k);
            let lhs: f32 = gout.iter().zip(&fx).map(|(a, b)| a * b).sum();
            let mut gx = vec![f32::NAN; g.h * g.w];
            depthwise_plane_x_grad(&g, &k, &gout, &mut gx, &mut sx);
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
            if g.stride == 1 {
                let mut plane = gout.clone();
                depthwise_plane_x_grad_in_place(&g, &k, &mut plane, &mut sx);
                assert_eq!(plane, gx, "{g:?}: in place");
            }
            let mut acc = [1.0f32; 9];
            depthwise_plane_w_grad(&g, &x, &gout, &mut acc, &mut sw);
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
            let mut gx = r.clone();
            for (p, g) in x.chunks(len).zip(gx.chunks_mut(len)) {
                batch_norm_plane_pass(&n, p, g);
            }
            let mut sums = [0.0f64; 2];
            for (p, g) in x.chunks(len).zip(gx.chunks(len)) {
                batch_norm_plane_sums(&n, p, g, &mut sums);
            }
            for (p, g) in x.chunks(len).zip(gx.chunks_mut(len)) {
                batch_norm_plane_x_grad(&n, &sums, planes * len, p, g);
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
