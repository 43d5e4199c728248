//! The engine's compute kernels, on channels-last (HWC) activations.
//!
//! Dense layers and general products are one GEMM each on the `gemm` crate
//! ([`matmul`]); the pointwise convolutions and the stem (after an im2col)
//! run on [`super::packed`]. The depthwise 3 x 3 convolution is
//! written here: no well-kept crate does a depthwise 3 x 3 on channels-last
//! data with batch norm folded in and ReLU6 fused.
//!
//! The hot kernels exist in several builds: portable, AVX2 + FMA and (for
//! the depthwise convolution) AVX-512, chosen at run time by what the CPU
//! has, because a portable x86-64 build otherwise only gets SSE2. Channel
//! counts of MobileNetV2 are multiples of 8 (of 16 in every depthwise
//! layer), so the kernels work on whole vectors.

/// ReLU in place.
pub fn relu(x: &mut [f32]) {
    for v in x {
        *v = v.max(0.0);
    }
}

/// `c[m x n] (+)= a[m x k] * b[k x n]`, all row-major and contiguous; with
/// `accumulate` the product is added to what `c` holds.
pub fn matmul(m: usize, n: usize, k: usize, a: &[f32], b: &[f32], c: &mut [f32], accumulate: bool) {
    matmul_rows(m, n, k, a, k, b, c, accumulate);
}

/// [`matmul`] with `a`'s rows `a_stride` values apart (row `i` is
/// `a[i * a_stride..][..k]`); rows may overlap (`a_stride < k`), which is
/// how a 3 x 3 convolution reads three neighbouring cells as one row.
#[allow(clippy::too_many_arguments)]
pub fn matmul_rows(
    m: usize,
    n: usize,
    k: usize,
    a: &[f32],
    a_stride: usize,
    b: &[f32],
    c: &mut [f32],
    accumulate: bool,
) {
    matmul_strided(
        (m, n, k),
        (a, a_stride, 1),
        (b, n, 1),
        (c, n, 1),
        accumulate,
    );
}

/// The last index an `rows x cols` matrix with strides `(row, col)` reads,
/// plus one (0 for an empty matrix).
fn extent(rows: usize, cols: usize, row: usize, col: usize) -> usize {
    if rows == 0 || cols == 0 {
        0
    } else {
        (rows - 1) * row + (cols - 1) * col + 1
    }
}

/// `c[m x n] (+)= a[m x k] * b[k x n]` with every matrix given as a slice
/// and its (row, column) strides: element `(i, j)` of `a` is
/// `a.0[i * a.1 + j * a.2]`, and so on. Transposed and shifted views cost
/// nothing this way (a 3 x 3 convolution's taps, a gradient's transposes).
/// `c`'s elements must be distinct (no zero stride where it has more than
/// one row or column), which is checked; `a` and `b` may overlap themselves.
pub fn matmul_strided(
    (m, n, k): (usize, usize, usize),
    a: (&[f32], usize, usize),
    b: (&[f32], usize, usize),
    c: (&mut [f32], usize, usize),
    accumulate: bool,
) {
    if m == 0 || n == 0 {
        return;
    }
    let (a, rsa, csa) = a;
    let (b, rsb, csb) = b;
    let (c, rsc, csc) = c;
    assert!(
        a.len() >= extent(m, k, rsa, csa)
            && b.len() >= extent(k, n, rsb, csb)
            && c.len() >= extent(m, n, rsc, csc),
        "matmul: a matrix reaches past its slice"
    );
    // Distinct elements of c: one axis's stride steps past the whole run of
    // the other (a sufficient condition, and what every layout here has).
    let distinct = match (m > 1, n > 1) {
        (false, false) => true,
        (true, false) => rsc > 0,
        (false, true) => csc > 0,
        (true, true) => (csc > 0 && rsc > (n - 1) * csc) || (rsc > 0 && csc > (m - 1) * rsc),
    };
    assert!(
        distinct,
        "matmul: the output's strides make its elements overlap"
    );
    if k == 0 {
        if !accumulate {
            for i in 0..m {
                for j in 0..n {
                    c[i * rsc + j * csc] = 0.0;
                }
            }
        }
        return;
    }
    // SAFETY: `a`, `b` and `c` are distinct slices (`c` is borrowed mutably,
    // so it cannot alias the shared `a` and `b`). Every element gemm
    // addresses, `(i, j)` at `i * row + j * col`, lies below the extent
    // checked by the first assertion, so inside its slice. gemm only reads
    // `a` and `b` (overlapping views are fine) and writes each element of
    // `c` once, which the second assertion makes distinct.
    unsafe {
        gemm::gemm(
            m,
            n,
            k,
            c.as_mut_ptr(),
            csc as isize,
            rsc as isize,
            accumulate,
            a.as_ptr(),
            csa as isize,
            rsa as isize,
            b.as_ptr(),
            csb as isize,
            rsb as isize,
            1.0,
            1.0,
            false,
            false,
            false,
            gemm::Parallelism::None,
        );
    }
}

/// "Same" padding of TensorFlow and burn: output `ceil(n / stride)`, and the
/// padding before (the smaller half of the total).
pub fn same_padding(n: usize, k: usize, stride: usize) -> (usize, usize) {
    let out = n.div_ceil(stride);
    let total = ((out - 1) * stride + k).saturating_sub(n);
    (out, total / 2)
}

/// Geometry of one 3 x 3 convolution on an `h x w` map.
#[derive(Debug, Clone, Copy)]
pub struct Geometry {
    /// Input rows.
    pub h: usize,
    /// Input columns.
    pub w: usize,
    /// Output rows.
    pub oh: usize,
    /// Output columns.
    pub ow: usize,
    /// Stride.
    pub stride: usize,
    /// Padding above.
    pub top: usize,
    /// Padding on the left.
    pub left: usize,
}

impl Geometry {
    /// "Same" padding at `stride`.
    pub fn same(h: usize, w: usize, stride: usize) -> Self {
        let (oh, top) = same_padding(h, 3, stride);
        let (ow, left) = same_padding(w, 3, stride);
        Self {
            h,
            w,
            oh,
            ow,
            stride,
            top,
            left,
        }
    }

    /// The input row or column of output `o`, tap `t`, or `None` outside.
    #[inline]
    fn src(o: usize, t: usize, stride: usize, pad: usize, n: usize) -> Option<usize> {
        let i = (o * stride + t).checked_sub(pad)?;
        (i < n).then_some(i)
    }
}

/// Whether this CPU runs the AVX2 + FMA variants.
#[cfg(target_arch = "x86_64")]
pub(crate) fn has_avx2_fma() -> bool {
    use std::sync::OnceLock;
    static HAS: OnceLock<bool> = OnceLock::new();
    *HAS.get_or_init(|| is_x86_feature_detected!("avx2") && is_x86_feature_detected!("fma"))
}

/// Whether this CPU runs the AVX-512 product tiles: F and BW with VNNI
/// (`vpdpbusd`, the int8 tiles' multiply-add).
#[cfg(target_arch = "x86_64")]
pub(crate) fn has_avx512_vnni() -> bool {
    use std::sync::OnceLock;
    static HAS: OnceLock<bool> = OnceLock::new();
    *HAS.get_or_init(|| {
        is_x86_feature_detected!("avx512f")
            && is_x86_feature_detected!("avx512bw")
            && is_x86_feature_detected!("avx512vnni")
    })
}

/// Depthwise 3 x 3 convolution with folded bias, then ReLU6: `x` is
/// `h x w x c`, `out` is `oh x ow x c`, `wt` is `[9][c]` (tap-major).
/// `pad` is scratch of at least `(h + 2) * (w + 2) * c` values. Strides 1
/// and 2 (MobileNetV2's) run the vector kernels; any other the portable one.
#[allow(clippy::too_many_arguments)]
pub fn depthwise_relu6(
    g: &Geometry,
    c: usize,
    x: &[f32],
    wt: &[f32],
    bias: &[f32],
    out: &mut [f32],
    pad: &mut [f32],
) {
    assert!(x.len() >= g.h * g.w * c && out.len() >= g.oh * g.ow * c);
    assert!(wt.len() >= 9 * c && bias.len() >= c);
    if reads_padded(c) && g.stride <= 2 && pad.len() >= (g.h + 2) * (g.w + 2) * c {
        pad_one(g.h, g.w, c, x, pad);
        depthwise_relu6_padded(g, c, pad, wt, bias, out);
        return;
    }
    depthwise_portable(g, c, x, wt, bias, out);
}

/// Whether this CPU's depthwise kernel for `c` channels reads its input
/// with a zero border ([`depthwise_relu6_padded`]): the vector kernels,
/// for whole vectors of channels.
pub fn reads_padded(c: usize) -> bool {
    #[cfg(target_arch = "x86_64")]
    if (has_avx512() && c.is_multiple_of(16)) || (has_avx2_fma() && c.is_multiple_of(8)) {
        return true;
    }
    let _ = c;
    false
}

/// [`depthwise_relu6`] of an input already in the middle of a zero border
/// one pixel wide (`padded` is `(h + 2) x (w + 2) x c`, as
/// [`zero_border`] leaves the border), so that a layer that writes its
/// output there (the engine's expansions) saves the copy. Only where
/// [`reads_padded`] holds for `c`, at stride 1 or 2.
pub fn depthwise_relu6_padded(
    g: &Geometry,
    c: usize,
    padded: &[f32],
    wt: &[f32],
    bias: &[f32],
    out: &mut [f32],
) {
    assert!(
        reads_padded(c),
        "depthwise: no vector kernel for {c} channels"
    );
    assert!(padded.len() >= (g.h + 2) * (g.w + 2) * c && out.len() >= g.oh * g.ow * c);
    assert!(wt.len() >= 9 * c && bias.len() >= c);
    #[cfg(target_arch = "x86_64")]
    if has_avx512() && c.is_multiple_of(16) {
        // SAFETY: the CPU supports AVX-512F (checked just above), which is
        // all `target_feature` requires; the body checks its own bounds.
        unsafe { depthwise_avx512(g, c, padded, wt, bias, out) };
        return;
    }
    #[cfg(target_arch = "x86_64")]
    {
        // SAFETY: `reads_padded` holds, so the CPU supports AVX2 and FMA,
        // which is all `target_feature` requires; the body checks its own
        // bounds.
        unsafe { depthwise_avx2(g, c, padded, wt, bias, out) };
    }
}

/// Eight lanes from an array of eight.
#[cfg(target_arch = "x86_64")]
#[inline]
#[target_feature(enable = "avx2,fma")]
pub(super) fn load8(v: &[f32; 8]) -> std::arch::x86_64::__m256 {
    // SAFETY: `v` is a valid, readable array of exactly 8 f32 (the type
    // says so); the unaligned load has no alignment requirement.
    unsafe { std::arch::x86_64::_mm256_loadu_ps(v.as_ptr()) }
}

/// Stores eight lanes into an array of eight.
#[cfg(target_arch = "x86_64")]
#[inline]
#[target_feature(enable = "avx2,fma")]
pub(super) fn store8(v: &mut [f32; 8], x: std::arch::x86_64::__m256) {
    // SAFETY: `v` is a valid, writable array of exactly 8 f32, borrowed
    // mutably so nothing else aliases it; the store is unaligned.
    unsafe { std::arch::x86_64::_mm256_storeu_ps(v.as_mut_ptr(), x) }
}

/// Copies `h x w x c` into the middle of a zero border one pixel wide.
fn pad_one(h: usize, w: usize, c: usize, x: &[f32], pad: &mut [f32]) {
    zero_border(h, w, c, pad);
    let pw = (w + 2) * c;
    for y in 0..h {
        pad[(y + 1) * pw + c..][..w * c].copy_from_slice(&x[y * w * c..(y + 1) * w * c]);
    }
}

/// Zeroes the border one pixel wide around the middle `h x w x c` of
/// `pad` (`(h + 2) x (w + 2) x c`), leaving the middle as it is.
pub fn zero_border(h: usize, w: usize, c: usize, pad: &mut [f32]) {
    let pw = (w + 2) * c;
    pad[..pw].fill(0.0);
    pad[(h + 1) * pw..(h + 2) * pw].fill(0.0);
    for y in 0..h {
        let row = &mut pad[(y + 1) * pw..(y + 2) * pw];
        row[..c].fill(0.0);
        row[(w + 1) * c..].fill(0.0);
    }
}

/// Sixteen lanes from an array of sixteen.
#[cfg(target_arch = "x86_64")]
#[inline]
#[target_feature(enable = "avx512f")]
pub(super) fn load16(v: &[f32; 16]) -> std::arch::x86_64::__m512 {
    // SAFETY: `v` is a valid, readable array of exactly 16 f32 (the type
    // says so); the unaligned load has no alignment requirement.
    unsafe { std::arch::x86_64::_mm512_loadu_ps(v.as_ptr()) }
}

/// Stores sixteen lanes into an array of sixteen.
#[cfg(target_arch = "x86_64")]
#[inline]
#[target_feature(enable = "avx512f")]
pub(super) fn store16(v: &mut [f32; 16], x: std::arch::x86_64::__m512) {
    // SAFETY: `v` is a valid, writable array of exactly 16 f32, borrowed
    // mutably so nothing else aliases it; the store is unaligned.
    unsafe { std::arch::x86_64::_mm512_storeu_ps(v.as_mut_ptr(), x) }
}

/// The depthwise kernel on a zero-bordered input, for one vector width:
/// `$lanes` channels per block, the intrinsics given. A group of `N`
/// neighbouring output pixels of a row takes `B` blocks of channels at a
/// time: each of the three tap rows loads its three weights per block once,
/// then walks the input pixels under the group left to right, loading each
/// once and adding it into every output whose window holds it. So a group
/// of eight pixels at stride 1 loads 30 input vectors for its 72
/// multiply-adds, where loading every tap of every window took 72 (and
/// their 72 addresses, computed from the run-time channel count, did not
/// fit the registers: `perf` showed them reloaded from the stack before
/// each load). Each output is still its bias, then its nine taps in order
/// by fused multiply-adds, so the sums are the same, bit for bit.
macro_rules! depthwise_simd {
    ($name:ident, $feature:literal, $lanes:literal, $vec:ty, $loadu:ident, $storeu:ident,
     $fmadd:ident, $max:ident, $min:ident, $set1:ident, $zero:ident) => {
        #[cfg(target_arch = "x86_64")]
        #[target_feature(enable = $feature)]
        fn $name(g: &Geometry, c: usize, x: &[f32], wt: &[f32], bias: &[f32], out: &mut [f32]) {
            use std::arch::x86_64::*;

            /// Where a group reads and writes: raw pointers to the padded
            /// input, the weights (`[tap][c]`), the biases and the output,
            /// the channel count and the padded row's length.
            #[derive(Clone, Copy)]
            struct At {
                x: *const f32,
                wt: *const f32,
                bias: *const f32,
                out: *mut f32,
                c: usize,
                pw: usize,
            }

            /// `N` output pixels (`S` apart in the input) times `B` blocks
            /// of channels from `base`: the first window's top-left input
            /// value is at `tl`, the first output value at `o`.
            ///
            /// # Safety
            /// Every window of the `N` pixels must lie inside the padded
            /// input, the `N` outputs inside the output, and `base + B
            /// $lanes <= c`, with `wt` holding `9 c` values and `bias` `c`.
            #[inline]
            #[target_feature(enable = $feature)]
            unsafe fn group<const N: usize, const B: usize, const S: usize>(
                at: At,
                tl: usize,
                o: usize,
                base: usize,
            ) {
                let c = at.c;
                let (zero, six): ($vec, $vec) = ($zero(), $set1(6.0));
                let mut acc = [[zero; N]; B];
                // SAFETY (every access below): the caller guarantees the
                // windows, outputs, weights and biases lie inside their
                // buffers. Input reads are at `tl + dy pw c + i c + base
                // + b $lanes` for `i < (N - 1) S + 3`, the values of the
                // group's windows (the walking pointer moves by
                // `wrapping_add`, since after the last read it may point
                // past the map, where it is never read); weight reads at
                // `(3 dy + dx) c + base + b $lanes < 9 c`; bias reads below
                // `c`; writes at `o + j c + base + b $lanes` for `j < N`.
                // All are unaligned.
                unsafe {
                    for (b, acc) in acc.iter_mut().enumerate() {
                        *acc = [$loadu(at.bias.add(base + b * $lanes)); N];
                    }
                    for dy in 0..3 {
                        let mut w = [[zero; 3]; B];
                        for (b, w) in w.iter_mut().enumerate() {
                            let p = at.wt.add(3 * dy * c + base + b * $lanes);
                            *w = [$loadu(p), $loadu(p.add(c)), $loadu(p.add(2 * c))];
                        }
                        let row = at.x.add(tl + dy * at.pw * c + base);
                        if S == 1 {
                            // Input pixel i is tap dx of output i - dx.
                            let mut p = row;
                            for i in 0..N + 2 {
                                for (acc, w) in acc.iter_mut().zip(&w) {
                                    let v = $loadu(p);
                                    for (dx, &w) in w.iter().enumerate() {
                                        if i >= dx && i - dx < N {
                                            acc[i - dx] = $fmadd(v, w, acc[i - dx]);
                                        }
                                    }
                                    p = p.wrapping_add($lanes);
                                }
                                p = p.wrapping_add(c - B * $lanes);
                            }
                        } else {
                            // Stride 2: output j's taps are input pixels 2j,
                            // 2j + 1 and 2j + 2, and the last is the next
                            // output's first. (A loop over input pixels with
                            // a test per tap, as at stride 1, was not
                            // unrolled at this length: its accumulators
                            // went to the stack.)
                            for (b, (acc, w)) in acc.iter_mut().zip(&w).enumerate() {
                                let mut p = row.add(b * $lanes);
                                let mut v0 = $loadu(p);
                                for a in acc.iter_mut() {
                                    let (v1, v2) = ($loadu(p.add(c)), $loadu(p.add(2 * c)));
                                    *a = $fmadd(v0, w[0], *a);
                                    *a = $fmadd(v1, w[1], *a);
                                    *a = $fmadd(v2, w[2], *a);
                                    v0 = v2;
                                    p = p.wrapping_add(2 * c);
                                }
                            }
                        }
                    }
                    for (b, acc) in acc.into_iter().enumerate() {
                        for (j, a) in acc.into_iter().enumerate() {
                            $storeu(
                                at.out.add(o + j * c + base + b * $lanes),
                                $min($max(a, zero), six),
                            );
                        }
                    }
                }
            }

            /// `N` pixels of a row over every block of channels: groups of
            /// `B` blocks, then one block at a time for what is left.
            ///
            /// # Safety
            /// As [`group`], for the `N` pixels from `tl` and `o`.
            #[inline]
            #[target_feature(enable = $feature)]
            unsafe fn pixels<const N: usize, const B: usize, const S: usize>(
                at: At,
                tl: usize,
                o: usize,
            ) {
                let mut base = 0;
                // SAFETY: the caller's guarantee, for blocks inside `c`.
                unsafe {
                    while base + B * $lanes <= at.c {
                        group::<N, B, S>(at, tl, o, base);
                        base += B * $lanes;
                    }
                    while base < at.c {
                        group::<N, 1, S>(at, tl, o, base);
                        base += $lanes;
                    }
                }
            }

            /// Every output row at stride `S`.
            #[inline]
            #[target_feature(enable = $feature)]
            fn rows<const S: usize>(g: &Geometry, at: At) {
                let c = at.c;
                for oy in 0..g.oh {
                    // Padded row of the window's top: oy * stride - top + 1 >= 0.
                    let first = ((oy * S + 1 - g.top) * at.pw + 1 - g.left) * c;
                    let (mut ox, row) = (0, oy * g.ow);
                    // SAFETY: pixels `ox..ox + N` are outputs of this row
                    // (`ox + N <= ow`), so their windows lie inside the padded
                    // map and their outputs inside `out`, as the caller
                    // asserted for every window; blocks stay inside `c`.
                    unsafe {
                        while ox + 8 <= g.ow {
                            pixels::<8, 1, S>(at, first + ox * S * c, (row + ox) * c);
                            ox += 8;
                        }
                        while ox + 4 <= g.ow {
                            pixels::<4, 2, S>(at, first + ox * S * c, (row + ox) * c);
                            ox += 4;
                        }
                        let (tl, o) = (first + ox * S * c, (row + ox) * c);
                        match g.ow - ox {
                            3 => pixels::<3, 2, S>(at, tl, o),
                            2 => pixels::<2, 2, S>(at, tl, o),
                            1 => pixels::<1, 3, S>(at, tl, o),
                            _ => {}
                        }
                    }
                }
            }

            // `x` is the input with a one-pixel zero border, so every window
            // lies inside: no edge cases (same padding never pads more than
            // one pixel on a side for k = 3). Every tap of every window lies
            // inside the padded map, checked once here (a `Geometry` is
            // plain data): the bottom-right tap of the last window is at
            // padded row `(oh - 1) stride + 3 - top`, column likewise, at
            // most `h + 1` and `w + 1`; `c` is a whole number of blocks and
            // `x` holds `(h + 2)(w + 2) c` values.
            let pw = g.w + 2;
            assert!(
                g.oh > 0
                    && g.ow > 0
                    && g.top <= 1
                    && g.left <= 1
                    && (g.stride == 1 || g.stride == 2)
                    && (g.oh - 1) * g.stride + 2 <= g.h + g.top
                    && (g.ow - 1) * g.stride + 2 <= g.w + g.left
                    && c % $lanes == 0
                    && x.len() >= (g.h + 2) * pw * c
                    && out.len() >= g.oh * g.ow * c
                    && wt.len() >= 9 * c
                    && bias.len() >= c,
                "depthwise: the windows do not fit the padded map"
            );
            let at = At {
                x: x.as_ptr(),
                wt: wt.as_ptr(),
                bias: bias.as_ptr(),
                out: out.as_mut_ptr(),
                c,
                pw,
            };
            if g.stride == 1 {
                rows::<1>(g, at);
            } else {
                rows::<2>(g, at);
            }
        }
    };
}

depthwise_simd!(
    depthwise_avx2,
    "avx2,fma",
    8,
    __m256,
    _mm256_loadu_ps,
    _mm256_storeu_ps,
    _mm256_fmadd_ps,
    _mm256_max_ps,
    _mm256_min_ps,
    _mm256_set1_ps,
    _mm256_setzero_ps
);
depthwise_simd!(
    depthwise_avx512,
    "avx512f",
    16,
    __m512,
    _mm512_loadu_ps,
    _mm512_storeu_ps,
    _mm512_fmadd_ps,
    _mm512_max_ps,
    _mm512_min_ps,
    _mm512_set1_ps,
    _mm512_setzero_ps
);

/// Whether this CPU runs the AVX-512 variant.
#[cfg(target_arch = "x86_64")]
fn has_avx512() -> bool {
    use std::sync::OnceLock;
    static HAS: OnceLock<bool> = OnceLock::new();
    *HAS.get_or_init(|| is_x86_feature_detected!("avx512f"))
}

/// The portable depthwise kernel: taps outside the map are skipped.
fn depthwise_portable(
    g: &Geometry,
    c: usize,
    x: &[f32],
    wt: &[f32],
    bias: &[f32],
    out: &mut [f32],
) {
    for oy in 0..g.oh {
        for ox in 0..g.ow {
            let o = &mut out[(oy * g.ow + ox) * c..][..c];
            o.copy_from_slice(&bias[..c]);
            for ky in 0..3 {
                let Some(iy) = Geometry::src(oy, ky, g.stride, g.top, g.h) else {
                    continue;
                };
                for kx in 0..3 {
                    let Some(ix) = Geometry::src(ox, kx, g.stride, g.left, g.w) else {
                        continue;
                    };
                    let xv = &x[(iy * g.w + ix) * c..][..c];
                    let wv = &wt[(ky * 3 + kx) * c..][..c];
                    for ((o, &xv), &wv) in o.iter_mut().zip(xv).zip(wv) {
                        *o += xv * wv;
                    }
                }
            }
            for v in o.iter_mut() {
                *v = v.clamp(0.0, 6.0);
            }
        }
    }
}

/// im2col of the stem: `x` is `h x w x cin`, `cols` gets one row of
/// `9 * cin` values (`[ky][kx][ci]`, 0 outside the map) per output pixel.
/// A window inside the map takes each kernel row as one run of `3 cin`
/// contiguous values, copied value by value (the runs are 3 to 9 long, too
/// short for a `memcpy` call to pay).
pub fn im2col3x3(g: &Geometry, cin: usize, x: &[f32], cols: &mut [f32]) {
    let (k, run) = (9 * cin, 3 * cin);
    for oy in 0..g.oh {
        let rows: [Option<usize>; 3] =
            std::array::from_fn(|ky| Geometry::src(oy, ky, g.stride, g.top, g.h));
        for ox in 0..g.ow {
            let row = &mut cols[(oy * g.ow + ox) * k..][..k];
            let first = Geometry::src(ox, 0, g.stride, g.left, g.w);
            let inside = first.is_some_and(|ix| ix + 2 < g.w);
            for (ky, iy) in rows.iter().enumerate() {
                let dst = &mut row[ky * run..][..run];
                match (iy, first) {
                    (Some(iy), Some(ix)) if inside => {
                        for (d, s) in dst.iter_mut().zip(&x[(iy * g.w + ix) * cin..][..run]) {
                            *d = *s;
                        }
                    }
                    (Some(iy), _) => {
                        for (kx, dst) in dst.chunks_exact_mut(cin).enumerate() {
                            match Geometry::src(ox, kx, g.stride, g.left, g.w) {
                                Some(ix) => {
                                    for (d, s) in dst.iter_mut().zip(&x[(iy * g.w + ix) * cin..]) {
                                        *d = *s;
                                    }
                                }
                                None => dst.fill(0.0),
                            }
                        }
                    }
                    (None, _) => dst.fill(0.0),
                }
            }
        }
    }
}

/// Global average (`max = false`) or max pooling of `hw x c` into `c`.
pub fn pool(hw: usize, c: usize, x: &[f32], max: bool, out: &mut [f32]) {
    out[..c].copy_from_slice(&x[..c]);
    for p in 1..hw {
        let row = &x[p * c..][..c];
        for (o, &v) in out[..c].iter_mut().zip(row) {
            *o = if max { o.max(v) } else { *o + v };
        }
    }
    if !max {
        let inv = 1.0 / hw as f32;
        out[..c].iter_mut().for_each(|o| *o *= inv);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn overlapping_rows_multiply_as_their_copies_do() {
        // Rows 3 values apart, 7 long: each overlaps the next by 4.
        let (m, n, k, stride) = (11, 5, 7, 3);
        let a: Vec<f32> = (0..(m - 1) * stride + k)
            .map(|i| ((i * 37) % 23) as f32 - 11.0)
            .collect();
        let b: Vec<f32> = (0..k * n).map(|i| ((i * 13) % 17) as f32 * 0.25).collect();
        let copies: Vec<f32> = (0..m)
            .flat_map(|i| a[i * stride..i * stride + k].to_vec())
            .collect();
        let mut want = vec![1.0f32; m * n];
        matmul(m, n, k, &copies, &b, &mut want, true);
        let mut got = vec![1.0f32; m * n];
        matmul_rows(m, n, k, &a, stride, &b, &mut got, true);
        assert_eq!(got, want);
        // Without accumulation the old contents go.
        matmul_rows(m, n, k, &a, stride, &b, &mut got, false);
        matmul(m, n, k, &copies, &b, &mut want, false);
        assert_eq!(got, want);
    }

    #[test]
    fn im2col_equals_the_tap_by_tap_copy() {
        for (side, stride, cin) in [(9, 2, 1), (8, 2, 3), (7, 1, 3), (5, 2, 2)] {
            let g = Geometry::same(side, side, stride);
            let x: Vec<f32> = (0..side * side * cin).map(|i| i as f32 + 1.0).collect();
            let k = 9 * cin;
            let mut got = vec![f32::NAN; g.oh * g.ow * k];
            im2col3x3(&g, cin, &x, &mut got);
            for oy in 0..g.oh {
                for ox in 0..g.ow {
                    for t in 0..9 {
                        let iy = Geometry::src(oy, t / 3, g.stride, g.top, g.h);
                        let ix = Geometry::src(ox, t % 3, g.stride, g.left, g.w);
                        for c in 0..cin {
                            let want = match (iy, ix) {
                                (Some(iy), Some(ix)) => x[(iy * side + ix) * cin + c],
                                _ => 0.0,
                            };
                            assert_eq!(got[(oy * g.ow + ox) * k + t * cin + c], want);
                        }
                    }
                }
            }
        }
    }

    #[test]
    fn same_padding_matches_tensorflow() {
        assert_eq!(same_padding(80, 3, 2), (40, 0));
        assert_eq!(same_padding(5, 3, 2), (3, 1));
        assert_eq!(same_padding(7, 3, 1), (7, 1));
    }

    #[test]
    fn matmul_is_a_matrix_product() {
        let a = [1.0, 2.0, 3.0, 4.0, 5.0, 6.0]; // 2 x 3
        let b = [1.0, 0.0, 0.0, 1.0, 1.0, 1.0]; // 3 x 2
        let mut c = [10.0; 4];
        matmul(2, 2, 3, &a, &b, &mut c, false);
        assert_eq!(c, [4.0, 5.0, 10.0, 11.0]);
        matmul(2, 2, 3, &a, &b, &mut c, true);
        assert_eq!(c, [8.0, 10.0, 20.0, 22.0]);
    }

    #[test]
    fn few_row_products_equal_the_naive_sum() {
        for (m, n, k) in [(1, 8, 3), (3, 24, 17), (9, 1280, 40), (6, 16, 1)] {
            let a: Vec<f32> = (0..m * k).map(|i| (i as f32 * 0.7).sin()).collect();
            let b: Vec<f32> = (0..k * n).map(|i| (i as f32 * 0.3).cos()).collect();
            let mut c = vec![1.0; m * n];
            matmul(m, n, k, &a, &b, &mut c, true);
            for i in 0..m {
                for j in 0..n {
                    let want: f32 = 1.0 + (0..k).map(|p| a[i * k + p] * b[p * n + j]).sum::<f32>();
                    assert!((c[i * n + j] - want).abs() < 1e-4, "{m}x{n}x{k} at {i},{j}");
                }
            }
        }
    }

    #[test]
    #[cfg(target_arch = "x86_64")]
    fn every_depthwise_variant_equals_the_portable_one() {
        // Rows of every width the kernel splits differently (groups of 8,
        // of 4, and 1 to 3 left over, at both strides), and channel counts
        // of 1 to 5 blocks (so groups of 2 and 3 blocks leave 0 to 2 over).
        let cases = [
            (9, 1),
            (10, 2),
            (5, 2),
            (3, 1),
            (21, 1),
            (40, 2),
            (6, 1),
            (7, 1),
        ];
        let cases = cases
            .into_iter()
            .chain([(2, 1), (1, 1), (14, 2), (12, 2), (4, 2)]);
        for ((side, stride), c) in cases.flat_map(|g| [8, 16, 24, 32, 40].map(|c| (g, c))) {
            let g = Geometry::same(side, side, stride);
            let x: Vec<f32> = (0..side * side * c)
                .map(|i| (i as f32 * 0.13).sin())
                .collect();
            let wt: Vec<f32> = (0..9 * c).map(|i| (i as f32 * 0.07).cos()).collect();
            let bias: Vec<f32> = (0..c).map(|i| i as f32 * 0.01).collect();
            let n = g.oh * g.ow * c;
            let mut want = vec![0.0; n];
            depthwise_portable(&g, c, &x, &wt, &bias, &mut want);
            // Garbage in the middle before the copy: the border alone must
            // be what pad_one zeroes, and the copy fills the rest.
            let mut pad = vec![f32::NAN; (side + 2) * (side + 2) * c];
            pad_one(side, side, c, &x, &mut pad);
            let mut got = vec![0.0; n];
            if has_avx2_fma() {
                // SAFETY: the CPU has AVX2 and FMA (checked on this line).
                unsafe { depthwise_avx2(&g, c, &pad, &wt, &bias, &mut got) };
                assert!(
                    got.iter().zip(&want).all(|(a, b)| (a - b).abs() < 1e-5),
                    "avx2 {side}/{stride}/{c}"
                );
            }
            if has_avx512() && c % 16 == 0 {
                // SAFETY: the CPU has AVX-512F (checked on this line).
                unsafe { depthwise_avx512(&g, c, &pad, &wt, &bias, &mut got) };
                assert!(
                    got.iter().zip(&want).all(|(a, b)| (a - b).abs() < 1e-5),
                    "avx512 {side}/{stride}/{c}"
                );
            }
        }
    }

    #[test]
    fn a_padded_input_gives_what_the_copying_kernel_gives() {
        // The engine's expansions write into the middle of the padded map
        // and zero its border; the result must be the copying kernel's,
        // bit for bit, whatever the middle held before.
        for (side, stride, c) in [(10, 1, 16), (9, 2, 24), (40, 2, 32), (5, 1, 48)] {
            if !reads_padded(c) {
                continue;
            }
            let g = Geometry::same(side, side, stride);
            let x: Vec<f32> = (0..side * side * c)
                .map(|i| (i as f32 * 0.29).sin() * 3.0)
                .collect();
            let wt: Vec<f32> = (0..9 * c).map(|i| (i as f32 * 0.05).cos()).collect();
            let bias: Vec<f32> = (0..c).map(|i| i as f32 * 0.02 - 0.1).collect();
            let n = g.oh * g.ow * c;
            let (mut want, mut got) = (vec![0.0; n], vec![1.0; n]);
            let mut pad = vec![0.0; (side + 2) * (side + 2) * c];
            depthwise_relu6(&g, c, &x, &wt, &bias, &mut want, &mut pad);
            let mut padded = vec![f32::NAN; (side + 2) * (side + 2) * c];
            zero_border(side, side, c, &mut padded);
            let pw = (side + 2) * c;
            for y in 0..side {
                padded[(y + 1) * pw + c..][..side * c]
                    .copy_from_slice(&x[y * side * c..(y + 1) * side * c]);
            }
            depthwise_relu6_padded(&g, c, &padded, &wt, &bias, &mut got);
            assert_eq!(
                got.iter().map(|v| v.to_bits()).collect::<Vec<_>>(),
                want.iter().map(|v| v.to_bits()).collect::<Vec<_>>(),
                "{side} / {stride}, {c} channels"
            );
        }
    }

    #[test]
    fn a_stride_the_vector_kernels_lack_runs_the_portable_one() {
        // Stride 3 on whole vectors of channels: the entry falls back to
        // the portable kernel rather than failing the vector kernel's check.
        let (g, c) = (Geometry::same(10, 10, 3), 16);
        let x: Vec<f32> = (0..100 * c).map(|i| (i as f32 * 0.21).sin()).collect();
        let wt: Vec<f32> = (0..9 * c).map(|i| (i as f32 * 0.09).cos()).collect();
        let bias = vec![0.05; c];
        let n = g.oh * g.ow * c;
        let (mut want, mut got) = (vec![0.0; n], vec![0.0; n]);
        depthwise_portable(&g, c, &x, &wt, &bias, &mut want);
        let mut pad = vec![0.0; 12 * 12 * c];
        depthwise_relu6(&g, c, &x, &wt, &bias, &mut got, &mut pad);
        assert_eq!(got, want);
    }

    #[test]
    fn depthwise_equals_a_direct_sum() {
        // 5 x 5, 2 channels, stride 2: output 3 x 3, padding 1 before.
        let g = Geometry::same(5, 5, 2);
        assert_eq!((g.oh, g.top), (3, 1));
        let x: Vec<f32> = (0..50).map(|i| (i as f32 * 0.37).sin()).collect();
        let wt: Vec<f32> = (0..18).map(|i| (i as f32 * 0.11).cos() * 0.3).collect();
        let bias = [0.1, -0.2];
        let mut out = vec![0.0; 18];
        let mut pad = vec![0.0; 7 * 7 * 2];
        depthwise_relu6(&g, 2, &x, &wt, &bias, &mut out, &mut pad);
        for oy in 0..3 {
            for ox in 0..3 {
                for c in 0..2 {
                    let mut s = bias[c];
                    for ky in 0..3 {
                        for kx in 0..3 {
                            let (iy, ix) = (oy * 2 + ky, ox * 2 + kx);
                            if (1..6).contains(&iy) && (1..6).contains(&ix) {
                                s += x[((iy - 1) * 5 + ix - 1) * 2 + c] * wt[(ky * 3 + kx) * 2 + c];
                            }
                        }
                    }
                    let want = s.clamp(0.0, 6.0);
                    assert!((out[(oy * 3 + ox) * 2 + c] - want).abs() < 1e-6);
                }
            }
        }
    }
}
