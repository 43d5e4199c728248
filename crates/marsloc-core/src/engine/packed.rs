//! The engine's pointwise convolutions: `c = a w + bias` (optionally added
//! to what `c` holds, then clamped by ReLU6) with `w` packed once, at load.
//!
//! Written here rather than on the `gemm` crate because of MobileNetV2's
//! shapes at batch 1: most pointwise layers have 8 to 96 input and output
//! channels, so a product is small and `gemm`'s fixed costs are a large
//! part of it. It packs both operands on every call and cannot fuse an
//! epilogue, so the bias and ReLU6 took a second pass over the output
//! (`perf` on the engine bench, plain input, alpha 0.35, batch 1: the GEMM
//! 46 % of the time, the bias pass 4.5 %, gemm's per-call thread-local
//! scratch 2.6 %). Here the weights are packed in panels of 16 output
//! channels when the engine is built, the activations are read in place
//! (channels-last rows are the product's rows), and each output tile is
//! written once, with its bias, the residual and the clamp applied in
//! registers.
//!
//! The AVX2 + FMA tile is 6 rows by 16 columns (12 by 8 where a layer's
//! last panel has 8 real columns): twelve accumulators, the weight vectors
//! and one broadcast, within the sixteen vector registers. On CPUs with
//! AVX-512 (F, BW and VNNI: the tier [`Tiles::Avx512`] names, which the
//! int8 tiles of [`super::quant`] need too) the tile is 12 rows by one
//! 16-lane vector: twice the columns per instruction, which is twice the
//! multiply-adds per cycle on a core with full-width AVX-512 units (AMD
//! Zen 5, Intel server cores), and the same sums in the same order as the
//! AVX2 tile, so both give bit-identical outputs.
//! Columns go in groups of panels whose weights fit in about 128 KiB (the
//! L2 cache), rows inside a group, so a wide layer (the 1,280-channel head)
//! reads its weights from cache once per six rows rather than from memory.
//! The portable build computes the same sums in the same order without
//! FMA.

/// Output channels per packed panel (two AVX2 vectors).
pub(super) const NR: usize = 16;

/// Rows per tile (the vector tiles split it in two where they hold two
/// vectors per row).
pub(super) const MR: usize = 12;

/// Weight values per group of panels (128 KiB of f32).
const GROUP_VALUES: usize = 32 * 1024;

/// A `k x n` weight matrix and its `n` biases, packed for [`Packed::apply`]:
/// panels of [`NR`] columns, each `k x NR` row-major, the last zero-padded
/// (so is the bias).
#[derive(Debug, Clone)]
pub struct Packed {
    k: usize,
    n: usize,
    panels: Vec<f32>,
    bias: Vec<f32>,
}

impl Packed {
    /// Packs `w` (`k x n`, row-major) and `bias` (`n`).
    pub fn new(k: usize, n: usize, w: &[f32], bias: &[f32]) -> Self {
        assert!(w.len() == k * n && bias.len() == n, "packed: shapes");
        let np = n.div_ceil(NR);
        let mut panels = vec![0.0; np * k * NR];
        for p in 0..np {
            let (j0, width) = (p * NR, (n - p * NR).min(NR));
            for kk in 0..k {
                panels[(p * k + kk) * NR..][..width].copy_from_slice(&w[kk * n + j0..][..width]);
            }
        }
        let mut padded = vec![0.0; np * NR];
        padded[..n].copy_from_slice(bias);
        Self {
            k,
            n,
            panels,
            bias: padded,
        }
    }

    /// Input channels.
    pub fn k(&self) -> usize {
        self.k
    }

    /// Output channels.
    pub fn n(&self) -> usize {
        self.n
    }

    /// The weights (`k x n`, row-major) and biases it was packed from.
    pub fn unpack(&self) -> (Vec<f32>, Vec<f32>) {
        let (k, n) = (self.k, self.n);
        let mut w = vec![0.0; k * n];
        for j in 0..n {
            let (p, c) = (j / NR, j % NR);
            for kk in 0..k {
                w[kk * n + j] = self.panels[(p * k + kk) * NR + c];
            }
        }
        (w, self.bias[..n].to_vec())
    }

    /// `c[m x n] = a[m x k] w + bias`, or with `accumulate` `c += a w +
    /// bias`; then ReLU6 when `relu6`. `a` and `c` are row-major and
    /// contiguous.
    pub fn apply(&self, m: usize, a: &[f32], c: &mut [f32], relu6: bool, accumulate: bool) {
        self.apply_on(Tiles::best(), m, a, c, relu6, accumulate);
    }

    /// [`Packed::apply`] on the tiles of `tiles` (or the best this CPU
    /// runs, where it runs no such tiles).
    fn apply_on(
        &self,
        tiles: Tiles,
        m: usize,
        a: &[f32],
        c: &mut [f32],
        relu6: bool,
        accumulate: bool,
    ) {
        let (k, n) = (self.k, self.n);
        assert!(
            a.len() >= m * k && c.len() >= m * n,
            "packed: a matrix is shorter than its shape"
        );
        if m == 0 || n == 0 {
            return;
        }
        let group = (GROUP_VALUES / (k * NR).max(1)).max(1);
        run_tiles(tiles, m, n, group, c, |i, rows, p| {
            let j0 = p * NR;
            Tile {
                k,
                a: &a[i * k..(i + rows) * k],
                panel: &self.panels[p * k * NR..(p + 1) * k * NR],
                bias: self.bias[j0..j0 + NR].try_into().expect("a whole panel"),
                width: (n - j0).min(NR),
                relu6,
                accumulate,
            }
        });
    }
}

/// An output tile of a product with its three bodies: what [`run_tiles`]
/// dispatches, for the f32 tiles here and the int8 ones of
/// [`super::quant`].
pub(super) trait TileBody {
    /// Writes the tile's `rows` rows into `c` (`ldc` values a row) with
    /// AVX-512 (F, BW and VNNI).
    ///
    /// # Safety
    /// The CPU must support what [`Tiles::Avx512`] names.
    #[cfg(target_arch = "x86_64")]
    unsafe fn avx512(&self, rows: usize, c: &mut [f32], ldc: usize);

    /// Writes the tile's `rows` rows into `c` (`ldc` values a row) with
    /// AVX2 and FMA.
    ///
    /// # Safety
    /// The CPU must support AVX2 and FMA.
    #[cfg(target_arch = "x86_64")]
    unsafe fn avx2(&self, rows: usize, c: &mut [f32], ldc: usize);

    /// The same sums without vector instructions.
    fn portable(&self, rows: usize, c: &mut [f32], ldc: usize);
}

impl TileBody for Tile<'_> {
    #[cfg(target_arch = "x86_64")]
    unsafe fn avx512(&self, rows: usize, c: &mut [f32], ldc: usize) {
        // SAFETY: the caller guarantees AVX-512F, which is all
        // `target_feature` requires; the body is safe code.
        unsafe { tile_avx512_rows(rows, self, c, ldc) }
    }

    #[cfg(target_arch = "x86_64")]
    unsafe fn avx2(&self, rows: usize, c: &mut [f32], ldc: usize) {
        // SAFETY: the caller guarantees AVX2 and FMA, which is all
        // `target_feature` requires; the body is safe code.
        unsafe { tile_avx2_rows(rows, self, c, ldc) }
    }

    fn portable(&self, rows: usize, c: &mut [f32], ldc: usize) {
        tile_portable(rows, self, c, ldc);
    }
}

/// Which bodies a product's tiles run on, from the narrowest instruction
/// set to the widest: every kind gives the same sums (the vector kinds
/// bit-identical ones), so the choice changes only the time.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord)]
pub(super) enum Tiles {
    /// No vector instructions (any CPU).
    Portable,
    /// AVX2 and FMA.
    Avx2,
    /// AVX-512 F and BW with VNNI (and AVX2 and FMA): Intel Ice Lake and
    /// later server cores, AMD Zen 4 and later. The f32 tiles need only F;
    /// one tier for both keeps the f32 and int8 products on the same kind.
    Avx512,
}

impl Tiles {
    /// The widest kind this CPU runs (detected once).
    pub(super) fn best() -> Self {
        #[cfg(target_arch = "x86_64")]
        {
            if super::kernels::has_avx2_fma() {
                if super::kernels::has_avx512_vnni() {
                    return Self::Avx512;
                }
                return Self::Avx2;
            }
        }
        Self::Portable
    }

    /// `self`, or the widest kind this CPU runs where it does not run
    /// `self`: what keeps a request for wider tiles sound.
    pub(super) fn supported(self) -> Self {
        self.min(Self::best())
    }

    /// Every kind this CPU runs, widest first (what the tests compare).
    #[cfg(test)]
    pub(super) fn available() -> Vec<Self> {
        [Self::Avx512, Self::Avx2, Self::Portable]
            .into_iter()
            .filter(|&t| t <= Self::best())
            .collect()
    }
}

/// Runs an `m x n` product's output tiles in the order the f32 and the
/// int8 kernels both use: columns in groups of `group` panels (whose
/// weights stay in cache), rows in tiles of up to [`MR`] inside a group.
/// `make(i, rows, p)` gives the tile of first row `i`, `rows` rows and
/// panel `p`; it runs on the bodies of `tiles`, or of the widest kind this
/// CPU runs where it does not run those ([`Tiles::supported`]).
pub(super) fn run_tiles<T: TileBody>(
    tiles: Tiles,
    m: usize,
    n: usize,
    group: usize,
    c: &mut [f32],
    make: impl Fn(usize, usize, usize) -> T,
) {
    // A request for tiles this CPU lacks runs narrower ones, so this stays
    // sound whatever the caller passes.
    let tiles = tiles.supported();
    let np = n.div_ceil(NR);
    for g0 in (0..np).step_by(group.max(1)) {
        let mut i = 0;
        while i < m {
            let rows = (m - i).min(MR);
            for p in g0..(g0 + group).min(np) {
                let tile = make(i, rows, p);
                let j0 = p * NR;
                let c = &mut c[i * n + j0..(i + rows - 1) * n + n];
                #[cfg(target_arch = "x86_64")]
                match tiles {
                    Tiles::Avx512 => {
                        // SAFETY: `supported` keeps this kind only where
                        // the CPU has AVX-512 F, BW and VNNI, which is
                        // what `avx512` requires.
                        unsafe { tile.avx512(rows, c, n) };
                        continue;
                    }
                    Tiles::Avx2 => {
                        // SAFETY: `supported` keeps this kind only where
                        // the CPU has AVX2 and FMA, which is what `avx2`
                        // requires.
                        unsafe { tile.avx2(rows, c, n) };
                        continue;
                    }
                    Tiles::Portable => {}
                }
                tile.portable(rows, c, n);
            }
            i += rows;
        }
    }
}

/// One output tile's inputs: up to [`MR`] rows of `a` (`k` apart), one
/// panel of weights and its biases, and how many of its columns are real.
#[derive(Clone, Copy)]
struct Tile<'a> {
    k: usize,
    a: &'a [f32],
    panel: &'a [f32],
    bias: &'a [f32; NR],
    width: usize,
    relu6: bool,
    accumulate: bool,
}

/// The portable tile: row by row, the same sums in the same order as the
/// vector tile (without fused multiply-adds).
fn tile_portable(rows: usize, t: &Tile, c: &mut [f32], ldc: usize) {
    for r in 0..rows {
        let mut acc = *t.bias;
        let out = &mut c[r * ldc..][..t.width];
        if t.accumulate {
            for (s, &v) in acc.iter_mut().zip(out.iter()) {
                *s += v;
            }
        }
        let a = &t.a[r * t.k..][..t.k];
        for (&x, w) in a.iter().zip(t.panel.chunks_exact(NR)) {
            for (s, &w) in acc.iter_mut().zip(w) {
                *s += x * w;
            }
        }
        for (o, s) in out.iter_mut().zip(acc) {
            *o = if t.relu6 { s.clamp(0.0, 6.0) } else { s };
        }
    }
}

/// Dispatches a tile of `rows` (1 to [`MR`]) rows to its unrolled bodies:
/// two vectors per row in blocks of six rows (twelve accumulators), or,
/// where the panel's real columns fit in eight (the last panel of a layer
/// of 8, 24 or 56 channels), one vector per row in one block of up to
/// twelve.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
fn tile_avx2_rows(rows: usize, t: &Tile, c: &mut [f32], ldc: usize) {
    if t.width > 8 {
        for r0 in (0..rows).step_by(6) {
            let part = Tile {
                a: &t.a[r0 * t.k..],
                ..*t
            };
            let c = &mut c[r0 * ldc..];
            match rows - r0 {
                1 => tile_avx2::<1, 2>(&part, c, ldc),
                2 => tile_avx2::<2, 2>(&part, c, ldc),
                3 => tile_avx2::<3, 2>(&part, c, ldc),
                4 => tile_avx2::<4, 2>(&part, c, ldc),
                5 => tile_avx2::<5, 2>(&part, c, ldc),
                _ => tile_avx2::<6, 2>(&part, c, ldc),
            }
        }
        return;
    }
    match rows {
        1 => tile_avx2::<1, 1>(t, c, ldc),
        2 => tile_avx2::<2, 1>(t, c, ldc),
        3 => tile_avx2::<3, 1>(t, c, ldc),
        4 => tile_avx2::<4, 1>(t, c, ldc),
        5 => tile_avx2::<5, 1>(t, c, ldc),
        6 => tile_avx2::<6, 1>(t, c, ldc),
        7 => tile_avx2::<7, 1>(t, c, ldc),
        8 => tile_avx2::<8, 1>(t, c, ldc),
        9 => tile_avx2::<9, 1>(t, c, ldc),
        10 => tile_avx2::<10, 1>(t, c, ldc),
        11 => tile_avx2::<11, 1>(t, c, ldc),
        _ => tile_avx2::<12, 1>(t, c, ldc),
    }
}

/// `R` rows by `8 V` columns in registers: each step over `k` loads the
/// panel row's `V` weight vectors once and broadcasts one value of each
/// row.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
fn tile_avx2<const R: usize, const V: usize>(t: &Tile, c: &mut [f32], ldc: usize) {
    use super::kernels::{load8, store8};
    use std::arch::x86_64::*;
    let k = t.k;
    assert!(
        t.a.len() >= R * k && t.panel.len() >= k * NR,
        "packed: tile shapes"
    );
    assert!(V * 8 <= NR && t.width <= V * 8, "packed: tile width");
    let mut bias = [_mm256_setzero_ps(); V];
    for (v, b) in bias.iter_mut().zip(t.bias.chunks_exact(8)) {
        *v = load8(b.try_into().expect("eight values"));
    }
    let mut acc = [bias; R];
    if t.accumulate {
        for (r, a) in acc.iter_mut().enumerate() {
            // The tile's part of this row, padded to whole vectors where
            // the panel is the last and narrower than 16.
            let mut row = [0.0f32; NR];
            row[..t.width].copy_from_slice(&c[r * ldc..][..t.width]);
            for (v, x) in a.iter_mut().zip(row.chunks_exact(8)) {
                *v = _mm256_add_ps(*v, load8(x.try_into().expect("eight values")));
            }
        }
    }
    let (a, w) = (t.a.as_ptr(), t.panel.as_ptr());
    for kk in 0..k {
        // SAFETY: kk < k, so panel row kk (16 values from kk * 16, of
        // which the first 8 V are read) ends at most at k * 16 <=
        // panel.len(), and row r's value (r * k + kk, r < R) lies below
        // R * k <= a.len(): both asserted above. The loads are unaligned
        // and only read.
        unsafe {
            let mut wv = [_mm256_setzero_ps(); V];
            for (h, v) in wv.iter_mut().enumerate() {
                *v = _mm256_loadu_ps(w.add(kk * NR + 8 * h));
            }
            for (r, acc) in acc.iter_mut().enumerate() {
                let x = _mm256_set1_ps(*a.add(r * k + kk));
                for (s, wv) in acc.iter_mut().zip(wv) {
                    *s = _mm256_fmadd_ps(x, wv, *s);
                }
            }
        }
    }
    let (zero, six) = (_mm256_setzero_ps(), _mm256_set1_ps(6.0));
    for (r, mut v) in acc.into_iter().enumerate() {
        if t.relu6 {
            for x in &mut v {
                *x = _mm256_min_ps(_mm256_max_ps(*x, zero), six);
            }
        }
        let out = &mut c[r * ldc..][..t.width];
        if t.width == 8 * V {
            for (o, x) in out.chunks_exact_mut(8).zip(v) {
                store8(o.try_into().expect("eight values"), x);
            }
        } else {
            let mut buf = [[0.0f32; 8]; V];
            for (b, x) in buf.iter_mut().zip(v) {
                store8(b, x);
            }
            out.copy_from_slice(&buf.as_flattened()[..t.width]);
        }
    }
}

/// Dispatches a tile of `rows` (1 to [`MR`]) rows to its unrolled body:
/// one 16-lane vector per row, all rows in one block (twelve
/// accumulators of the 32 vector registers).
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
fn tile_avx512_rows(rows: usize, t: &Tile, c: &mut [f32], ldc: usize) {
    match rows {
        1 => tile_avx512::<1>(t, c, ldc),
        2 => tile_avx512::<2>(t, c, ldc),
        3 => tile_avx512::<3>(t, c, ldc),
        4 => tile_avx512::<4>(t, c, ldc),
        5 => tile_avx512::<5>(t, c, ldc),
        6 => tile_avx512::<6>(t, c, ldc),
        7 => tile_avx512::<7>(t, c, ldc),
        8 => tile_avx512::<8>(t, c, ldc),
        9 => tile_avx512::<9>(t, c, ldc),
        10 => tile_avx512::<10>(t, c, ldc),
        11 => tile_avx512::<11>(t, c, ldc),
        _ => tile_avx512::<12>(t, c, ldc),
    }
}

/// `R` rows by the panel's 16 columns in registers: each step over `k`
/// loads the panel row once and broadcasts one value of each row. The
/// bias, then the residual, then the products in `k` order: the AVX2
/// tile's sums, lane for lane.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
fn tile_avx512<const R: usize>(t: &Tile, c: &mut [f32], ldc: usize) {
    use super::kernels::{load16, store16};
    use std::arch::x86_64::*;
    let k = t.k;
    assert!(
        t.a.len() >= R * k && t.panel.len() >= k * NR,
        "packed: tile shapes"
    );
    assert!(t.width <= NR, "packed: tile width");
    let mut acc = [load16(t.bias); R];
    if t.accumulate {
        for (r, a) in acc.iter_mut().enumerate() {
            let held = &c[r * ldc..][..t.width];
            let held = match <&[f32; NR]>::try_from(held) {
                Ok(whole) => load16(whole),
                // The last panel, narrower than 16: a padded copy.
                Err(_) => {
                    let mut row = [0.0f32; NR];
                    row[..t.width].copy_from_slice(held);
                    load16(&row)
                }
            };
            *a = _mm512_add_ps(*a, held);
        }
    }
    let (a, w) = (t.a.as_ptr(), t.panel.as_ptr());
    for kk in 0..k {
        // SAFETY: kk < k, so panel row kk (16 values from kk * 16) ends at
        // most at k * 16 <= panel.len(), and row r's value (r * k + kk,
        // r < R) lies below R * k <= a.len(): both asserted above. The
        // loads are unaligned and only read.
        unsafe {
            let wv = _mm512_loadu_ps(w.add(kk * NR));
            for (r, acc) in acc.iter_mut().enumerate() {
                *acc = _mm512_fmadd_ps(_mm512_set1_ps(*a.add(r * k + kk)), wv, *acc);
            }
        }
    }
    let (zero, six) = (_mm512_setzero_ps(), _mm512_set1_ps(6.0));
    for (r, mut v) in acc.into_iter().enumerate() {
        if t.relu6 {
            v = _mm512_min_ps(_mm512_max_ps(v, zero), six);
        }
        let out = &mut c[r * ldc..][..t.width];
        match out.try_into() {
            Ok(whole) => store16(whole, v),
            Err(_) => {
                let mut buf = [0.0f32; NR];
                store16(&mut buf, v);
                out.copy_from_slice(&buf[..t.width]);
            }
        }
    }
}

#[cfg(test)]
pub(super) mod tests {
    use super::*;

    /// Products (m, k, n) with rows that are not a whole tile, columns
    /// that are not a whole panel (8, 5, 1), a wide layer that makes
    /// several panel groups (k 320 x 1280 is 80 panels), k of 0 and 1.
    pub(in crate::engine) const AWKWARD_SHAPES: &[(usize, usize, usize)] = &[
        (1, 27, 16),
        (7, 16, 8),
        (13, 24, 40),
        (6, 9, 5),
        (11, 320, 1280),
        (4, 1, 24),
        (3, 0, 16),
        (20, 96, 17),
    ];

    /// The naive product, bias, residual and clamp.
    fn naive(
        m: usize,
        (k, n): (usize, usize),
        a: &[f32],
        w: &[f32],
        bias: &[f32],
        c0: &[f32],
        (relu6, accumulate): (bool, bool),
    ) -> Vec<f32> {
        (0..m * n)
            .map(|at| {
                let (i, j) = (at / n, at % n);
                let mut s = bias[j] + if accumulate { c0[at] } else { 0.0 };
                s += (0..k).map(|p| a[i * k + p] * w[p * n + j]).sum::<f32>();
                if relu6 { s.clamp(0.0, 6.0) } else { s }
            })
            .collect()
    }

    #[test]
    fn packed_products_equal_the_naive_sum_for_every_shape_and_epilogue() {
        // Rows that are not a whole tile, columns that are not a whole
        // panel (8, 5, 1), a wide layer that makes several panel groups
        // (k 320 x 1280 is 80 panels, 6 to a group), k of 0 and 1.
        for &(m, k, n) in AWKWARD_SHAPES {
            let a: Vec<f32> = (0..m * k).map(|i| (i as f32 * 0.37).sin() * 2.0).collect();
            let w: Vec<f32> = (0..k * n).map(|i| (i as f32 * 0.11).cos() * 0.5).collect();
            let bias: Vec<f32> = (0..n).map(|j| j as f32 * 0.1 - 0.7).collect();
            let c0: Vec<f32> = (0..m * n).map(|i| (i as f32 * 0.05).sin()).collect();
            let packed = Packed::new(k, n, &w, &bias);
            for relu6 in [false, true] {
                for accumulate in [false, true] {
                    let want = naive(m, (k, n), &a, &w, &bias, &c0, (relu6, accumulate));
                    // Every kind of tile this CPU runs.
                    for tiles in Tiles::available() {
                        let mut got = c0.clone();
                        packed.apply_on(tiles, m, &a, &mut got, relu6, accumulate);
                        let worst = got
                            .iter()
                            .zip(&want)
                            .map(|(g, w)| (g - w).abs() / w.abs().max(1.0))
                            .fold(0.0f32, f32::max);
                        assert!(
                            worst < 1e-5,
                            "{m}x{k}x{n} relu6 {relu6} acc {accumulate} {tiles:?}: {worst}"
                        );
                    }
                }
            }
        }
    }

    #[test]
    fn every_vector_tile_gives_the_avx2_tiles_bits() {
        // The same sums in the same order, so the same bits, on every
        // awkward shape and epilogue.
        let tiles = Tiles::available();
        if !tiles.contains(&Tiles::Avx2) {
            return;
        }
        for &(m, k, n) in AWKWARD_SHAPES {
            let a: Vec<f32> = (0..m * k).map(|i| (i as f32 * 0.29).cos() * 3.0).collect();
            let w: Vec<f32> = (0..k * n).map(|i| (i as f32 * 0.13).sin() * 0.7).collect();
            let bias: Vec<f32> = (0..n).map(|j| 0.4 - j as f32 * 0.05).collect();
            let c0: Vec<f32> = (0..m * n).map(|i| (i as f32 * 0.07).cos()).collect();
            let packed = Packed::new(k, n, &w, &bias);
            for relu6 in [false, true] {
                for accumulate in [false, true] {
                    let run = |t| {
                        let mut got = c0.clone();
                        packed.apply_on(t, m, &a, &mut got, relu6, accumulate);
                        got.iter().map(|v| v.to_bits()).collect::<Vec<_>>()
                    };
                    let want = run(Tiles::Avx2);
                    for &t in tiles.iter().filter(|&&t| t > Tiles::Avx2) {
                        assert_eq!(run(t), want, "{m}x{k}x{n} {relu6} {accumulate} {t:?}");
                    }
                }
            }
        }
    }

    #[test]
    fn a_request_for_tiles_the_cpu_lacks_runs_the_widest_it_has() {
        assert_eq!(Tiles::Avx512.supported(), Tiles::best());
        assert_eq!(Tiles::Portable.supported(), Tiles::Portable);
        assert!(Tiles::available().contains(&Tiles::Portable));
    }

    #[test]
    fn a_short_output_is_refused() {
        let packed = Packed::new(2, 3, &[1.0; 6], &[0.0; 3]);
        let caught = std::panic::catch_unwind(|| {
            let mut c = vec![0.0; 5];
            packed.apply(2, &[1.0; 4], &mut c, false, false);
        });
        assert!(caught.is_err());
    }
}
