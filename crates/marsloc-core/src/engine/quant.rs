//! The engine's pointwise convolutions in int8 arithmetic: what the engine
//! runs for a model whose weights are stored as int8 (`marsloc export
//! --weights int8`), the peer of TFLite's int8 XNNPACK path.
//!
//! - **Weights**: symmetric int8 per output channel, with batch norm
//!   folded in. Folding scales each output channel, so an int8 file's codes
//!   come back exactly: the folded channel's largest weight is still code
//!   127.
//! - **Activations**: quantized per row (per pixel) when a layer runs, to
//!   7-bit unsigned codes over the row's own range: `x ~ lo + s q`,
//!   `q` in 0..=127. A per-row range needs no calibration data and follows
//!   the residual stream's values, which are signed and vary from block to
//!   block. Seven bits rather than eight because AVX2's `vpmaddubsw`
//!   multiplies u8 by i8 into pairs summed in i16: `2 x 127 x 127` fits,
//!   `2 x 255 x 127` would saturate.
//! - **Sums**: exact, in i32. The output is
//!   `scale_j (s sum_k q_k w_kj + lo sum_k w_kj) + bias_j`, then the
//!   residual and ReLU6 as in [`super::packed`].
//!
//! The weights are packed once, like [`super::packed`]'s, in panels of
//! sixteen output channels, with four consecutive input channels of a
//! column side by side: one 32-bit broadcast of four activation codes
//! meets eight columns' four weights in one `vpmaddubsw`. The AVX2 tile is
//! 6 rows by 16 columns (12 by 8 for a narrow last panel). On CPUs with
//! AVX-512 VNNI the tile is 12 rows by 16 columns, and a group of four
//! channels is one `vpdpbusd` per row: the 64 weight bytes of a group are
//! one register, and the instruction multiplies, sums the four products of
//! each column and adds them to its i32 sum, where AVX2 takes three
//! instructions for half as many. The codes' seven bits keep AVX2's pair
//! sums unsaturated, so both give the same integers, and the same epilogue
//! makes their outputs bit-identical. The portable tile computes the same
//! integer sums. Written here because no Rust crate does
//! an int8 product with this epilogue, and the model's layout is ours.
//!
//! Depthwise convolutions, the stem and dense layers stay in f32: together
//! they are a small part of the multiply-adds, and the depthwise layers'
//! per-channel weights differ by orders of magnitude.

use super::packed::{NR, Packed, TileBody, Tiles, run_tiles};

/// Input channels per group of weights a 32-bit broadcast meets.
const KQ: usize = 4;

/// The largest activation code (7 bits: see the module doc).
pub const QMAX: u8 = 127;

/// Weight bytes per group of panels (128 KiB, as in [`super::packed`]).
const GROUP_BYTES: usize = 128 * 1024;

/// A `k x n` weight matrix in int8 with its `n` biases, packed for
/// [`QPacked::apply`].
#[derive(Debug, Clone)]
pub struct QPacked {
    k: usize,
    /// `k` rounded up to whole groups of [`KQ`].
    kq: usize,
    n: usize,
    /// Panels of [`NR`] columns; in each, for every group of four input
    /// channels, `NR x 4` codes (column-major within the group).
    panels: Vec<i8>,
    /// Per column (padded to whole panels): the weights' scale, the sum of
    /// the column's codes, the bias.
    scale: Vec<f32>,
    colsum: Vec<f32>,
    bias: Vec<f32>,
}

/// Activation codes of `rows` rows, each `kq` long, with each row's scale
/// and offset; preallocated by the engine's arena.
#[derive(Debug, Clone, Default)]
pub struct QRows {
    codes: Vec<u8>,
    scale: Vec<f32>,
    lo: Vec<f32>,
}

impl QRows {
    /// Room for `rows` rows and `codes` codes in all.
    pub fn new(rows: usize, codes: usize) -> Self {
        Self {
            codes: vec![0; codes],
            scale: vec![0.0; rows],
            lo: vec![0.0; rows],
        }
    }

    /// Quantizes `m` rows of `a` (`m x k`, row-major) into rows of `kq`
    /// codes (the padding codes are 0), each over its own range.
    /// On AVX2 with any vector `tiles` this CPU runs.
    fn quantize(&mut self, tiles: Tiles, m: usize, k: usize, kq: usize, a: &[f32]) {
        assert!(
            self.codes.len() >= m * kq && self.scale.len() >= m && a.len() >= m * k,
            "quant: the activation scratch is smaller than the layer"
        );
        let vector = tiles.supported() >= Tiles::Avx2;
        for i in 0..m {
            let row = &a[i * k..][..k];
            let codes = &mut self.codes[i * kq..][..kq];
            codes[k..].fill(0);
            #[cfg(target_arch = "x86_64")]
            if vector {
                // SAFETY: `vector` implies the CPU supports AVX2 and FMA
                // (checked above), which is all `target_feature` requires;
                // the body is safe code.
                (self.scale[i], self.lo[i]) = unsafe { quantize_row_avx2(row, &mut codes[..k]) };
                continue;
            }
            let (lo, hi) = min_max(row);
            let s = (hi - lo) / QMAX as f32;
            let inv = if s > 0.0 { 1.0 / s } else { 0.0 };
            encode(row, lo, inv, &mut codes[..k]);
            self.scale[i] = s;
            self.lo[i] = lo;
        }
    }
}

/// One row's codes (`out`, as long as `x`) and its scale and offset: the
/// same values as [`min_max`] and [`encode`] (up to the fused multiply-add
/// moving a code that lies on a rounding tie), sixteen at a time. A row
/// is short (8 to 960 channels), so the per-row work is kept to a few
/// instructions: the horizontal extremes by shuffles, one store per
/// sixteen codes.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
fn quantize_row_avx2(x: &[f32], out: &mut [u8]) -> (f32, f32) {
    use super::kernels::load8;
    use std::arch::x86_64::*;
    let chunks = x.chunks_exact(8);
    let tail = chunks.remainder();
    let (mut lo, mut hi) = (
        _mm256_set1_ps(f32::INFINITY),
        _mm256_set1_ps(f32::NEG_INFINITY),
    );
    for c in chunks.clone() {
        let v = load8(c.try_into().expect("eight values"));
        lo = _mm256_min_ps(lo, v);
        hi = _mm256_max_ps(hi, v);
    }
    // Horizontal extremes: halves, then pairs, then neighbours.
    let l = _mm_min_ps(_mm256_castps256_ps128(lo), _mm256_extractf128_ps::<1>(lo));
    let h = _mm_max_ps(_mm256_castps256_ps128(hi), _mm256_extractf128_ps::<1>(hi));
    let l = _mm_min_ps(l, _mm_movehl_ps(l, l));
    let h = _mm_max_ps(h, _mm_movehl_ps(h, h));
    let mut lo = _mm_cvtss_f32(_mm_min_ss(l, _mm_shuffle_ps::<1>(l, l)));
    let mut hi = _mm_cvtss_f32(_mm_max_ss(h, _mm_shuffle_ps::<1>(h, h)));
    for &v in tail {
        lo = lo.min(v);
        hi = hi.max(v);
    }
    let (lo, hi) = if lo > hi { (0.0, 0.0) } else { (lo, hi) };
    let s = (hi - lo) / QMAX as f32;
    let inv = if s > 0.0 { 1.0 / s } else { 0.0 };
    let (vlo, vinv, half) = (_mm256_set1_ps(lo), _mm256_set1_ps(inv), _mm256_set1_ps(0.5));
    let top = _mm256_set1_epi32(QMAX as i32);
    // Codes in order after the lane-wise packs: dwords 0, 4, 1, 5.
    let order = _mm256_setr_epi32(0, 4, 1, 5, 2, 6, 3, 7);
    let code = |c: &[f32]| {
        let v = load8(c.try_into().expect("eight values"));
        // (v - lo) inv + 0.5 >= 0.5, so truncation rounds it.
        let q = _mm256_cvttps_epi32(_mm256_fmadd_ps(_mm256_sub_ps(v, vlo), vinv, half));
        _mm256_min_epi32(q, top)
    };
    let body = x.len() - tail.len();
    let pairs = x[..body].chunks_exact(16);
    let single = pairs.remainder();
    let mut o = 0;
    for c in pairs {
        let b = _mm256_packus_epi16(_mm256_packs_epi32(code(&c[..8]), code(&c[8..])), top);
        let b = _mm256_permutevar8x32_epi32(b, order);
        let bytes: &mut [u8; 16] = (&mut out[o..o + 16]).try_into().expect("sixteen codes");
        // SAFETY: `bytes` is a valid, writable array of 16 bytes, borrowed
        // mutably; the store is unaligned.
        unsafe { _mm_storeu_si128(bytes.as_mut_ptr().cast(), _mm256_castsi256_si128(b)) };
        o += 16;
    }
    if !single.is_empty() {
        let b = _mm256_packus_epi16(_mm256_packs_epi32(code(single), top), top);
        let b = _mm256_permutevar8x32_epi32(b, order);
        let low = _mm_cvtsi128_si64(_mm256_castsi256_si128(b));
        out[o..o + 8].copy_from_slice(&low.to_le_bytes());
    }
    encode(tail, lo, inv, &mut out[body..]);
    (s, lo)
}

/// The smallest and largest value of `x` (0 and 0 when empty), with eight
/// running extremes so that the compiler vectorises it.
fn min_max(x: &[f32]) -> (f32, f32) {
    let (mut lo, mut hi) = ([f32::INFINITY; 8], [f32::NEG_INFINITY; 8]);
    let chunks = x.chunks_exact(8);
    for &v in chunks.remainder() {
        lo[0] = lo[0].min(v);
        hi[0] = hi[0].max(v);
    }
    for c in chunks {
        for i in 0..8 {
            lo[i] = if c[i] < lo[i] { c[i] } else { lo[i] };
            hi[i] = if c[i] > hi[i] { c[i] } else { hi[i] };
        }
    }
    let lo = lo.iter().copied().fold(f32::INFINITY, f32::min);
    let hi = hi.iter().copied().fold(f32::NEG_INFINITY, f32::max);
    if lo > hi { (0.0, 0.0) } else { (lo, hi) }
}

/// The codes of `x` over `lo + q / inv`: round to nearest, within 0..=127.
fn encode(x: &[f32], lo: f32, inv: f32, out: &mut [u8]) {
    for (o, &v) in out.iter_mut().zip(x) {
        // v >= lo, so the sum is >= 0.5 and truncation rounds it.
        *o = (((v - lo) * inv + 0.5) as u32).min(QMAX as u32) as u8;
    }
}

impl QPacked {
    /// Quantizes `w` (`k x n`, row-major, f32) per column and packs it,
    /// with `bias` (`n`).
    pub fn new(k: usize, n: usize, w: &[f32], bias: &[f32]) -> Self {
        assert!(w.len() == k * n && bias.len() == n, "quant: shapes");
        let (np, kq) = (n.div_ceil(NR), k.div_ceil(KQ) * KQ);
        let mut scale = vec![0.0; np * NR];
        let mut colsum = vec![0.0; np * NR];
        let mut panels = vec![0i8; np * kq * NR];
        for j in 0..n {
            let amax = (0..k).map(|p| w[p * n + j].abs()).fold(0.0f32, f32::max);
            let s = amax / 127.0;
            let inv = if s > 0.0 { 1.0 / s } else { 0.0 };
            let (p, c) = (j / NR, j % NR);
            let mut sum = 0i32;
            for kk in 0..k {
                let q = (w[kk * n + j] * inv).round().clamp(-127.0, 127.0) as i8;
                panels[p * kq * NR + (kk / KQ) * NR * KQ + c * KQ + kk % KQ] = q;
                sum += q as i32;
            }
            scale[j] = s;
            colsum[j] = sum as f32;
        }
        let mut padded = vec![0.0; np * NR];
        padded[..n].copy_from_slice(bias);
        Self {
            k,
            kq,
            n,
            panels,
            scale,
            colsum,
            bias: padded,
        }
    }

    /// The int8 form of an f32 packed layer.
    pub fn from_packed(p: &Packed) -> Self {
        let (w, bias) = p.unpack();
        Self::new(p.k(), p.n(), &w, &bias)
    }

    /// The f32 layer these codes stand for (`code x scale`).
    pub fn to_packed(&self) -> Packed {
        let (k, n) = (self.k, self.n);
        let mut w = vec![0.0; k * n];
        for kk in 0..k {
            for j in 0..n {
                let at = (j / NR) * self.kq * NR + (kk / KQ) * NR * KQ + (j % NR) * KQ + kk % KQ;
                w[kk * n + j] = self.panels[at] as f32 * self.scale[j];
            }
        }
        Packed::new(k, n, &w, &self.bias[..n])
    }

    /// Input channels.
    pub fn k(&self) -> usize {
        self.k
    }

    /// Input channels rounded up to whole groups of four: a row's codes.
    pub fn kq(&self) -> usize {
        self.kq
    }

    /// Output channels.
    pub fn n(&self) -> usize {
        self.n
    }

    /// `c[m x n] = a[m x k] w + bias` with `a` quantized per row into
    /// `q`, or with `accumulate` `c += a w + bias`; then ReLU6 when
    /// `relu6`.
    pub fn apply(
        &self,
        m: usize,
        a: &[f32],
        q: &mut QRows,
        c: &mut [f32],
        relu6: bool,
        accumulate: bool,
    ) {
        self.apply_on(Tiles::best(), m, a, q, c, (relu6, accumulate));
    }

    /// [`QPacked::apply`] (`epilogue`: ReLU6, accumulate) on the tiles of
    /// `tiles` (or the widest this CPU runs, where it runs no such tiles).
    fn apply_on(
        &self,
        tiles: Tiles,
        m: usize,
        a: &[f32],
        q: &mut QRows,
        c: &mut [f32],
        (relu6, accumulate): (bool, bool),
    ) {
        let (k, kq, n) = (self.k, self.kq, self.n);
        assert!(
            a.len() >= m * k && c.len() >= m * n,
            "quant: a matrix is shorter than its shape"
        );
        if m == 0 || n == 0 {
            return;
        }
        q.quantize(tiles, m, k, kq, a);
        let group = (GROUP_BYTES / (kq * NR).max(1)).max(1);
        run_tiles(tiles, m, n, group, c, |i, rows, p| {
            let j0 = p * NR;
            QTile {
                kq,
                codes: &q.codes[i * kq..(i + rows) * kq],
                row_scale: &q.scale[i..i + rows],
                row_lo: &q.lo[i..i + rows],
                panel: &self.panels[p * kq * NR..(p + 1) * kq * NR],
                scale: self.scale[j0..j0 + NR].try_into().expect("a whole panel"),
                colsum: self.colsum[j0..j0 + NR].try_into().expect("a whole panel"),
                bias: self.bias[j0..j0 + NR].try_into().expect("a whole panel"),
                width: (n - j0).min(NR),
                relu6,
                accumulate,
            }
        });
    }
}

/// One output tile's inputs: up to [`super::packed::MR`] rows of codes (`kq` apart) with
/// their scales and offsets, one panel and its columns' scales, code sums
/// and biases, and how many of its columns are real.
#[derive(Clone, Copy)]
struct QTile<'a> {
    kq: usize,
    codes: &'a [u8],
    row_scale: &'a [f32],
    row_lo: &'a [f32],
    panel: &'a [i8],
    scale: &'a [f32; NR],
    colsum: &'a [f32; NR],
    bias: &'a [f32; NR],
    width: usize,
    relu6: bool,
    accumulate: bool,
}

impl TileBody for QTile<'_> {
    #[cfg(target_arch = "x86_64")]
    unsafe fn avx512(&self, rows: usize, c: &mut [f32], ldc: usize) {
        // SAFETY: the caller guarantees AVX-512 F, BW and VNNI, which is all
        // `target_feature` requires; the body is safe code.
        unsafe { qtile_avx512_rows(rows, self, c, ldc) }
    }

    #[cfg(target_arch = "x86_64")]
    unsafe fn avx2(&self, rows: usize, c: &mut [f32], ldc: usize) {
        // SAFETY: the caller guarantees AVX2 and FMA, which is all
        // `target_feature` requires; the body is safe code.
        unsafe { qtile_avx2_rows(rows, self, c, ldc) }
    }

    fn portable(&self, rows: usize, c: &mut [f32], ldc: usize) {
        qtile_portable(rows, self, c, ldc);
    }
}

/// The epilogue of one value: the integer sum back to the layer's units,
/// plus the bias (and what `c` held), clamped by ReLU6 when asked.
fn finish(t: &QTile, r: usize, j: usize, sum: i32, held: f32) -> f32 {
    let v = t.scale[j] * (t.row_scale[r] * sum as f32 + t.row_lo[r] * t.colsum[j]) + t.bias[j];
    let v = if t.accumulate { v + held } else { v };
    if t.relu6 { v.clamp(0.0, 6.0) } else { v }
}

/// The portable tile: the same integer sums as the vector tile, row by row.
fn qtile_portable(rows: usize, t: &QTile, c: &mut [f32], ldc: usize) {
    for r in 0..rows {
        let codes = &t.codes[r * t.kq..][..t.kq];
        let mut acc = [0i32; NR];
        for (g, w) in codes.chunks_exact(KQ).zip(t.panel.chunks_exact(NR * KQ)) {
            for (col, s) in acc.iter_mut().enumerate() {
                let w = &w[col * KQ..][..KQ];
                *s += (0..KQ).map(|i| g[i] as i32 * w[i] as i32).sum::<i32>();
            }
        }
        let out = &mut c[r * ldc..][..t.width];
        for (j, o) in out.iter_mut().enumerate() {
            *o = finish(t, r, j, acc[j], *o);
        }
    }
}

/// Dispatches a tile of `rows` (1 to [`super::packed::MR`]) rows to its unrolled bodies:
/// two vectors per row in blocks of up to five rows, or one vector per row
/// in blocks of up to six where the panel's real columns fit in eight,
/// the rows split into blocks as even as possible (9 rows as 5 + 4, not
/// 4 + 4 + 1: a block loads the panel's weights once whatever its height).
/// Smaller blocks than [`super::packed`]'s because each sum needs a
/// temporary and a vector of ones beside it: with more than ten
/// accumulators the sixteen vector registers spill.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
fn qtile_avx2_rows(rows: usize, t: &QTile, c: &mut [f32], ldc: usize) {
    let most = if t.width > 8 { 5 } else { 6 };
    let blocks = rows.div_ceil(most);
    let mut r0 = 0;
    for b in 0..blocks {
        let height = (rows - r0) / (blocks - b);
        let part = QTile {
            codes: &t.codes[r0 * t.kq..],
            row_scale: &t.row_scale[r0..],
            row_lo: &t.row_lo[r0..],
            ..*t
        };
        let c = &mut c[r0 * ldc..];
        match (most, height) {
            (5, 1) => qtile_avx2::<1, 2>(&part, c, ldc),
            (5, 2) => qtile_avx2::<2, 2>(&part, c, ldc),
            (5, 3) => qtile_avx2::<3, 2>(&part, c, ldc),
            (5, 4) => qtile_avx2::<4, 2>(&part, c, ldc),
            (5, _) => qtile_avx2::<5, 2>(&part, c, ldc),
            (_, 1) => qtile_avx2::<1, 1>(&part, c, ldc),
            (_, 2) => qtile_avx2::<2, 1>(&part, c, ldc),
            (_, 3) => qtile_avx2::<3, 1>(&part, c, ldc),
            (_, 4) => qtile_avx2::<4, 1>(&part, c, ldc),
            (_, 5) => qtile_avx2::<5, 1>(&part, c, ldc),
            _ => qtile_avx2::<6, 1>(&part, c, ldc),
        }
        r0 += height;
    }
}

/// `R` rows by `8 V` columns of i32 sums in registers: each group of four
/// input channels loads the panel's `V` weight vectors once and broadcasts
/// four codes of each row.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
fn qtile_avx2<const R: usize, const V: usize>(t: &QTile, c: &mut [f32], ldc: usize) {
    use super::kernels::{load8, store8};
    use std::arch::x86_64::*;
    let kq = t.kq;
    assert!(
        t.codes.len() >= R * kq && t.panel.len() >= kq * NR && t.row_scale.len() >= R,
        "quant: tile shapes"
    );
    assert!(V * 8 <= NR && t.width <= V * 8, "quant: tile width");
    let ones = _mm256_set1_epi16(1);
    let mut acc = [[_mm256_setzero_si256(); V]; R];
    let (a, w) = (t.codes.as_ptr(), t.panel.as_ptr());
    for g in 0..kq / KQ {
        // SAFETY: g < kq / 4, so the group's weights (64 bytes from
        // g * 64, of which the first 32 V are read) end at most at
        // kq * 16 <= panel.len(), and row r's four codes (from
        // r * kq + 4 g, r < R) end at most at R * kq <= codes.len(): both
        // asserted above. The loads are unaligned and only read.
        unsafe {
            let mut wv = [_mm256_setzero_si256(); V];
            for (h, v) in wv.iter_mut().enumerate() {
                *v = _mm256_loadu_si256(w.add(g * NR * KQ + 32 * h).cast());
            }
            for (r, acc) in acc.iter_mut().enumerate() {
                let x = _mm256_set1_epi32(a.add(r * kq + g * KQ).cast::<i32>().read_unaligned());
                for (s, wv) in acc.iter_mut().zip(wv) {
                    let pairs = _mm256_maddubs_epi16(x, wv);
                    *s = _mm256_add_epi32(*s, _mm256_madd_epi16(pairs, ones));
                }
            }
        }
    }
    let mut scale = [_mm256_setzero_ps(); V];
    let mut colsum = [_mm256_setzero_ps(); V];
    let mut bias = [_mm256_setzero_ps(); V];
    for h in 0..V {
        let part = |x: &[f32; NR]| load8(x[8 * h..][..8].try_into().expect("eight values"));
        scale[h] = part(t.scale);
        colsum[h] = part(t.colsum);
        bias[h] = part(t.bias);
    }
    let (zero, six) = (_mm256_setzero_ps(), _mm256_set1_ps(6.0));
    for (r, sums) in acc.into_iter().enumerate() {
        let (s, lo) = (_mm256_set1_ps(t.row_scale[r]), _mm256_set1_ps(t.row_lo[r]));
        let out = &mut c[r * ldc..][..t.width];
        // The tile's part of this row, padded to whole vectors where the
        // panel is the last and narrower (the common case stores direct).
        let mut buf = [[0.0f32; 8]; V];
        let whole = t.width == 8 * V;
        if t.accumulate && !whole {
            buf.as_flattened_mut()[..t.width].copy_from_slice(out);
        }
        for h in 0..V {
            let x = _mm256_mul_ps(lo, colsum[h]);
            let x = _mm256_fmadd_ps(s, _mm256_cvtepi32_ps(sums[h]), x);
            let mut v = _mm256_fmadd_ps(scale[h], x, bias[h]);
            if t.accumulate {
                let held = if whole {
                    load8(out[8 * h..][..8].try_into().expect("eight values"))
                } else {
                    load8(&buf[h])
                };
                v = _mm256_add_ps(v, held);
            }
            if t.relu6 {
                v = _mm256_min_ps(_mm256_max_ps(v, zero), six);
            }
            if whole {
                store8(
                    (&mut out[8 * h..][..8]).try_into().expect("eight values"),
                    v,
                );
            } else {
                store8(&mut buf[h], v);
            }
        }
        if !whole {
            out.copy_from_slice(&buf.as_flattened()[..t.width]);
        }
    }
}

/// Dispatches a tile of `rows` (1 to [`super::packed::MR`]) rows to its
/// unrolled body: one 16-lane vector of sums per row, all rows in one
/// block (twelve accumulators of the 32 vector registers).
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f,avx512bw,avx512vnni")]
fn qtile_avx512_rows(rows: usize, t: &QTile, c: &mut [f32], ldc: usize) {
    match rows {
        1 => qtile_avx512::<1>(t, c, ldc),
        2 => qtile_avx512::<2>(t, c, ldc),
        3 => qtile_avx512::<3>(t, c, ldc),
        4 => qtile_avx512::<4>(t, c, ldc),
        5 => qtile_avx512::<5>(t, c, ldc),
        6 => qtile_avx512::<6>(t, c, ldc),
        7 => qtile_avx512::<7>(t, c, ldc),
        8 => qtile_avx512::<8>(t, c, ldc),
        9 => qtile_avx512::<9>(t, c, ldc),
        10 => qtile_avx512::<10>(t, c, ldc),
        11 => qtile_avx512::<11>(t, c, ldc),
        _ => qtile_avx512::<12>(t, c, ldc),
    }
}

/// `R` rows by the panel's 16 columns of i32 sums in registers: each
/// group of four input channels loads the panel's 64 weight bytes once
/// and meets four codes of each row in one `vpdpbusd`. The epilogue is
/// the AVX2 tile's, operation for operation.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f,avx512bw,avx512vnni")]
fn qtile_avx512<const R: usize>(t: &QTile, c: &mut [f32], ldc: usize) {
    use super::kernels::{load16, store16};
    use std::arch::x86_64::*;
    let kq = t.kq;
    assert!(
        t.codes.len() >= R * kq && t.panel.len() >= kq * NR && t.row_scale.len() >= R,
        "quant: tile shapes"
    );
    assert!(t.width <= NR, "quant: tile width");
    let mut acc = [_mm512_setzero_si512(); R];
    let (a, w) = (t.codes.as_ptr(), t.panel.as_ptr());
    for g in 0..kq / KQ {
        // SAFETY: g < kq / 4, so the group's 64 weight bytes (from g * 64)
        // end at most at kq * 16 <= panel.len(), and row r's four codes
        // (from r * kq + 4 g, r < R) end at most at R * kq <= codes.len():
        // both asserted above. The loads are unaligned and only read.
        unsafe {
            let wv = _mm512_loadu_si512(w.add(g * NR * KQ).cast());
            for (r, acc) in acc.iter_mut().enumerate() {
                let x = _mm512_set1_epi32(a.add(r * kq + g * KQ).cast::<i32>().read_unaligned());
                *acc = _mm512_dpbusd_epi32(*acc, x, wv);
            }
        }
    }
    let (scale, colsum, bias) = (load16(t.scale), load16(t.colsum), load16(t.bias));
    let (zero, six) = (_mm512_setzero_ps(), _mm512_set1_ps(6.0));
    for (r, sums) in acc.into_iter().enumerate() {
        let (s, lo) = (_mm512_set1_ps(t.row_scale[r]), _mm512_set1_ps(t.row_lo[r]));
        let out = &mut c[r * ldc..][..t.width];
        let x = _mm512_mul_ps(lo, colsum);
        let x = _mm512_fmadd_ps(s, _mm512_cvtepi32_ps(sums), x);
        let mut v = _mm512_fmadd_ps(scale, x, bias);
        match <&mut [f32; NR]>::try_from(&mut *out) {
            // A whole panel (the common case) loads and stores in place.
            Ok(whole) => {
                if t.accumulate {
                    v = _mm512_add_ps(v, load16(whole));
                }
                if t.relu6 {
                    v = _mm512_min_ps(_mm512_max_ps(v, zero), six);
                }
                store16(whole, v);
            }
            // The last, narrower panel goes through a padded copy.
            Err(_) => {
                let mut buf = [0.0f32; NR];
                buf[..t.width].copy_from_slice(out);
                if t.accumulate {
                    v = _mm512_add_ps(v, load16(&buf));
                }
                if t.relu6 {
                    v = _mm512_min_ps(_mm512_max_ps(v, zero), six);
                }
                store16(&mut buf, v);
                out.copy_from_slice(&buf[..t.width]);
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn data(m: usize, k: usize, n: usize) -> (Vec<f32>, Vec<f32>, Vec<f32>, Vec<f32>) {
        let a = (0..m * k)
            .map(|i| (i as f32 * 0.37).sin() * 2.0 + 0.3)
            .collect();
        let w = (0..k * n).map(|i| (i as f32 * 0.11).cos() * 0.5).collect();
        let bias = (0..n).map(|j| j as f32 * 0.1 - 0.7).collect();
        let c0 = (0..m * n).map(|i| (i as f32 * 0.05).sin()).collect();
        (a, w, bias, c0)
    }

    /// What the int8 product stands for, in f64: the codes of `a` and of
    /// the weights, dequantized, multiplied and summed exactly.
    fn exact(m: usize, q: &QPacked, rows: &QRows, c0: &[f32], epi: (bool, bool)) -> Vec<f64> {
        let (k, kq, n) = (q.k, q.kq, q.n);
        let f = q.to_packed();
        let (w, bias) = f.unpack();
        (0..m * n)
            .map(|at| {
                let (i, j) = (at / n, at % n);
                let x = |p: usize| {
                    rows.lo[i] as f64 + rows.scale[i] as f64 * rows.codes[i * kq + p] as f64
                };
                let mut s = bias[j] as f64 + if epi.1 { c0[at] as f64 } else { 0.0 };
                s += (0..k).map(|p| x(p) * w[p * n + j] as f64).sum::<f64>();
                if epi.0 { s.clamp(0.0, 6.0) } else { s }
            })
            .collect()
    }

    #[test]
    fn int8_products_equal_their_codes_exact_product_for_every_shape_and_epilogue() {
        // The f32 kernels' awkward shapes, and k not a multiple of four.
        let awkward = crate::engine::packed::tests::AWKWARD_SHAPES;
        for &(m, k, n) in awkward.iter().chain(&[(20, 98, 17)]) {
            let (a, w, bias, c0) = data(m, k, n);
            let q = QPacked::new(k, n, &w, &bias);
            for relu6 in [false, true] {
                for accumulate in [false, true] {
                    // Every kind of tile (and its quantizer) this CPU runs.
                    for tiles in Tiles::available() {
                        let mut rows = QRows::new(m, m * q.kq());
                        let mut got = c0.clone();
                        let epilogue = (relu6, accumulate);
                        q.apply_on(tiles, m, &a, &mut rows, &mut got, epilogue);
                        let want = exact(m, &q, &rows, &c0, epilogue);
                        let worst = got
                            .iter()
                            .zip(&want)
                            .map(|(&g, &w)| (g as f64 - w).abs() / w.abs().max(1.0))
                            .fold(0.0f64, f64::max);
                        assert!(worst < 1e-5, "{m}x{k}x{n} {epilogue:?} {tiles:?}: {worst}");
                    }
                }
            }
        }
    }

    #[test]
    fn int8_products_are_within_their_quantization_error_of_the_f32_product() {
        // Each product term errs by at most half a step of the activation
        // (range / 254) times the weight, plus the activation times half a
        // weight step (max |w| / 254): the bound summed over k.
        let (m, k, n) = (9, 96, 24);
        let (a, w, bias, _) = data(m, k, n);
        let q = QPacked::new(k, n, &w, &bias);
        let mut rows = QRows::new(m, m * q.kq());
        let mut got = vec![0.0; m * n];
        q.apply(m, &a, &mut rows, &mut got, false, false);
        let (mut err2, mut model2) = (0.0f64, 0.0f64);
        for i in 0..m {
            let row = &a[i * k..][..k];
            let (lo, hi) = min_max(row);
            for j in 0..n {
                let wmax = (0..k).map(|p| w[p * n + j].abs()).fold(0.0f32, f32::max);
                let want: f32 = bias[j] + (0..k).map(|p| row[p] * w[p * n + j]).sum::<f32>();
                let bound: f32 = (0..k)
                    .map(|p| (hi - lo) / 254.0 * w[p * n + j].abs() + row[p].abs() * wmax / 254.0)
                    .sum();
                let err = (got[i * n + j] - want).abs();
                assert!(err <= bound * 1.01 + 1e-5, "({i}, {j}): {err} > {bound}");
                // Rounding errors are uniform over a step (variance
                // step^2 / 12) and independent: their expected square.
                let (da, dw) = ((hi - lo) / 127.0, wmax / 127.0);
                err2 += (err * err) as f64;
                model2 += (0..k)
                    .map(|p| {
                        let (x, y) = (row[p] as f64, w[p * n + j] as f64);
                        (da as f64).powi(2) / 12.0 * y * y + (dw as f64).powi(2) / 12.0 * x * x
                    })
                    .sum::<f64>();
            }
        }
        // The errors are rounding's, not a bias: their RMS is what
        // independent roundings give, within a factor of 2 either way.
        let ratio = (err2 / model2).sqrt();
        assert!(
            (0.5..2.0).contains(&ratio),
            "RMS error / rounding's {ratio}"
        );
    }

    #[cfg(target_arch = "x86_64")]
    #[test]
    fn vector_quantization_equals_the_portable_one() {
        if !crate::engine::kernels::has_avx2_fma() {
            return;
        }
        for len in (0..41).chain([96, 97, 672, 960]) {
            for shift in [0.0f32, 3.0, -2.5] {
                let x: Vec<f32> = (0..len)
                    .map(|i| (i as f32 * 0.71).sin() * 1.7 + shift)
                    .collect();
                let constant = vec![shift; len];
                for row in [&x, &constant] {
                    let (lo, hi) = min_max(row);
                    let s = (hi - lo) / QMAX as f32;
                    let mut want = vec![0u8; len];
                    encode(row, lo, if s > 0.0 { 1.0 / s } else { 0.0 }, &mut want);
                    let mut got = vec![0u8; len];
                    // SAFETY: AVX2 and FMA are present (checked above).
                    let (gs, glo) = unsafe { quantize_row_avx2(row, &mut got) };
                    assert_eq!((gs, glo), (s, lo), "len {len}");
                    // A fused multiply-add may move a code on a tie by one.
                    for (g, w) in got.iter().zip(&want) {
                        assert!(g.abs_diff(*w) <= 1, "len {len}: {g} {w}");
                    }
                    assert!(got.iter().all(|&q| q <= QMAX));
                    let ties = got.iter().zip(&want).filter(|(g, w)| g != w).count();
                    assert!(ties * 20 <= len.max(20), "len {len}: {ties} differ");
                }
            }
        }
    }

    #[test]
    fn the_vnni_tiles_give_the_avx2_tiles_bits() {
        // The same integer sums (seven-bit codes never saturate AVX2's
        // pairs) and the same epilogue: the same bits, on every shape.
        let tiles = Tiles::available();
        if !tiles.contains(&Tiles::Avx512) {
            return;
        }
        let awkward = crate::engine::packed::tests::AWKWARD_SHAPES;
        for &(m, k, n) in awkward.iter().chain(&[(20, 98, 17), (12, 960, 160)]) {
            // Codes at both ends of 0..=127 and weights at +-127: the
            // largest pair sums AVX2 meets.
            let (mut a, mut w, bias, c0) = data(m, k, n);
            for (i, v) in a.iter_mut().enumerate().filter(|(i, _)| i % 7 == 0) {
                *v = if i % 2 == 0 { 40.0 } else { -40.0 };
            }
            for (i, v) in w.iter_mut().enumerate().filter(|(i, _)| i % 5 == 0) {
                *v = if i % 2 == 0 { 3.0 } else { -3.0 };
            }
            let q = QPacked::new(k, n, &w, &bias);
            for relu6 in [false, true] {
                for accumulate in [false, true] {
                    let run = |t| {
                        let mut rows = QRows::new(m, m * q.kq());
                        let mut got = c0.clone();
                        q.apply_on(t, m, &a, &mut rows, &mut got, (relu6, accumulate));
                        got.iter().map(|v| v.to_bits()).collect::<Vec<_>>()
                    };
                    assert_eq!(
                        run(Tiles::Avx512),
                        run(Tiles::Avx2),
                        "{m}x{k}x{n} {relu6} {accumulate}"
                    );
                }
            }
        }
    }

    #[test]
    fn codes_round_trip_through_the_packed_layer_exactly() {
        // Quantizing the f32 layer the codes stand for gives the codes
        // back: what makes an int8 file's folded weights exact.
        let (_, w, bias, _) = data(1, 40, 21);
        let q = QPacked::new(40, 21, &w, &bias);
        let again = QPacked::from_packed(&q.to_packed());
        assert_eq!(q.panels, again.panels);
        assert_eq!(q.colsum, again.colsum);
        for (x, y) in q.scale.iter().zip(&again.scale) {
            assert!((x - y).abs() <= 1e-6 * x.abs(), "{x} {y}");
        }
    }

    #[test]
    fn constant_rows_and_zero_columns_are_exact() {
        // A row of one value has no range (scale 0, every code 0): the
        // product is that value times the column sum of the weights. A
        // column of zeros has scale 0 and gives its bias.
        let (k, n) = (12, 9);
        let mut w: Vec<f32> = (0..k * n).map(|i| (i as f32 * 0.3).sin()).collect();
        for kk in 0..k {
            w[kk * n + 4] = 0.0;
        }
        let bias: Vec<f32> = (0..n).map(|j| j as f32).collect();
        let q = QPacked::new(k, n, &w, &bias);
        let a = vec![1.5f32; 2 * k];
        let mut rows = QRows::new(2, 2 * q.kq());
        let mut got = vec![0.0; 2 * n];
        q.apply(2, &a, &mut rows, &mut got, false, false);
        assert_eq!(got[4], 4.0);
        let deq = q.to_packed().unpack().0;
        for j in 0..n {
            let want = bias[j] + 1.5 * (0..k).map(|p| deq[p * n + j]).sum::<f32>();
            assert!((got[j] - want).abs() < 1e-4, "{j}: {} {want}", got[j]);
        }
    }
}
