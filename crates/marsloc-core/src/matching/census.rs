//! Census-transform matching: the family of method that localizes
//! Perseverance onboard today, here on gradient images as a stronger
//! classical baseline than NCC.
//!
//! The census transform replaces each cell by 24 bits, one per neighbour of
//! its 5 x 5 window: set where the neighbour exceeds the centre. It keeps only
//! the order of values, so it is blind to gain and offset differences between
//! the rover's map and the orbital map. Two census images are compared by the
//! Hamming distance of their codes; a placement's score is the mean fraction
//! of agreeing bits over the cells valid in both (a window holding no data
//! gives no code).
//!
//! The Hamming sums take one of two ways, whichever a cost model expects to
//! be cheaper: for a well-observed map, 24 bit-plane correlations by FFT
//! (the NCC plan's `rustfft` transforms, two planes per complex map), or,
//! where the image window has no holes, 12 to 24 correlations that pair
//! each bit with its opposite neighbour's ([`Term::Order`]), rounded back
//! to exact integers ([`fft_sums`]); for a sparse one, SIMD
//! kernels chosen at run time, written here by hand because no crate
//! correlates bit codes over a window and a per-cell popcount library call
//! would cost more than the sums themselves. Both ways and every kernel give the same integers as
//! the cell-by-cell definition (tested).

use super::correlate::MapShape;
use super::ncc::{CcorrPlan, Grid};
use super::{Matcher, ScoreMap, score_point_regions, search_region};
use crate::error::{Error, Result};
use crate::gradient::sobel_magnitude;
use crate::raster::Raster;
use crate::simd::multiversion;
use rayon::prelude::*;
use rustfft::num_complex::Complex;

/// Code of a cell whose window holds no data.
pub const INVALID: u32 = u32::MAX;

/// The 24 bits a valid code uses.
const CODE_MASK: u32 = 0x00ff_ffff;

/// The 5 x 5 census transform of a grid (NaN = no data); border cells and
/// cells with NaN in their window get [`INVALID`].
///
/// Row by row, [`LANES`] cells at a time: each cell's 24 comparisons and
/// its window's NaN test accumulate in registers ([`census_lanes`]), in
/// AVX2 where the CPU has it, so that a code is written once rather than
/// read and written back for each of its 24 bits.
pub fn census_transform(g: &Grid) -> Vec<u32> {
    let (w, h) = (g.width, g.height);
    let mut out = vec![INVALID; w * h];
    if w < 5 || h < 5 {
        return out;
    }
    out.par_chunks_mut(w).enumerate().for_each(|(r, row)| {
        if r >= 2 && r + 2 < h {
            census_row(g.data, w, r, &mut row[2..w - 2]);
        }
    });
    out
}

/// Cells a step of [`census_row`] codes together: one AVX2 vector of f32.
const LANES: usize = 8;

multiversion! {
/// The codes of row `r`'s inner cells (columns `2 .. w - 2`) of a
/// `w`-wide grid into `codes`: [`LANES`] cells a step, the last step
/// moved back to end at the row's end (it recomputes a few codes, the same
/// way), and cell by cell for a row narrower than a step.
fn census_row(data: &[f32], w: usize, r: usize, codes: &mut [u32]) {
    let inner = codes.len();
    if inner < LANES {
        for (x, code) in codes.iter_mut().enumerate() {
            *code = census_lanes::<1>(data, w, r, x)[0];
        }
        return;
    }
    let mut x = 0;
    loop {
        let x0 = x.min(inner - LANES);
        codes[x0..x0 + LANES].copy_from_slice(&census_lanes::<LANES>(data, w, r, x0));
        if x0 + LANES == inner {
            break;
        }
        x += LANES;
    }
}
}

/// The codes of the `L` cells of row `r` from column `x + 2` on: bit
/// `23 - i` set where neighbour `i` (raster order over the 5 x 5 window,
/// the centre skipped) exceeds the centre, and [`INVALID`] where the
/// window holds a NaN (a NaN compares false, so its bits would be clear).
#[inline(always)]
fn census_lanes<const L: usize>(data: &[f32], w: usize, r: usize, x: usize) -> [u32; L] {
    let at = |dr: usize, dc: usize| -> [f32; L] {
        let start = (r + dr - 2) * w + x + dc;
        let mut v = [0.0f32; L];
        v.copy_from_slice(&data[start..start + L]);
        v
    };
    let centre = at(2, 2);
    let (mut code, mut nan) = ([0u32; L], [0u32; L]);
    for dr in 0..5 {
        for dc in 0..5 {
            let v = at(dr, dc);
            for (n, &v) in nan.iter_mut().zip(&v) {
                *n |= u32::from(v.is_nan());
            }
            if (dr, dc) == (2, 2) {
                continue;
            }
            for ((c, &v), &m) in code.iter_mut().zip(&v).zip(&centre) {
                *c = (*c << 1) | u32::from(v > m);
            }
        }
    }
    for (c, &n) in code.iter_mut().zip(&nan) {
        // `0 - n` is all ones for a window with a NaN: INVALID.
        *c |= 0u32.wrapping_sub(n);
    }
    code
}

/// Census similarity of `templ` over every placement inside `image`, both
/// already census-transformed: a `(iw - tw + 1) x (ih - th + 1)` map in
/// [0, 1], the fraction of agreeing bits over the cells valid in both,
/// shrunk toward 1/2 where part of the template falls on no data.
pub fn census_scores(
    image: &[u32],
    iw: usize,
    ih: usize,
    templ: &[u32],
    tw: usize,
    th: usize,
) -> Result<Vec<f32>> {
    if image.len() != iw * ih || templ.len() != tw * th || tw == 0 || th == 0 || tw > iw || th > ih
    {
        return Err(Error::invalid(format!(
            "template {tw} x {th} does not fit in image {iw} x {ih}"
        )));
    }
    let (ow, oh) = (iw - tw + 1, ih - th + 1);
    // Only the template's valid cells matter: list them once, by row.
    let cells: Vec<(usize, usize, u32)> = (0..tw * th)
        .filter(|&k| templ[k] != INVALID)
        .map(|k| (k / tw, k % tw, templ[k]))
        .collect();
    let clean = CleanRows::new(image, iw, ih, &cells, ow);
    let fft_size = CcorrPlan::fft_size_for(iw, ih);
    let cheaper = |transforms| SumsBy::cheaper(cells.len(), ow, oh, fft_size, transforms);
    // The correlations to sum by FFT, where even the fewest could be
    // cheaper than summing directly.
    let input = (cheaper(FftInput::FEWEST_TRANSFORMS) == SumsBy::Fft)
        .then(|| FftInput::new(image, (iw, ih), templ, (tw, th), &clean))
        .filter(|input| cheaper(input.transforms()) == SumsBy::Fft);
    let sums =
        input.and_then(|input| fft_sums(&CcorrPlan::shared(iw, ih), &input, tw, th, cells.len()));
    let (agree, n) = sums.unwrap_or_else(|| direct_sums(&cells, image, iw, ow, oh, &clean));
    let total = cells.len() as f32;
    // Shrunk toward chance (1/2) by the fraction of the template's valid
    // cells that overlap valid image cells: a placement reaching past the
    // orbital map's edge is judged on fewer cells, so without this its
    // agreement is noisier and it wins by chance. With full overlap the
    // score is the plain agreement. Branch-free, so that it vectorises;
    // the counts are below 2^24, so every conversion is exact.
    Ok(agree
        .iter()
        .zip(&n)
        .map(|(&a, &k)| {
            let (a, k) = (a as i32 as f32, k as i32 as f32);
            let agreement = a / (24.0 * k.max(1.0));
            let score = 0.5 + (agreement - 0.5) * (k / total);
            if k == 0.0 { 0.5 } else { score }
        })
        .collect())
}

/// The census sums of every placement summed code by code (row-major, as
/// [`fft_sums`] gives them): the agreeing bits over the template cells
/// whose image code is valid, and how many such cells there are.
fn direct_sums(
    cells: &[(usize, usize, u32)],
    image: &[u32],
    iw: usize,
    ow: usize,
    oh: usize,
    clean: &CleanRows,
) -> (Vec<u32>, Vec<u32>) {
    let mut agree = vec![0u32; ow * oh];
    let mut n = vec![0u32; ow * oh];
    agree
        .par_chunks_mut(ow)
        .zip(n.par_chunks_mut(ow))
        .enumerate()
        .for_each(|(y, (agree, n))| {
            if clean.row(y) {
                // One output row at a time, one template cell at a time:
                // the image cells a template cell meets across the row are
                // one contiguous slice, so the inner loop is branch-free and
                // vectorises. Every image code this row meets is valid: only
                // the disagreeing bits need counting, and every placement
                // overlaps all of the template's valid cells.
                row_disagreements(cells, image, iw, y, agree);
                let bits = 24 * cells.len() as u32;
                agree.iter_mut().for_each(|a| *a = bits - *a);
                n.fill(cells.len() as u32);
            } else {
                row_sums(cells, image, iw, y, agree, n);
            }
        });
    (agree, n)
}

/// How [`census_scores`] sums the agreeing bits; both ways give the same
/// integers, so the choice changes only the time.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum SumsBy {
    /// Code by code, over every placement: time grows with the template's
    /// valid cells.
    Direct,
    /// One correlation per code bit, by FFT ([`fft_sums`]): time grows with
    /// the image's size only.
    Fft,
}

impl SumsBy {
    /// Nanoseconds per template cell and placement of the direct sums (the
    /// AVX2 kernel over rows of valid codes), and per value of the FFT plan
    /// and transform of one real plane (about 50 transforms for the 24 bit
    /// planes of each side and the inverse, and the overlap counts' three
    /// where the image has invalid codes: [`FftInput::transforms`]). Both
    /// measured with `cargo bench -p marsloc-core --bench matching` on one
    /// thread of this project's
    /// 2-core AMD EPYC (AVX2) machines on 2026-12-18: 17.5 ms summing
    /// directly for 5,776 cells over 100 x 100 placements, 6.5 ms by FFT on
    /// a 192 x 192 plan. A CPU with AVX-512 sums directly about twice as
    /// fast; the choice then costs only time, never a score. Since the bit
    /// planes are correlated in complex pairs, the FFT takes 0.76 of that
    /// time (the bench's grid, 2.5-2.6 ms against 3.2-3.4 ms in four
    /// alternating runs of each on 2026-12-22), so its constant is 0.76 of
    /// the 3.5 measured then.
    const DIRECT_NS: f64 = 0.30;
    const FFT_NS: f64 = 2.7;

    /// The way expected to be cheaper for `cells` valid template cells over
    /// `ow x oh` placements, with a `(w, h)` FFT plan and `transforms` real
    /// planes to transform by FFT.
    fn cheaper(
        cells: usize,
        ow: usize,
        oh: usize,
        (w, h): (usize, usize),
        transforms: usize,
    ) -> Self {
        let direct = (cells * ow * oh) as f64 * Self::DIRECT_NS;
        let fft = (transforms * w * h) as f64 * Self::FFT_NS;
        if fft < direct {
            Self::Fft
        } else {
            Self::Direct
        }
    }
}

/// The census sums of every placement by FFT: per placement, the agreeing
/// bits over the template cells whose image code is valid, and how many such
/// cells there are, in row-major `(iw - tw + 1) x (ih - th + 1)` order.
///
/// Each of the 24 code bits becomes a plane of +1 (set), -1 (clear) and 0
/// (no code) on both sides; the correlation of the planes, summed over bits,
/// is `S = agree - disagree` over the cells valid in both, so
/// `agree = (24 k + S) / 2`, where `k`, the cells valid in both, is the
/// correlation of the validity masks (or the template's valid cells, where
/// every image code a placement meets is valid). `S` has the parity of
/// `24 k`, so it is rounded to the nearest even integer: exact while the
/// FFT's rounding error stays under 1 (it is about 0.01 for an 80 x 80
/// template). A sum that lands farther than 0.5 from an even integer (or a
/// count farther than 0.25 from an integer) means that bound may not hold,
/// and the function gives `None`, so that the caller sums directly.
///
/// Where every placement meets valid image codes only (the common case:
/// an orbital window without holes), the 24 planes are summed as 12 to 24
/// correlations instead ([`fft_terms`]), which is the same `S`.
fn fft_sums(
    plan: &CcorrPlan,
    input: &FftInput,
    tw: usize,
    th: usize,
    cells: usize,
) -> Option<(Vec<u32>, Vec<u32>)> {
    let (iw, ih) = plan.image_size();
    let (ow, oh) = (iw - tw + 1, ih - th + 1);
    let (image_codes, templ_codes, terms) = (&input.image, &input.templ, &input.terms);
    let clean_everywhere = input.clean_everywhere;
    let shape = |channels| MapShape {
        channels,
        height: th,
        width: tw,
    };
    // Groups of terms correlated side by side on the pool's threads, each
    // correlated two at a time as the real and imaginary parts of one
    // complex map (a group of odd length ends in a zero plane); the
    // rounding below makes the sums the same integers for any grouping.
    let per_group = terms
        .len()
        .div_ceil(2 * rayon::current_num_threads().clamp(1, 12))
        .max(1)
        * 2;
    let partial: Vec<Vec<f32>> = terms
        .chunks(per_group)
        .collect::<Vec<_>>()
        .into_par_iter()
        .map(|group| {
            plan.ccorr_channel_pairs_by_rows(
                shape(group.len().div_ceil(2) * 2),
                &pair_row(group, image_codes, true),
                &pair_row(group, templ_codes, false),
            )
        })
        .collect::<Result<_>>()
        .ok()?;
    // Row `r` of terms `2p` (real) and `2p + 1` (imaginary) of a group, on
    // one side.
    fn pair_row<'a>(
        group: &'a [Term],
        codes: &'a Bordered,
        image_side: bool,
    ) -> impl Fn(usize, usize, &mut [Complex<f32>]) + Sync + 'a {
        move |p, r, row| {
            let term = |i: usize| group.get(i).copied().unwrap_or(Term::Zero);
            match (term(2 * p), term(2 * p + 1)) {
                (Term::Order(a), Term::Order(b)) => {
                    fill_order_pair_row(codes, (a, b), image_side, r, row);
                }
                (re, im) => {
                    fill_pair_row(codes, (re.rule(image_side), im.rule(image_side)), r, row);
                }
            }
        }
    }
    fn mask_row(codes: &Bordered, width: usize) -> impl Fn(usize, usize, &mut [f32]) + Sync + '_ {
        move |_, r, row| {
            for (d, &code) in row.iter_mut().zip(&codes.row(r, (0, 0))[..width]) {
                *d = f32::from(u8::from(code != INVALID));
            }
        }
    }
    let overlap = if clean_everywhere {
        vec![cells as f32; ow * oh]
    } else {
        let (image, templ) = (&input.image, &input.templ);
        plan.ccorr_channels_by_rows(shape(1), &mask_row(image, iw), &mask_row(templ, tw))
            .ok()?
    };
    let mut parts = partial.into_iter();
    let mut total = parts.next()?;
    for part in parts {
        for (s, &v) in total.iter_mut().zip(&part) {
            *s += v;
        }
    }
    // Branch-free over the placements, so that it vectorises: any sum or
    // count off its integer (NaN included) makes the whole map unsure.
    let mut agree = vec![0u32; ow * oh];
    let mut n = vec![0u32; ow * oh];
    let limit = cells as f32;
    let mut sure = true;
    for (((a, k), &s), &o) in agree.iter_mut().zip(n.iter_mut()).zip(&total).zip(&overlap) {
        let even = 2.0 * round_small(s / 2.0);
        let count = round_small(o);
        // Exact: integers below 2^24.
        let sum = 24.0 * count + even;
        // Every comparison fails on NaN.
        sure &= ((s - even).abs() <= 0.5)
            & ((o - count).abs() <= 0.25)
            & (count >= 0.0)
            & (count <= limit)
            & (sum >= 0.0)
            & (sum <= 48.0 * count);
        (*a, *k) = ((sum / 2.0) as u32, count as u32);
    }
    sure.then_some((agree, n))
}

/// `x` rounded to an integer, for `|x| < 2^22` (adding and removing
/// `1.5 x 2^23` leaves no fraction bits): two additions, where
/// `f32::round` is a library call on baseline x86-64. A value halfway
/// between integers may go either way, which the callers' checks refuse
/// either way; a larger `x` comes back unchanged or off by its own
/// rounding, which they refuse too.
#[inline(always)]
fn round_small(x: f32) -> f32 {
    const MAGIC: f32 = 12_582_912.0;
    let rounded = (x + MAGIC) - MAGIC;
    if x.abs() < 4_194_304.0 { rounded } else { x }
}

/// The 24 neighbour offsets (row, column) in code order: bit `23 - i` of a
/// code compares the centre with offset `i` ([`census_transform`]'s
/// raster order), and offsets `i` and `23 - i` are opposite.
fn neighbour(i: usize) -> (isize, isize) {
    let j = if i < 12 { i } else { i + 1 };
    (j as isize / 5 - 2, j as isize % 5 - 2)
}

/// The two bits that compare a cell with its neighbour at offset `k`
/// (`neighbour(k)`, `k < 12`) from either side: bit `23 - k` of the
/// cell's code and bit `k` of the neighbour's (its offset `23 - k` points
/// back).
fn opposite_bits(k: usize) -> (u32, u32) {
    (23 - k as u32, k as u32)
}

/// Codes with a border of [`INVALID`] two cells wide, so that a cell's
/// neighbour at any census offset is a lookup without bounds checks.
struct Bordered {
    codes: Vec<u32>,
    width: usize,
}

impl Bordered {
    fn new(codes: &[u32], w: usize, h: usize) -> Self {
        let width = w + 4;
        let mut out = vec![INVALID; width * (h + 4)];
        for r in 0..h {
            out[(r + 2) * width + 2..][..w].copy_from_slice(&codes[r * w..][..w]);
        }
        Self { codes: out, width }
    }

    /// The code of cell (`r`, `x`) moved by `(dr, dc)`, `r` and `x` inside
    /// the grid and the offset within two cells.
    fn at(&self, r: usize, x: usize, (dr, dc): (isize, isize)) -> u32 {
        self.codes[(r as isize + 2 + dr) as usize * self.width + (x as isize + 2 + dc) as usize]
    }

    /// Row `r`'s codes moved by `(dr, dc)`: the grid's width of codes.
    fn row(&self, r: usize, (dr, dc): (isize, isize)) -> &[u32] {
        let start = (r as isize + 2 + dr) as usize * self.width + (2 + dc) as usize;
        &self.codes[start..start + self.width - 4]
    }

    /// The grid's height.
    fn height(&self) -> usize {
        self.codes.len() / self.width - 4
    }
}

/// One correlation of [`fft_sums`]: a real plane on each side, whose
/// correlations summed over a list of terms give `S = agree - disagree`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Term {
    /// Code bit `b` on both sides: +1 set, -1 clear, 0 no code. The 24
    /// bits are one list.
    Bit(u32),
    /// Opposite offsets `o` (`neighbour(k)`, `k < 12`) and `-o` together,
    /// for a placement that meets valid image codes only. With `e` the
    /// +1 / -1 of a bit (0 without a code), a cell's bit for `o` is
    /// `ea = e(bit 23 - k of code(y))` and its neighbour's bit for `-o` is
    /// `eb = e(bit k of code(y + o))`: two comparisons of the same pair of
    /// values. The template cell at `y + o` meets the image cell at
    /// `y + o + l` at placement `l`, so moving its `-o` plane by `-o` on
    /// both sides puts both bits at `y` without changing any correlation.
    /// Their sum `ta ea + tb eb` is then `U c + W z` with the template's
    /// `U = ta - tb`, `W = -(ta + tb)` and the image's
    /// `c = (ea - eb) / 2`, `z = -(ea + eb) / 2` where both codes are valid
    /// (`c = ea - eb`, `z = 0` where one is, since the template meets it
    /// with a zero then). This term is `U` against `c`.
    Order(usize),
    /// The same offsets' `W` against `z`. A census of real values gives
    /// `z = 1` where the two values tie and 0 elsewhere, so this term is
    /// needed only for offsets where the image has a tie.
    Tie(usize),
    /// Zero on both sides (pads a group to whole complex pairs).
    Zero,
}

impl Term {
    /// How the term's plane on the image or the template side is read off
    /// each cell's code and one neighbour's.
    fn rule(self, image_side: bool) -> PlaneRule {
        let pair = |k: usize| (neighbour(k), opposite_bits(k));
        let ((offset, bits), diff, sum, base, both) = match (self, image_side) {
            // Bit `b` of the cell against itself: `-(e + e) / 2` is `e`.
            (Self::Bit(b), _) => (((0, 0), (b, b)), 0.0, -0.5, 1.0, 0.0),
            (Self::Order(k), false) => (pair(k), 1.0, 0.0, 1.0, 0.0),
            (Self::Tie(k), false) => (pair(k), 0.0, 1.0, 1.0, 0.0),
            // Both codes valid: halved (exactly: the sums are even then).
            (Self::Order(k), true) => (pair(k), 1.0, 0.0, 1.0, -0.5),
            (Self::Tie(k), true) => (pair(k), 0.0, 1.0, 0.0, 0.5),
            (Self::Zero, _) => (((0, 0), (0, 0)), 0.0, 0.0, 0.0, 0.0),
        };
        PlaneRule {
            offset,
            bits,
            diff,
            sum,
            base,
            both,
        }
    }
}

/// A term's plane as arithmetic on a cell's code `a` and its neighbour's
/// `b` at `offset`: with `ea`, `eb` the +1 / -1 of their `bits` (0 without
/// a code), the value is `(diff (ea - eb) - sum (ea + eb)) (base + both v)`,
/// `v` 1 where both codes are valid. Every [`Term`] is one set of these
/// small, exactly representable factors, so that one loop without
/// branches fills any pair of terms.
#[derive(Debug, Clone, Copy)]
struct PlaneRule {
    offset: (isize, isize),
    bits: (u32, u32),
    diff: f32,
    sum: f32,
    base: f32,
    both: f32,
}

impl PlaneRule {
    #[inline(always)]
    fn value(&self, a: u32, b: u32) -> f32 {
        let (ea, eb) = (sign_of_bit(a, self.bits.0), sign_of_bit(b, self.bits.1));
        let (diff, sum) = ((ea - eb) as f32, -(ea + eb) as f32);
        // A product rather than a shift by a per-cell amount, which SSE2
        // lacks.
        let both = f32::from(u8::from(a != INVALID) & u8::from(b != INVALID));
        (diff * self.diff + sum * self.sum) * (self.base + self.both * both)
    }
}

/// +1 or -1 for bit `bit` of a valid code, 0 for no code.
#[inline(always)]
fn sign_of_bit(code: u32, bit: u32) -> i32 {
    // All ones for a valid code, so that the mask keeps the sign.
    let valid = -i32::from(code != INVALID);
    (2 * ((code >> bit) & 1) as i32 - 1) & valid
}

/// Row `r` of a pair of terms' planes on one side, the real parts the
/// first term's and the imaginary parts the second's, `out.len()` cells.
fn fill_pair_row(
    codes: &Bordered,
    (re, im): (PlaneRule, PlaneRule),
    r: usize,
    out: &mut [Complex<f32>],
) {
    let n = out.len();
    let here = &codes.row(r, (0, 0))[..n];
    let (there_re, there_im) = (&codes.row(r, re.offset)[..n], &codes.row(r, im.offset)[..n]);
    pair_plane_row(here, (there_re, there_im), (re, im), out);
}

/// [`fill_pair_row`] for two [`Term::Order`] planes, the common pair (a
/// window without ties has no other), in integers: `ea - eb`, on the image
/// side halved by a shift where both codes are valid, the same values as
/// their [`PlaneRule`]s give.
fn fill_order_pair_row(
    codes: &Bordered,
    (k_re, k_im): (usize, usize),
    image_side: bool,
    r: usize,
    out: &mut [Complex<f32>],
) {
    let n = out.len();
    let here = &codes.row(r, (0, 0))[..n];
    let there = (
        &codes.row(r, neighbour(k_re))[..n],
        &codes.row(r, neighbour(k_im))[..n],
    );
    let bits = (opposite_bits(k_re), opposite_bits(k_im));
    order_pair_row(here, there, bits, image_side, out);
}

multiversion! {
/// [`fill_order_pair_row`]'s loop, one per side, in AVX2 where the CPU has
/// it.
fn order_pair_row(
    here: &[u32],
    there: (&[u32], &[u32]),
    bits: ((u32, u32), (u32, u32)),
    image_side: bool,
    out: &mut [Complex<f32>],
) {
    if image_side {
        order_pair_loop::<true>(here, there, bits, out);
    } else {
        order_pair_loop::<false>(here, there, bits, out);
    }
}
}

/// The body of [`order_pair_row`] for one side.
#[inline(always)]
fn order_pair_loop<const IMAGE: bool>(
    here: &[u32],
    there: (&[u32], &[u32]),
    (bits_re, bits_im): ((u32, u32), (u32, u32)),
    out: &mut [Complex<f32>],
) {
    #[inline(always)]
    fn value<const IMAGE: bool>(a: u32, b: u32, (bit_a, bit_b): (u32, u32)) -> f32 {
        let diff = sign_of_bit(a, bit_a) - sign_of_bit(b, bit_b);
        // Even where both codes are valid, so the shift halves it exactly.
        let both = u32::from(IMAGE) & u32::from(a != INVALID) & u32::from(b != INVALID);
        (diff >> both) as f32
    }
    let cells = out.iter_mut().zip(here).zip(there.0).zip(there.1);
    for (((z, &a), &b), &c) in cells {
        *z = Complex::new(value::<IMAGE>(a, b, bits_re), value::<IMAGE>(a, c, bits_im));
    }
}

multiversion! {
/// [`fill_pair_row`]'s loop, in AVX2 where the CPU has it (eight lanes
/// where baseline x86-64 has four).
fn pair_plane_row(
    here: &[u32],
    there: (&[u32], &[u32]),
    rules: (PlaneRule, PlaneRule),
    out: &mut [Complex<f32>],
) {
    let cells = out.iter_mut().zip(here).zip(there.0).zip(there.1);
    for (((z, &a), &b), &c) in cells {
        *z = Complex::new(rules.0.value(a, b), rules.1.value(a, c));
    }
}
}

multiversion! {
/// Whether the image has a tie at opposite offsets `k` (`neighbour(k)`)
/// and `23 - k`: a cell and its neighbour, both with codes, whose two bits
/// comparing them agree ([`Term::Tie`]'s image plane is not zero). One
/// integer pass over the bordered codes as a single slice, without
/// branches: a cell of the border, or a neighbour across a row's end,
/// holds [`INVALID`] and so never counts.
fn ties_at(image: &Bordered, k: usize) -> bool {
    let (bit_a, bit_b) = opposite_bits(k);
    let (dr, dc) = neighbour(k);
    let first = 2 * image.width + 2;
    let len = (image.height() - 1) * image.width + image.width - 4;
    let here = &image.codes[first..first + len];
    let start = (first as isize + dr * image.width as isize + dc) as usize;
    let there = &image.codes[start..start + len];
    let ties = here.iter().zip(there).fold(0u32, |acc, (&a, &b)| {
        let both = u32::from(a != INVALID) & u32::from(b != INVALID);
        acc | (both & !((a >> bit_a) ^ (b >> bit_b)))
    });
    ties & 1 != 0
}
}

/// What [`fft_sums`] correlates: both sides' codes with their borders,
/// whether every placement meets valid image codes only, and the terms.
struct FftInput {
    image: Bordered,
    templ: Bordered,
    clean_everywhere: bool,
    terms: Vec<Term>,
}

impl FftInput {
    /// The fewest real planes [`FftInput::transforms`] counts: 12 terms a
    /// side and the inverse.
    const FEWEST_TRANSFORMS: usize = 2 * 12 + 2;

    fn new(
        image: &[u32],
        (iw, ih): (usize, usize),
        templ: &[u32],
        (tw, th): (usize, usize),
        clean: &CleanRows,
    ) -> Self {
        let clean_everywhere = (0..ih - th + 1).all(|y| clean.row(y));
        let (image, templ) = (Bordered::new(image, iw, ih), Bordered::new(templ, tw, th));
        let terms = fft_terms(clean_everywhere, &image, &templ);
        Self {
            image,
            templ,
            clean_everywhere,
            terms,
        }
    }

    /// Real planes of the plan's size transformed, counting a complex map
    /// as two: each term on both sides, the inverse (two), and where some
    /// placement meets an invalid image code the overlap counts' three.
    fn transforms(&self) -> usize {
        2 * self.terms.len() + 2 + if self.clean_everywhere { 0 } else { 3 }
    }
}

/// The correlations whose sum is `S` ([`fft_sums`]): the 24 bit planes,
/// or, where every placement meets valid image codes only
/// (`clean_everywhere`) and every valid template cell lies within the
/// rows and columns that the moves of [`Term::Order`] keep inside the
/// template (which a census transform's 2-cell border of no codes
/// ensures), one [`Term::Order`] per pair of opposite offsets and a
/// [`Term::Tie`] for each pair where the image has a tie: 12 to 24 planes
/// a side instead of 24.
fn fft_terms(clean_everywhere: bool, image: &Bordered, templ: &Bordered) -> Vec<Term> {
    let bits = || (0..24).map(Term::Bit).collect();
    if !clean_everywhere {
        return bits();
    }
    let (tw, th) = (templ.width - 4, templ.height());
    // A move by -o (o = neighbour(k), k < 12: up to two rows down and two
    // columns either way) keeps the cell inside the template.
    let inside = (0..th).all(|r| {
        (0..tw).all(|x| {
            let edge = r + 2 >= th || x < 2 || x + 2 >= tw;
            !edge || templ.at(r, x, (0, 0)) == INVALID
        })
    });
    if !inside {
        return bits();
    }
    let mut terms = Vec::with_capacity(24);
    for k in 0..12 {
        terms.push(Term::Order(k));
        if ties_at(image, k) {
            terms.push(Term::Tie(k));
        }
    }
    terms
}

/// Which output rows meet only valid image codes: those whose placements
/// read no [`INVALID`] code in the rectangle the template's valid cells
/// sweep. Answered from running counts of the image rows that hold an
/// invalid code in the columns the template sweeps, so each row costs two
/// lookups.
struct CleanRows {
    /// Image rows holding an invalid code in the swept columns, counted
    /// from the top: `ih + 1` running counts.
    bad_rows: Vec<u32>,
    /// The template's valid cells' rows, as a half-open range (empty when
    /// it has none).
    rows: (usize, usize),
}

impl CleanRows {
    fn new(image: &[u32], iw: usize, ih: usize, cells: &[(usize, usize, u32)], ow: usize) -> Self {
        let span = |key: fn(&(usize, usize, u32)) -> usize| {
            let lo = cells.iter().map(key).min().unwrap_or(0);
            let hi = cells.iter().map(key).max().map_or(0, |m| m + 1);
            (lo, hi)
        };
        let (rows, cols) = (span(|c| c.0), span(|c| c.1));
        // The columns any placement's valid template cells reach.
        let (c0, c1) = (cols.0, (cols.1 + ow - 1).min(iw));
        let mut bad_rows = vec![0u32; ih + 1];
        for r in 0..ih {
            let line = &image[r * iw..(r + 1) * iw][c0.min(c1)..c1];
            // A fold rather than `any`, so that it vectorises.
            let bad = line.iter().fold(false, |b, &code| b | (code == INVALID));
            bad_rows[r + 1] = bad_rows[r] + u32::from(bad);
        }
        Self { bad_rows, rows }
    }

    /// Whether output row `y` meets no invalid image code.
    fn row(&self, y: usize) -> bool {
        if self.rows.0 >= self.rows.1 {
            return false;
        }
        self.bad_rows[y + self.rows.1] == self.bad_rows[y + self.rows.0]
    }
}

/// Template cells summed in one pass of byte counters: a code's byte holds
/// at most 8 disagreeing bits, and 31 x 8 fits in a byte.
const CELLS_PER_BLOCK: usize = 31;

/// The disagreeing bits of output row `y`, added to `dis` per placement,
/// where every image code the row meets is valid. The fast path of census
/// matching: per-byte popcounts (nibble-table lookups, `vpshufb`) summed in
/// byte counters, as a kernel chosen at run time for AVX-512BW (16
/// placements at a time, 16 cells added in carry-save form) or AVX2 (32), elsewhere, or on rows too short for
/// a kernel, as the same counting in portable code. All give the same
/// integers.
fn row_disagreements(
    cells: &[(usize, usize, u32)],
    image: &[u32],
    iw: usize,
    y: usize,
    dis: &mut [u32],
) {
    #[cfg(target_arch = "x86_64")]
    {
        if dis.len() >= 16 && std::arch::is_x86_feature_detected!("avx512bw") {
            // SAFETY: `row_disagreements_avx512` requires only that the CPU
            // supports AVX-512F and BW (BW implies F), just detected.
            unsafe { row_disagreements_avx512(cells, image, iw, y, dis) };
            return;
        }
        if dis.len() >= 32 && std::arch::is_x86_feature_detected!("avx2") {
            // SAFETY: `row_disagreements_avx2` requires only that the CPU
            // supports AVX2, which was just detected.
            unsafe { row_disagreements_avx2(cells, image, iw, y, dis) };
            return;
        }
    }
    row_disagreements_portable(cells, image, iw, y, 0, dis);
}

/// The chunks of `lanes` placements that cover a row of `width >= lanes`:
/// `(start, keep)`, where the chunk's sums go to placements
/// `start + keep .. start + lanes`. The last chunk is moved back to end at
/// the row's end, and keeps only the placements not summed before, so no
/// placement is left to slower code or counted twice.
#[cfg_attr(not(target_arch = "x86_64"), allow(dead_code))]
fn chunks_covering(width: usize, lanes: usize) -> impl Iterator<Item = (usize, usize)> {
    (0..width.div_ceil(lanes)).map(move |k| {
        let start = (k * lanes).min(width - lanes);
        (start, k * lanes - start)
    })
}

/// [`row_disagreements`] for placements `x0 .. x0 + dis.len()`, portably:
/// per-byte popcounts (SWAR) gathered in byte counters, a block of
/// [`CELLS_PER_BLOCK`] cells at a time.
fn row_disagreements_portable(
    cells: &[(usize, usize, u32)],
    image: &[u32],
    iw: usize,
    y: usize,
    x0: usize,
    dis: &mut [u32],
) {
    let w = dis.len();
    let mut bytes = vec![0u32; w];
    for block in cells.chunks(CELLS_PER_BLOCK) {
        bytes.fill(0);
        for &(tr, tc, code) in block {
            let start = (y + tr) * iw + tc + x0;
            for (b, &other) in bytes.iter_mut().zip(&image[start..start + w]) {
                let x = code ^ other;
                let x = x - ((x >> 1) & 0x5555_5555);
                let x = (x & 0x3333_3333) + ((x >> 2) & 0x3333_3333);
                *b += (x + (x >> 4)) & 0x0f0f_0f0f;
            }
        }
        for (d, &b) in dis.iter_mut().zip(&bytes) {
            *d += (b & 0xff) + ((b >> 8) & 0xff) + ((b >> 16) & 0xff) + (b >> 24);
        }
    }
}

/// [`row_disagreements`] with AVX2: 32 placements at a time in four
/// registers of byte counters; the popcount of each byte is two lookups in
/// a 16-entry nibble table. Needs `dis.len() >= 32`.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
fn row_disagreements_avx2(
    cells: &[(usize, usize, u32)],
    image: &[u32],
    iw: usize,
    y: usize,
    dis: &mut [u32],
) {
    use std::arch::x86_64::*;
    const LANES: usize = 32;
    let nibble_counts = _mm256_setr_epi8(
        0, 1, 1, 2, 1, 2, 2, 3, 1, 2, 2, 3, 2, 3, 3, 4, 0, 1, 1, 2, 1, 2, 2, 3, 1, 2, 2, 3, 2, 3,
        3, 4,
    );
    let low = _mm256_set1_epi8(0x0f);
    let ones8 = _mm256_set1_epi8(1);
    let ones16 = _mm256_set1_epi16(1);
    for (x0, keep) in chunks_covering(dis.len(), LANES) {
        let mut total = [_mm256_setzero_si256(); 4];
        for block in cells.chunks(CELLS_PER_BLOCK) {
            let mut bytes = [_mm256_setzero_si256(); 4];
            for &(tr, tc, code) in block {
                let start = (y + tr) * iw + tc + x0;
                let line = &image[start..start + LANES];
                let code = _mm256_set1_epi32(code as i32);
                for (j, b) in bytes.iter_mut().enumerate() {
                    // SAFETY: `line` holds 32 codes, so the 8 read at
                    // `8 * j` (j < 4) are inside it; `loadu` allows any
                    // alignment.
                    let v = unsafe { _mm256_loadu_si256(line.as_ptr().add(8 * j).cast()) };
                    let x = _mm256_xor_si256(v, code);
                    let lo = _mm256_and_si256(x, low);
                    let hi = _mm256_and_si256(_mm256_srli_epi16::<4>(x), low);
                    let counts = _mm256_add_epi8(
                        _mm256_shuffle_epi8(nibble_counts, lo),
                        _mm256_shuffle_epi8(nibble_counts, hi),
                    );
                    *b = _mm256_add_epi8(*b, counts);
                }
            }
            for (t, &b) in total.iter_mut().zip(&bytes) {
                // Bytes summed in pairs, then pairs of pairs: one count per code.
                let sums = _mm256_madd_epi16(_mm256_maddubs_epi16(b, ones8), ones16);
                *t = _mm256_add_epi32(*t, sums);
            }
        }
        let mut sums = [0u32; LANES];
        for (j, t) in total.iter().enumerate() {
            // SAFETY: `sums` holds 32 u32, so the 8 written at `8 * j`
            // (j < 4) are inside it.
            unsafe { _mm256_storeu_si256(sums.as_mut_ptr().add(8 * j).cast(), *t) };
        }
        for (d, s) in dis[x0 + keep..x0 + LANES].iter_mut().zip(&sums[keep..]) {
            *d += s;
        }
    }
}

/// [`row_disagreements`] with AVX-512BW: 16 placements at a time in one
/// 512-bit register, every template cell in turn. The differing bits of 16
/// cells are first added bit by bit in carry-save form (the Harley-Seal
/// scheme: each full adder is two `vpternlogd`), so only one word in 16
/// needs a popcount; the carry-save words left at the end are counted with
/// their weights. Needs `dis.len() >= 16`.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f,avx512bw")]
fn row_disagreements_avx512(
    cells: &[(usize, usize, u32)],
    image: &[u32],
    iw: usize,
    y: usize,
    dis: &mut [u32],
) {
    use std::arch::x86_64::*;
    const LANES: usize = 16;
    const GROUP: usize = 16;
    let nibble_counts = _mm512_broadcast_i32x4(_mm_setr_epi8(
        0, 1, 1, 2, 1, 2, 2, 3, 1, 2, 2, 3, 2, 3, 3, 4,
    ));
    let low = _mm512_set1_epi8(0x0f);
    let ones8 = _mm512_set1_epi8(1);
    let ones16 = _mm512_set1_epi16(1);
    // The set bits of each 32-bit lane.
    let popcount = |x: __m512i| {
        let lo = _mm512_and_si512(x, low);
        let hi = _mm512_and_si512(_mm512_srli_epi16::<4>(x), low);
        let bytes = _mm512_add_epi8(
            _mm512_shuffle_epi8(nibble_counts, lo),
            _mm512_shuffle_epi8(nibble_counts, hi),
        );
        _mm512_madd_epi16(_mm512_maddubs_epi16(bytes, ones8), ones16)
    };
    // A full adder on every bit: (carry, sum) of a + b + c.
    let csa = |a: __m512i, b: __m512i, c: __m512i| {
        (
            _mm512_ternarylogic_epi32::<0xe8>(a, b, c),
            _mm512_ternarylogic_epi32::<0x96>(a, b, c),
        )
    };
    // A cell's offset from the row's first image code.
    let offset = |&(tr, tc, _): &(usize, usize, u32)| tr * iw + tc;
    let reach = cells
        .iter()
        .map(offset)
        .max()
        .map_or(0, |m| m + y * iw + dis.len());
    assert!(
        reach <= image.len(),
        "census row {y} reaches past the image"
    );
    for (x0, keep) in chunks_covering(dis.len(), LANES) {
        let base = image[y * iw + x0..].as_ptr();
        // The 16 image codes a cell meets, XOR its code.
        let differ = |cell: &(usize, usize, u32)| {
            // SAFETY: `base + offset(cell) + 16` is at most
            // `y * iw + x0 + offset(cell) + 16 <= reach <= image.len()`
            // (`x0 + 16 <= dis.len()`), so the 16 codes read are inside
            // `image`; `loadu` allows any alignment.
            let v = unsafe { _mm512_loadu_si512(base.add(offset(cell)).cast()) };
            _mm512_xor_si512(v, _mm512_set1_epi32(cell.2 as i32))
        };
        let zero = _mm512_setzero_si512();
        let (mut total, mut ones, mut twos, mut fours, mut eights) = (zero, zero, zero, zero, zero);
        let groups = cells.chunks_exact(GROUP);
        let rest = groups.remainder();
        for group in groups {
            let d = |i: usize| differ(&group[i]);
            let (twos_a, o) = csa(ones, d(0), d(1));
            let (twos_b, o) = csa(o, d(2), d(3));
            let (fours_a, t) = csa(twos, twos_a, twos_b);
            let (twos_a, o) = csa(o, d(4), d(5));
            let (twos_b, o) = csa(o, d(6), d(7));
            let (fours_b, t) = csa(t, twos_a, twos_b);
            let (eights_a, f) = csa(fours, fours_a, fours_b);
            let (twos_a, o) = csa(o, d(8), d(9));
            let (twos_b, o) = csa(o, d(10), d(11));
            let (fours_a, t) = csa(t, twos_a, twos_b);
            let (twos_a, o) = csa(o, d(12), d(13));
            let (twos_b, o) = csa(o, d(14), d(15));
            let (fours_b, t) = csa(t, twos_a, twos_b);
            let (eights_b, f) = csa(f, fours_a, fours_b);
            let (sixteens, e) = csa(eights, eights_a, eights_b);
            (ones, twos, fours, eights) = (o, t, f, e);
            total = _mm512_add_epi32(total, _mm512_slli_epi32::<4>(popcount(sixteens)));
        }
        total = _mm512_add_epi32(total, _mm512_slli_epi32::<3>(popcount(eights)));
        total = _mm512_add_epi32(total, _mm512_slli_epi32::<2>(popcount(fours)));
        total = _mm512_add_epi32(total, _mm512_slli_epi32::<1>(popcount(twos)));
        total = _mm512_add_epi32(total, popcount(ones));
        for cell in rest {
            total = _mm512_add_epi32(total, popcount(differ(cell)));
        }
        let mut sums = [0u32; LANES];
        // SAFETY: `sums` holds the 16 u32 written.
        unsafe { _mm512_storeu_si512(sums.as_mut_ptr().cast(), total) };
        for (d, s) in dis[x0 + keep..x0 + LANES].iter_mut().zip(&sums[keep..]) {
            *d += s;
        }
    }
}

multiversion! {
/// The sums of output row `y`: for each placement, the agreeing bits of
/// every template cell whose image code is valid, and how many such cells
/// there are. This is the hot spot of census matching; on x86-64 CPUs with
/// AVX2 it runs as a copy compiled for AVX2 (eight lanes, the popcount by
/// nibble lookup), chosen at run time, elsewhere as the portable code
/// (`multiversion!`). Both are the same integer arithmetic, so the
/// scores are identical.
fn row_sums(
    cells: &[(usize, usize, u32)],
    image: &[u32],
    iw: usize,
    y: usize,
    agree: &mut [u32],
    n: &mut [u32],
) {
    let ow = agree.len();
    for &(tr, tc, code) in cells {
        let start = (y + tr) * iw + tc;
        let line = &image[start..start + ow];
        for ((a, k), &other) in agree.iter_mut().zip(n.iter_mut()).zip(line) {
            let valid = u32::from(other != INVALID);
            // Codes have 24 bits; the mask keeps an invalid neighbour's
            // difference in range too (it is then counted zero times).
            *a += valid * (24 - ((code ^ other) & CODE_MASK).count_ones());
            *k += valid;
        }
    }
}
}

/// Census-transform score map over the same candidates as [`super::ncc_score_map`]:
/// census codes of both gradient-magnitude images (NaN kept as no data),
/// scored by the fraction of agreeing bits.
pub fn census_score_map(
    local: &Raster,
    global: &Raster,
    prior: (f64, f64),
    window_m: f64,
) -> Result<ScoreMap> {
    let (size, region) = search_region(local, global, prior, window_m, 0)?;
    let scores = CensusTemplate::new(local)?.scores(&region)?;
    Ok(ScoreMap {
        size,
        step_m: global.resolution_m(),
        prior,
        scores,
    })
}

/// A local map's census codes (of its gradient magnitudes), made once and
/// scored over as many orbital regions as a search needs.
struct CensusTemplate {
    codes: Vec<u32>,
    width: usize,
    height: usize,
}

impl CensusTemplate {
    fn new(local: &Raster) -> Result<Self> {
        let (width, height) = (local.width(), local.height());
        let templ = sobel_magnitude(local)?;
        let codes = census_transform(&Grid {
            data: templ.data(),
            width,
            height,
        });
        Ok(Self {
            codes,
            width,
            height,
        })
    }

    /// The scores of every placement inside `region` (cut by
    /// [`search_region`]).
    fn scores(&self, region: &Raster) -> Result<Vec<f32>> {
        let image = sobel_magnitude(region)?;
        let (iw, ih) = (region.width(), region.height());
        let ci = census_transform(&Grid {
            data: image.data(),
            width: iw,
            height: ih,
        });
        census_scores(&ci, iw, ih, &self.codes, self.width, self.height)
    }
}

/// Census codes of the gradient images, scored by agreeing bits.
#[derive(Debug, Clone, Copy, Default)]
pub struct CensusMatcher;

impl Matcher for CensusMatcher {
    fn name(&self) -> &str {
        "census"
    }
    fn score_range(&self) -> (f32, f32) {
        (0.0, 1.0)
    }
    fn score_map(
        &self,
        local: &Raster,
        global: &Raster,
        prior: (f64, f64),
        window_m: f64,
    ) -> Result<ScoreMap> {
        census_score_map(local, global, prior, window_m)
    }

    /// The scores of one-cell score maps at each point, as the default
    /// gives them, with the local map's codes made once instead of at every
    /// point, and the points scored in parallel.
    fn score_points(
        &self,
        local: &Raster,
        global: &Raster,
        points: &[(f64, f64)],
    ) -> Result<Vec<f32>> {
        let templ = CensusTemplate::new(local)?;
        score_point_regions(local, global, points, |region| Ok(templ.scores(region)?[0]))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn transform_orders_neighbours_and_marks_nan_windows() {
        let (w, h) = (9, 9);
        let mut data: Vec<f32> = (0..w * h).map(|k| k as f32).collect();
        let codes = census_transform(&Grid {
            data: &data,
            width: w,
            height: h,
        });
        // Row-major ramp: neighbours before the centre are smaller, after it larger.
        assert_eq!(codes[4 * w + 4], (1 << 12) - 1);
        assert_eq!(codes[0], INVALID);
        // Gain and offset do not change the code.
        let scaled: Vec<f32> = data.iter().map(|v| 3.0 * v - 7.0).collect();
        assert_eq!(
            census_transform(&Grid {
                data: &scaled,
                width: w,
                height: h
            }),
            codes
        );
        // A NaN invalidates exactly the windows that hold it.
        data[2 * w + 2] = f32::NAN;
        let holed = census_transform(&Grid {
            data: &data,
            width: w,
            height: h,
        });
        assert_eq!(holed[4 * w + 4], INVALID);
        assert_eq!(holed[5 * w + 5], codes[5 * w + 5]);
    }

    #[test]
    fn the_row_wise_transform_equals_the_cell_by_cell_one() {
        // The transform as first written: each cell's 24 comparisons in turn.
        fn reference(g: &Grid) -> Vec<u32> {
            let (w, h) = (g.width, g.height);
            let mut out = vec![INVALID; w * h];
            for r in 2..h.saturating_sub(2) {
                for c in 2..w.saturating_sub(2) {
                    let centre = g.data[r * w + c];
                    let (mut code, mut valid) = (0u32, !centre.is_nan());
                    for dr in 0..5 {
                        for dc in 0..5 {
                            if dr == 2 && dc == 2 {
                                continue;
                            }
                            let v = g.data[(r + dr - 2) * w + c + dc - 2];
                            valid &= !v.is_nan();
                            code = (code << 1) | u32::from(v > centre);
                        }
                    }
                    if valid {
                        out[r * w + c] = code;
                    }
                }
            }
            out
        }
        let mut next = xorshift(0x0c0f_fee5u32);
        // Rows narrower than a step of lanes, exactly one step, one step and
        // a cell, and steps with a tail.
        for (w, h) in [(5, 5), (6, 9), (12, 7), (13, 8), (37, 23), (80, 80)] {
            // Few distinct values (so ties occur) and about one NaN in 40.
            let data: Vec<f32> = (0..w * h)
                .map(|_| {
                    let v = next();
                    if v.is_multiple_of(40) {
                        f32::NAN
                    } else {
                        (v % 7) as f32
                    }
                })
                .collect();
            let g = Grid {
                data: &data,
                width: w,
                height: h,
            };
            assert_eq!(census_transform(&g), reference(&g), "{w} x {h}");
        }
    }

    #[test]
    fn scores_peak_at_the_true_placement() {
        let (w, h) = (40, 36);
        let mut seed = 0x9e37_79b9u32;
        let data: Vec<f32> = (0..w * h)
            .map(|_| {
                seed ^= seed << 13;
                seed ^= seed >> 17;
                seed ^= seed << 5;
                (seed % 1000) as f32
            })
            .collect();
        let img = census_transform(&Grid {
            data: &data,
            width: w,
            height: h,
        });
        let (tx, ty, tw, th) = (9, 12, 15, 13);
        let tpl: Vec<u32> = (0..th)
            .flat_map(|r| (0..tw).map(move |c| (r, c)))
            .map(|(r, c)| img[(ty + r) * w + tx + c])
            .collect();
        let s = census_scores(&img, w, h, &tpl, tw, th).unwrap();
        let ow = w - tw + 1;
        let (k, best) = s
            .iter()
            .enumerate()
            .max_by(|a, b| a.1.total_cmp(b.1))
            .unwrap();
        assert_eq!((k % ow, k / ow), (tx, ty));
        assert_eq!(*best, 1.0);
        assert!(census_scores(&img, w, h, &tpl, 50, th).is_err());
    }

    #[test]
    fn a_placement_mostly_past_the_edge_cannot_win_on_a_few_cells() {
        let (w, h, tw, th) = (40, 36, 15, 13);
        let mut seed = 0x2545_f491u32;
        let mut img: Vec<u32> = (0..w * h)
            .map(|_| {
                seed ^= seed << 13;
                seed ^= seed >> 17;
                seed ^= seed << 5;
                seed & 0x00ff_ffff
            })
            .collect();
        // The rover's map: the image at (20, 12), 3 of 24 bits off everywhere.
        let (tx, ty) = (20, 12);
        let tpl: Vec<u32> = (0..th * tw)
            .map(|k| img[(ty + k / tw) * w + tx + k % tw] ^ 0b111)
            .collect();
        // West of column 14 is no data; column 14 holds the template's last
        // column exactly, so placement (0, 2) agrees perfectly on 13 cells.
        for r in 0..h {
            for c in 0..14 {
                img[r * w + c] = INVALID;
            }
        }
        for r in 0..th {
            img[(2 + r) * w + 14] = tpl[r * tw + tw - 1];
        }
        let s = census_scores(&img, w, h, &tpl, tw, th).unwrap();
        let ow = w - tw + 1;
        let best = (0..s.len()).max_by(|&a, &b| s[a].total_cmp(&s[b])).unwrap();
        assert_eq!((best % ow, best / ow), (tx, ty), "{}", s[best]);
        assert!((s[ty * ow + tx] - 21.0 / 24.0).abs() < 1e-6);
        let edge = s[2 * ow];
        assert!((edge - (0.5 + 0.5 * 13.0 / 195.0)).abs() < 1e-6, "{edge}");
    }

    /// A xorshift32 stream: test codes from a seed.
    fn xorshift(mut seed: u32) -> impl FnMut() -> u32 {
        move || {
            seed ^= seed << 13;
            seed ^= seed >> 17;
            seed ^= seed << 5;
            seed
        }
    }

    /// The scores cell by cell, as they were first written: the reference
    /// the row-wise loop must equal exactly.
    fn reference_scores(
        image: &[u32],
        iw: usize,
        templ: &[u32],
        tw: usize,
        ow: usize,
        oh: usize,
    ) -> Vec<f32> {
        let cells: Vec<(usize, u32)> = (0..templ.len())
            .filter(|&k| templ[k] != INVALID)
            .map(|k| ((k / tw) * iw + k % tw, templ[k]))
            .collect();
        let mut out = vec![0.0f32; ow * oh];
        for y in 0..oh {
            for x in 0..ow {
                let (mut agree, mut n) = (0u32, 0u32);
                for &(off, code) in &cells {
                    let other = image[y * iw + x + off];
                    if other != INVALID {
                        agree += 24 - (code ^ other).count_ones();
                        n += 1;
                    }
                }
                out[y * ow + x] = if n == 0 {
                    0.5
                } else {
                    let agreement = agree as f32 / (24 * n) as f32;
                    0.5 + (agreement - 0.5) * (n as f32 / cells.len() as f32)
                };
            }
        }
        out
    }

    #[test]
    fn the_row_wise_scores_equal_the_cell_by_cell_ones_exactly() {
        let mut next = xorshift(0x1234_5678u32);
        for (iw, ih, tw, th) in [
            (40, 36, 15, 13),
            (31, 29, 31, 29),
            (50, 20, 7, 19),
            (9, 9, 1, 1),
        ] {
            // Invalid cells in both, about one in five.
            let mut codes = |n: usize| -> Vec<u32> {
                (0..n)
                    .map(|_| {
                        if next().is_multiple_of(5) {
                            INVALID
                        } else {
                            next() & 0x00ff_ffff
                        }
                    })
                    .collect()
            };
            let image = codes(iw * ih);
            let templ = codes(tw * th);
            let fast = census_scores(&image, iw, ih, &templ, tw, th).unwrap();
            let (ow, oh) = (iw - tw + 1, ih - th + 1);
            assert_eq!(
                fast,
                reference_scores(&image, iw, &templ, tw, ow, oh),
                "{iw}x{ih} {tw}x{th}"
            );
        }
    }

    /// Random 24-bit codes, about one in `holes` invalid (none for 0), and
    /// census's invalid 2-cell border.
    fn random_codes(next: &mut impl FnMut() -> u32, w: usize, h: usize, holes: u32) -> Vec<u32> {
        (0..w * h)
            .map(|k| {
                let (r, c) = (k / w, k % w);
                let border = r < 2 || c < 2 || r + 2 >= h || c + 2 >= w;
                if border || (holes > 0 && next().is_multiple_of(holes)) {
                    INVALID
                } else {
                    next() & CODE_MASK
                }
            })
            .collect()
    }

    #[test]
    fn the_fft_sums_equal_the_direct_ones_exactly() {
        let mut next = xorshift(0x5eed_f00du32);
        // The full grid of a fix (100 x 100 placements of 80 x 80), with and
        // without holes in the image, a template with holes, and odd sizes.
        for (iw, ih, tw, th, image_holes, templ_holes) in [
            (179, 179, 80, 80, 0, 0),
            (179, 179, 80, 80, 0, 9),
            (179, 179, 80, 80, 6, 0),
            (121, 90, 41, 37, 4, 3),
            (33, 30, 33, 30, 5, 5),
        ] {
            let image = random_codes(&mut next, iw, ih, image_holes);
            let templ = random_codes(&mut next, tw, th, templ_holes);
            fft_sums_equal_the_direct_ones(
                &image,
                (iw, ih),
                &templ,
                (tw, th),
                &format!("{iw}x{ih}"),
            );
        }
    }

    /// Asserts that [`fft_sums`] gives the direct sums, row by row, and
    /// gives what it correlated.
    fn fft_sums_equal_the_direct_ones(
        image: &[u32],
        (iw, ih): (usize, usize),
        templ: &[u32],
        (tw, th): (usize, usize),
        what: &str,
    ) -> FftInput {
        let cells: Vec<(usize, usize, u32)> = (0..tw * th)
            .filter(|&k| templ[k] != INVALID)
            .map(|k| (k / tw, k % tw, templ[k]))
            .collect();
        let (ow, oh) = (iw - tw + 1, ih - th + 1);
        let clean = CleanRows::new(image, iw, ih, &cells, ow);
        let plan = CcorrPlan::new(iw, ih);
        let input = FftInput::new(image, (iw, ih), templ, (tw, th), &clean);
        let (agree, n) = fft_sums(&plan, &input, tw, th, cells.len())
            .expect("the FFT's rounding stays far under 1");
        let mut want_agree = vec![0u32; ow];
        let mut want_n = vec![0u32; ow];
        for y in 0..oh {
            want_agree.fill(0);
            want_n.fill(0);
            row_sums(&cells, image, iw, y, &mut want_agree, &mut want_n);
            assert_eq!(
                &agree[y * ow..(y + 1) * ow],
                &want_agree[..],
                "{what} row {y}"
            );
            assert_eq!(&n[y * ow..(y + 1) * ow], &want_n[..], "{what} row {y}");
        }
        input
    }

    #[test]
    fn census_codes_sum_by_fft_in_their_fewest_terms_and_exactly() {
        // Real grids' codes, the template a holed window of the image:
        // distinct values (12 terms), one tie across (13), few levels
        // (ties at every offset: 24), and an image with a hole (the 24 bit
        // planes). Every way sums to the direct sums.
        let mut next = xorshift(0x7e57_c0deu32);
        let (iw, ih, tw, th) = (121, 97, 41, 37);
        for (case, want) in [
            ("distinct", 12),
            ("one tie", 13),
            ("levels", 24),
            ("hole", 24),
        ] {
            let mut grid: Vec<f32> = (0..iw * ih)
                .map(|_| match case {
                    "levels" => (next() % 6) as f32,
                    // 24-bit integers are exact in f32, so none tie here.
                    _ => (next() >> 8) as f32,
                })
                .collect();
            if case == "one tie" {
                grid[50 * iw + 61] = grid[50 * iw + 60];
            }
            if case == "hole" {
                grid[60 * iw + 70] = f32::NAN;
            }
            let image = census_transform(&Grid {
                data: &grid,
                width: iw,
                height: ih,
            });
            let (x0, y0) = (30, 20);
            let local: Vec<f32> = (0..tw * th)
                .map(|k| {
                    if next().is_multiple_of(11) {
                        f32::NAN
                    } else {
                        grid[(y0 + k / tw) * iw + x0 + k % tw]
                    }
                })
                .collect();
            let templ = census_transform(&Grid {
                data: &local,
                width: tw,
                height: th,
            });
            let input = fft_sums_equal_the_direct_ones(&image, (iw, ih), &templ, (tw, th), case);
            assert_eq!(input.clean_everywhere, case != "hole", "{case}");
            assert_eq!(input.terms.len(), want, "{case}: {:?}", input.terms);
            let bits = input.terms.iter().all(|t| matches!(t, Term::Bit(_)));
            assert_eq!(bits, case == "hole", "{case}");
            let (ow, oh) = (iw - tw + 1, ih - th + 1);
            let scores = census_scores(&image, iw, ih, &templ, tw, th).unwrap();
            assert_eq!(
                scores,
                reference_scores(&image, iw, &templ, tw, ow, oh),
                "{case}"
            );
            // The true placement agrees on every bit of its valid cells.
            assert_eq!(scores[y0 * ow + x0], 1.0, "{case}");
        }
    }

    #[test]
    fn opposite_neighbours_are_opposite_offsets_in_code_order() {
        for i in 0..24 {
            let (a, b) = (neighbour(i), neighbour(23 - i));
            assert_eq!((a.0 + b.0, a.1 + b.1), (0, 0), "{i}");
            assert_ne!(a, (0, 0));
        }
        // The first offset is the top left, which census_transform shifts in
        // first (bit 23).
        assert_eq!(neighbour(0), (-2, -2));
        assert_eq!(neighbour(11), (0, -1));
    }

    #[test]
    fn a_full_grid_sums_by_fft_a_sparse_map_directly_and_both_score_as_cell_by_cell() {
        let mut next = xorshift(0xfeed_beefu32);
        let (iw, ih, tw, th) = (179, 179, 80, 80);
        let fft = CcorrPlan::fft_size_for(iw, ih);
        assert_eq!(SumsBy::cheaper(76 * 76, 100, 100, fft, 50), SumsBy::Fft);
        assert_eq!(SumsBy::cheaper(600, 100, 100, fft, 50), SumsBy::Direct);
        let image = random_codes(&mut next, iw, ih, 50);
        for holes in [0, 2] {
            let mut templ = random_codes(&mut next, tw, th, holes);
            if holes > 0 {
                // A rover's sparse map: a few hundred cells observed.
                for (k, c) in templ.iter_mut().enumerate() {
                    if k % 9 != 0 {
                        *c = INVALID;
                    }
                }
            }
            let want = reference_scores(&image, iw, &templ, tw, iw - tw + 1, ih - th + 1);
            assert_eq!(census_scores(&image, iw, ih, &templ, tw, th).unwrap(), want);
        }
    }

    #[test]
    fn rows_meeting_only_valid_codes_score_as_cell_by_cell() {
        let mut next = xorshift(0x0bad_cafeu32);
        // Row widths around the 32-placement kernel (1, 31, 32, 33, 64,
        // 100), templates with holes, and census's invalid 2-cell border
        // on the image, so that rows take the fast path.
        for (iw, ih, tw, th) in [
            (45, 50, 45, 40),
            (70, 50, 40, 30),
            (76, 44, 44, 30),
            (77, 44, 45, 30),
            (100, 36, 37, 20),
            (179, 120, 80, 80),
        ] {
            let mut image: Vec<u32> = (0..iw * ih).map(|_| next() & 0x00ff_ffff).collect();
            for r in 0..ih {
                for c in 0..iw {
                    if r < 2 || c < 2 || r + 2 >= ih || c + 2 >= iw {
                        image[r * iw + c] = INVALID;
                    }
                }
            }
            let templ: Vec<u32> = (0..tw * th)
                .map(|k| {
                    let (r, c) = (k / tw, k % tw);
                    if r < 2 || c < 2 || r + 2 >= th || c + 2 >= tw || next().is_multiple_of(7) {
                        INVALID
                    } else {
                        next() & 0x00ff_ffff
                    }
                })
                .collect();
            let (ow, oh) = (iw - tw + 1, ih - th + 1);
            let cells: Vec<(usize, usize, u32)> = (0..tw * th)
                .filter(|&k| templ[k] != INVALID)
                .map(|k| (k / tw, k % tw, templ[k]))
                .collect();
            let clean = CleanRows::new(&image, iw, ih, &cells, ow);
            assert!((0..oh).all(|y| clean.row(y)), "{iw}x{ih} {tw}x{th}");
            let want = reference_scores(&image, iw, &templ, tw, ow, oh);
            assert_eq!(census_scores(&image, iw, ih, &templ, tw, th).unwrap(), want);
            // One invalid code inside: the rows that meet it take the
            // general path, the others stay fast, and all still agree.
            image[(ih / 2) * iw + iw / 2] = INVALID;
            let clean = CleanRows::new(&image, iw, ih, &cells, ow);
            assert!((0..oh).any(|y| !clean.row(y)));
            let want = reference_scores(&image, iw, &templ, tw, ow, oh);
            assert_eq!(census_scores(&image, iw, ih, &templ, tw, th).unwrap(), want);
            // Each kernel this CPU has counts as the portable code does.
            let mut want = vec![0u32; ow];
            row_disagreements_portable(&cells, &image, iw, 1, 0, &mut want);
            let mut got = vec![0u32; ow];
            row_disagreements(&cells, &image, iw, 1, &mut got);
            assert_eq!(got, want);
            #[cfg(target_arch = "x86_64")]
            {
                if ow >= 32 && std::arch::is_x86_feature_detected!("avx2") {
                    let mut got = vec![0u32; ow];
                    // SAFETY: AVX2 was just detected.
                    unsafe { row_disagreements_avx2(&cells, &image, iw, 1, &mut got) };
                    assert_eq!(got, want, "AVX2, {ow} placements");
                }
                if ow >= 16 && std::arch::is_x86_feature_detected!("avx512bw") {
                    let mut got = vec![0u32; ow];
                    // SAFETY: AVX-512BW (and so F) was just detected.
                    unsafe { row_disagreements_avx512(&cells, &image, iw, 1, &mut got) };
                    assert_eq!(got, want, "AVX-512, {ow} placements");
                }
            }
        }
    }
}
