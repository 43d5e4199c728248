//! Normalized cross-correlation, OpenCV's `TM_CCORR_NORMED`, by FFT.
//!
//! `R(x, y) = sum T(x', y') I(x + x', y + y') / sqrt(sum T^2 * sum I(x + x', y + y')^2)`
//! over every placement of the template `T` fully inside the image `I`.
//! The numerator of all placements is one circular cross-correlation
//! (forward FFTs of the image and the zero-padded template, a product with
//! the conjugate, an inverse FFT: with the template padded to the image size,
//! valid placements never wrap), using real-input FFTs along rows (`realfft`)
//! and complex ones along columns (`rustfft`); the window energies come from
//! an integral image of `I^2`. This is the matcher of GA SLAM (Geromichalos et al. 2020),
//! which correlates Sobel gradient magnitudes.

use super::{Matcher, ScoreMap, gradient_zero_nan, score_point_regions, search_region};
use crate::error::{Error, Result};
use crate::raster::Raster;
use crate::simd::multiversion;
use realfft::{ComplexToReal, RealFftPlanner, RealToComplex};
use rustfft::FftPlanner;
use rustfft::num_complex::Complex;
use std::collections::VecDeque;
use std::sync::{Arc, Mutex, OnceLock};

/// Row-major 2-D data: `width x height` values.
#[derive(Debug, Clone, Copy)]
pub struct Grid<'a> {
    /// Values, row-major.
    pub data: &'a [f32],
    /// Columns.
    pub width: usize,
    /// Rows.
    pub height: usize,
}

fn check(image: &Grid, templ: &Grid) -> Result<(usize, usize)> {
    if image.data.len() != image.width * image.height
        || templ.data.len() != templ.width * templ.height
    {
        return Err(Error::invalid("grid size does not match its data"));
    }
    if templ.width == 0
        || templ.height == 0
        || templ.width > image.width
        || templ.height > image.height
    {
        return Err(Error::invalid(format!(
            "template {} x {} does not fit in image {} x {}",
            templ.width, templ.height, image.width, image.height
        )));
    }
    Ok((
        image.width - templ.width + 1,
        image.height - templ.height + 1,
    ))
}

/// The FFT size for `n` values: the smallest `2^a 3^b >= n` with `a >= 2`.
/// rustfft's radix-4 and radix-3 paths are its fast ones: on this project's
/// AVX2 machines a 2-D real transform of 192 x 192 takes 0.82x the time of
/// 180 x 180 (2^2 3^2 5), 128 x 128 0.42x that of 125 x 125, and 48 x 48
/// 0.41x that of 45 x 45; where a factor of 5 would give a smaller size,
/// this one is at most 15 % slower (150 x 150 against 192 x 192),
/// measured over sizes 41 to 400 on 2026-12-18.
fn smooth_size(n: usize) -> usize {
    (n.max(4)..)
        .find(|&m| {
            let mut k = m;
            let mut twos = 0;
            while k % 2 == 0 {
                k /= 2;
                twos += 1;
            }
            while k % 3 == 0 {
                k /= 3;
            }
            k == 1 && twos >= 2
        })
        .expect("such numbers are unbounded")
}

/// Window sums of `v^2` for every placement, from an integral image.
fn window_energy(image: &Grid, tw: usize, th: usize, ow: usize, oh: usize) -> Vec<f64> {
    let (w, h) = (image.width, image.height);
    let mut sat = vec![0.0f64; (w + 1) * (h + 1)];
    for r in 0..h {
        let mut row = 0.0f64;
        for c in 0..w {
            let v = f64::from(image.data[r * w + c]);
            row += v * v;
            sat[(r + 1) * (w + 1) + c + 1] = sat[r * (w + 1) + c + 1] + row;
        }
    }
    let mut out = vec![0.0f64; ow * oh];
    for y in 0..oh {
        for x in 0..ow {
            let a = sat[y * (w + 1) + x];
            let b = sat[y * (w + 1) + x + tw];
            let c = sat[(y + th) * (w + 1) + x];
            let d = sat[(y + th) * (w + 1) + x + tw];
            out[y * ow + x] = (d - b - c + a).max(0.0);
        }
    }
    out
}

/// `num / sqrt(energy * templ_energy)`, clamped to -1..1 (Cauchy-Schwarz
/// bounds it there; beyond is rounding), and 0 for a window with no energy
/// (as OpenCV gives): one whose energy is at most `floor`.
fn normalise(num: f64, energy: f64, templ_energy: f64, floor: f64) -> f32 {
    let den = (energy * templ_energy).sqrt();
    if energy > floor && den > f64::EPSILON * 1e3 {
        (num / den).clamp(-1.0, 1.0) as f32
    } else {
        0.0
    }
}

multiversion! {
/// `acc += x * conj(y)`, element by element: a product of spectra summed
/// over channels, in AVX2 where the CPU has it (the same products: Rust
/// contracts no multiply and add into an FMA).
fn add_product_conj(acc: &mut [Complex<f32>], x: &[Complex<f32>], y: &[Complex<f32>]) {
    for ((a, x), y) in acc.iter_mut().zip(x).zip(y) {
        *a += x * y.conj();
    }
}
}

/// The buffers of [`CcorrPlan::spectrum_transposed`], reused across the
/// channels of one correlation.
struct SpectrumBuffers {
    /// Row transforms, `h x cw`.
    spec: Vec<Complex<f32>>,
    /// One zero-padded source row.
    row: Vec<f32>,
    row_scratch: Vec<Complex<f32>>,
    col_scratch: Vec<Complex<f32>>,
}

/// FFT plans and buffers for correlating templates over images of one size:
/// build once per search-window size, reuse for every fix.
pub struct CcorrPlan {
    /// Image size the plan was built for.
    image: (usize, usize),
    /// Padded FFT size.
    w: usize,
    h: usize,
    row_fwd: Arc<dyn RealToComplex<f32>>,
    row_inv: Arc<dyn ComplexToReal<f32>>,
    col_fwd: Arc<dyn rustfft::Fft<f32>>,
    col_inv: Arc<dyn rustfft::Fft<f32>>,
    /// Complex transforms along rows (forward, inverse), planned on first
    /// use: only [`CcorrPlan::ccorr_channel_pairs_by_rows`] needs them.
    complex_rows: OnceLock<ComplexRows>,
}

/// Forward and inverse complex transforms of a plan's row length.
type ComplexRows = (Arc<dyn rustfft::Fft<f32>>, Arc<dyn rustfft::Fft<f32>>);

/// What writes a map's rows by channel pair for
/// [`CcorrPlan::ccorr_channel_pairs_by_rows`]: `(pair, row, values)`.
pub type PairRows<'a> = dyn Fn(usize, usize, &mut [Complex<f32>]) + Sync + 'a;

/// Row `r` of channel pair `p` of channel-major `width x height` maps, as
/// [`CcorrPlan::ccorr_channel_pairs_by_rows`] reads it: channel `2p` the
/// real parts, `2p + 1` the imaginary ones (zero past the last channel).
pub fn channel_pairs(
    data: &[f32],
    width: usize,
    height: usize,
    channels: usize,
) -> impl Fn(usize, usize, &mut [Complex<f32>]) + Sync + '_ {
    let plane = width * height;
    move |p, r, row| {
        let re = &data[2 * p * plane + r * width..][..width];
        if 2 * p + 1 < channels {
            let im = &data[(2 * p + 1) * plane + r * width..][..width];
            for ((z, &a), &b) in row.iter_mut().zip(re).zip(im) {
                *z = Complex::new(a, b);
            }
        } else {
            for (z, &a) in row.iter_mut().zip(re) {
                *z = Complex::new(a, 0.0);
            }
        }
    }
}

impl std::fmt::Debug for CcorrPlan {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("CcorrPlan")
            .field("image", &self.image)
            .field("fft", &(self.w, self.h))
            .finish()
    }
}

/// Plans kept by [`CcorrPlan::shared`]: a rover's fixes use a handful of
/// window sizes.
const SHARED_PLANS: usize = 16;

impl CcorrPlan {
    /// The plan for `width x height` images, shared across calls and
    /// threads: planning (rustfft's twiddle tables, several plans a size)
    /// costs up to a tenth of an NCC correlation of a 179 x 179 window
    /// (the matching bench), and a plan is never changed once made. The [`SHARED_PLANS`] sizes used
    /// last are kept, the oldest dropped first.
    pub fn shared(width: usize, height: usize) -> Arc<CcorrPlan> {
        static PLANS: Mutex<VecDeque<Arc<CcorrPlan>>> = Mutex::new(VecDeque::new());
        // A poisoned lock still holds whole plans: each is pushed made.
        let mut plans = PLANS.lock().unwrap_or_else(|e| e.into_inner());
        if let Some(plan) = plans.iter().find(|p| p.image == (width, height)) {
            return Arc::clone(plan);
        }
        let plan = Arc::new(CcorrPlan::new(width, height));
        if plans.len() == SHARED_PLANS {
            plans.pop_front();
        }
        plans.push_back(Arc::clone(&plan));
        plan
    }

    /// Plans for `width x height` images.
    pub fn new(width: usize, height: usize) -> Self {
        let (w, h) = Self::fft_size_for(width, height);
        let mut real = RealFftPlanner::<f32>::new();
        let mut complex = FftPlanner::<f32>::new();
        Self {
            image: (width, height),
            w,
            h,
            row_fwd: real.plan_fft_forward(w),
            row_inv: real.plan_fft_inverse(w),
            col_fwd: complex.plan_fft_forward(h),
            col_inv: complex.plan_fft_inverse(h),
            complex_rows: OnceLock::new(),
        }
    }

    /// The complex row transforms, planned on first use.
    fn complex_rows(&self) -> &ComplexRows {
        self.complex_rows.get_or_init(|| {
            let mut planner = FftPlanner::<f32>::new();
            (
                planner.plan_fft_forward(self.w),
                planner.plan_fft_inverse(self.w),
            )
        })
    }

    /// The image size the plan was built for (width, height).
    pub fn image_size(&self) -> (usize, usize) {
        self.image
    }

    /// The padded FFT size (width, height) of a plan for `width x height`
    /// images.
    pub fn fft_size_for(width: usize, height: usize) -> (usize, usize) {
        // Zero-pad to sizes with small prime factors (fast FFTs); padding adds
        // only zeros beyond the image, so valid placements are unchanged.
        (smooth_size(width), smooth_size(height))
    }

    /// Buffers for [`CcorrPlan::spectrum_transposed`] and
    /// [`CcorrPlan::inverse_transposed`], for one correlation.
    fn buffers(&self) -> SpectrumBuffers {
        let zero = Complex::new(0.0f32, 0.0);
        SpectrumBuffers {
            spec: vec![zero; self.h * (self.w / 2 + 1)],
            row: vec![0.0; self.w],
            row_scratch: self.row_fwd.make_scratch_vec(),
            col_scratch: vec![
                zero;
                self.col_fwd
                    .get_inplace_scratch_len()
                    .max(self.col_inv.get_inplace_scratch_len())
            ],
        }
    }

    /// An empty transposed spectrum (`cw` rows of `h`).
    fn transposed_zeros(&self) -> Vec<Complex<f32>> {
        vec![Complex::new(0.0f32, 0.0); self.h * (self.w / 2 + 1)]
    }

    /// `TM_CCORR_NORMED` of `templ` over `image` (which must be of the
    /// plan's size): a `(iw - tw + 1) x (ih - th + 1)` score map, row-major.
    pub fn ccorr_normed(&self, image: &Grid, templ: &Grid) -> Result<Vec<f32>> {
        let (ow, oh) = check(image, templ)?;
        if (image.width, image.height) != self.image {
            return Err(Error::invalid(format!(
                "plan for {} x {} images, got {} x {}",
                self.image.0, self.image.1, image.width, image.height
            )));
        }
        let mut bufs = self.buffers();
        let (mut fi, mut ft) = (self.transposed_zeros(), self.transposed_zeros());
        self.spectrum_transposed(image, &mut fi, &mut bufs);
        self.spectrum_transposed(templ, &mut ft, &mut bufs);
        for (a, b) in fi.iter_mut().zip(&ft) {
            *a *= b.conj();
        }
        let corr = self.inverse_transposed(&mut fi, &mut bufs, oh);
        let scale = 1.0 / (self.w * self.h) as f64;
        let w = self.w;
        Ok(normalised_scores(image, templ, ow, oh, |x, y| {
            f64::from(corr[y * w + x]) * scale
        }))
    }

    /// The first `oh` rows (each `w` long, unscaled) of the inverse
    /// transform of a product spectrum held transposed (`cw` rows of `h`,
    /// as [`CcorrPlan::spectrum_transposed`] leaves it); `spec_t` is
    /// overwritten.
    fn inverse_transposed(
        &self,
        spec_t: &mut [Complex<f32>],
        bufs: &mut SpectrumBuffers,
        oh: usize,
    ) -> Vec<f32> {
        let cw = self.w / 2 + 1;
        self.col_inv
            .process_with_scratch(spec_t, &mut bufs.col_scratch);
        transpose::transpose(spec_t, &mut bufs.spec, self.h, cw);
        self.inverse_rows(&mut bufs.spec, oh)
    }

    /// The inverse row transforms of the first `oh` rows of a spectrum
    /// whose columns are already transformed back: each row `w` real
    /// values, unscaled.
    fn inverse_rows(&self, spec: &mut [Complex<f32>], oh: usize) -> Vec<f32> {
        let cw = self.w / 2 + 1;
        let mut corr = vec![0.0f32; self.w * oh];
        let mut scratch = self.row_inv.make_scratch_vec();
        for r in 0..oh {
            let row = &mut spec[r * cw..(r + 1) * cw];
            // A real row's spectrum is real at DC (and at Nyquist for even
            // lengths); drop the rounding noise there.
            row[0].im = 0.0;
            if self.w.is_multiple_of(2) {
                row[cw - 1].im = 0.0;
            }
            let _ = self.row_inv.process_with_scratch(
                row,
                &mut corr[r * self.w..(r + 1) * self.w],
                &mut scratch,
            );
        }
        corr
    }

    /// The 2-D spectrum of `src` zero-padded to the plan size, left
    /// transposed (`cw` rows of `h`) in `out`: spectra that are only
    /// multiplied and summed need not be transposed back. `spec`, `row`
    /// and the scratch buffers are the caller's, reused across calls.
    fn spectrum_transposed(
        &self,
        src: &Grid,
        out: &mut [Complex<f32>],
        bufs: &mut SpectrumBuffers,
    ) {
        self.spectrum_rows_transposed(
            src.width,
            src.height,
            &mut |r, row| row.copy_from_slice(&src.data[r * src.width..(r + 1) * src.width]),
            out,
            bufs,
        );
    }

    /// [`CcorrPlan::spectrum_transposed`] of a `width x height` source whose
    /// row `r` `fill(r, row)` writes (`row` is `width` long).
    fn spectrum_rows_transposed(
        &self,
        width: usize,
        height: usize,
        fill: &mut dyn FnMut(usize, &mut [f32]),
        out: &mut [Complex<f32>],
        bufs: &mut SpectrumBuffers,
    ) {
        let cw = self.w / 2 + 1;
        for r in 0..height {
            fill(r, &mut bufs.row[..width]);
            bufs.row[width..].iter_mut().for_each(|v| *v = 0.0);
            // Lengths match the plan, so the transform cannot fail.
            let _ = self.row_fwd.process_with_scratch(
                &mut bufs.row,
                &mut bufs.spec[r * cw..(r + 1) * cw],
                &mut bufs.row_scratch,
            );
        }
        // Rows past the source are zero (padding).
        bufs.spec[height * cw..].fill(Complex::new(0.0, 0.0));
        // Columns as rows, so one call runs all `cw` column transforms;
        // cache-blocked (the `transpose` crate, which rustfft uses).
        transpose::transpose(&bufs.spec, out, cw, self.h);
        self.col_fwd
            .process_with_scratch(out, &mut bufs.col_scratch);
    }

    /// The plain (unnormalised) valid cross-correlation of a channel-major
    /// template over a channel-major image of the plan's size, summed over
    /// channels: the same scores as
    /// [`correlate_valid`](super::correlate::correlate_valid), by FFT (one
    /// inverse transform for all channels; two channels per complex
    /// transform, [`CcorrPlan::ccorr_channel_pairs_by_rows`], where there
    /// are several).
    pub fn ccorr_channels(
        &self,
        image: &[f32],
        templ: &[f32],
        t: super::correlate::MapShape,
    ) -> Result<Vec<f32>> {
        let (iw, ih) = self.image;
        if t.channels == 0 || image.len() != t.channels * iw * ih || templ.len() != t.len() {
            return Err(Error::invalid(format!(
                "channel correlation: {} image and {} template values for {} channels of {iw} x {ih} and {} x {}",
                image.len(),
                templ.len(),
                t.channels,
                t.width,
                t.height
            )));
        }
        let (ow, oh) = check(
            &Grid {
                data: &image[..iw * ih],
                width: iw,
                height: ih,
            },
            &Grid {
                data: &templ[..t.width * t.height],
                width: t.width,
                height: t.height,
            },
        )?;
        let plane_t = t.width * t.height;
        if t.channels >= 2 {
            // Two channels per complex transform (see the method).
            return self.ccorr_channel_pairs_by_rows(
                t,
                &channel_pairs(image, iw, ih, t.channels),
                &channel_pairs(templ, t.width, t.height, t.channels),
            );
        }
        Ok(self.ccorr_channel_rows(
            t,
            &|c, r, row| row.copy_from_slice(&image[c * iw * ih + r * iw..][..iw]),
            &|c, r, row| row.copy_from_slice(&templ[c * plane_t + r * t.width..][..t.width]),
            (ow, oh),
        ))
    }

    /// [`CcorrPlan::ccorr_channels`] of channels whose rows the callbacks
    /// write: `image_row(c, r, row)` writes row `r` of the image's channel
    /// `c` (the plan's width long), `templ_row` the template's (`t.width`
    /// long). For maps derived cell by cell from another (census's bit
    /// planes), so that no channel-major copy is made. `t` must fit the plan.
    pub fn ccorr_channels_by_rows(
        &self,
        t: super::correlate::MapShape,
        image_row: &(dyn Fn(usize, usize, &mut [f32]) + Sync),
        templ_row: &(dyn Fn(usize, usize, &mut [f32]) + Sync),
    ) -> Result<Vec<f32>> {
        let placements = self.row_template_placements(t)?;
        Ok(self.ccorr_channel_rows(t, image_row, templ_row, placements))
    }

    /// The same sums as [`CcorrPlan::ccorr_channels_by_rows`] (within f32
    /// rounding), by complex transforms of channel pairs: channels `2p`
    /// and `2p + 1` are the real and imaginary parts of one complex map on
    /// each side, and the real part of the two maps' correlation (the
    /// template's conjugated) is the sum of the two channels' correlations.
    /// So `c` channels take `ceil(c / 2)` complex transforms a side and no
    /// spectrum is split. A complex transform costs about two real ones,
    /// but the rows go through rustfft's batched transforms without
    /// realfft's per-row pre- and post-processing, which was the largest
    /// single cost of census's sums (13 % of a census evaluation in `perf`).
    ///
    /// `image_pair(p, r, row)` writes row `r` of the image's pair `p`, channel
    /// `2p` as the real parts and `2p + 1` as the imaginary ones (zero past
    /// the last channel), the plan's width long; `templ_pair` the
    /// template's, `t.width` long. The callers write each pair straight from
    /// their own data (census: two bits of each code at once).
    pub fn ccorr_channel_pairs_by_rows(
        &self,
        t: super::correlate::MapShape,
        image_pair: &PairRows,
        templ_pair: &PairRows,
    ) -> Result<Vec<f32>> {
        let (ow, oh) = self.row_template_placements(t)?;
        let (iw, ih) = self.image;
        let (fwd, inv) = self.complex_rows();
        let (w, h) = (self.w, self.h);
        let zero = Complex::new(0.0f32, 0.0);
        let mut scratch = vec![
            zero;
            [
                fwd.get_inplace_scratch_len(),
                inv.get_inplace_scratch_len(),
                self.col_fwd.get_inplace_scratch_len(),
                self.col_inv.get_inplace_scratch_len()
            ]
            .into_iter()
            .max()
            .unwrap_or(0)
        ];
        let mut rows = vec![zero; w * h];
        // The 2-D spectrum of pair `p` of a `width x height` source, left
        // transposed (`w` rows of `h`) in `out`.
        let mut spectrum =
            |p: usize, width: usize, height: usize, fill: &PairRows, out: &mut [Complex<f32>]| {
                for r in 0..height {
                    let row = &mut rows[r * w..(r + 1) * w];
                    fill(p, r, &mut row[..width]);
                    row[width..].fill(zero);
                }
                // Rows past the source are zero, and so are their transforms.
                rows[height * w..].fill(zero);
                fwd.process_with_scratch(&mut rows[..height * w], &mut scratch);
                transpose::transpose(&rows, out, w, h);
                self.col_fwd.process_with_scratch(out, &mut scratch);
            };
        let mut acc = vec![zero; w * h];
        let (mut fi, mut ft) = (vec![zero; w * h], vec![zero; w * h]);
        for p in 0..t.channels.div_ceil(2) {
            spectrum(p, iw, ih, image_pair, &mut fi);
            spectrum(p, t.width, t.height, templ_pair, &mut ft);
            add_product_conj(&mut acc, &fi, &ft);
        }
        self.col_inv.process_with_scratch(&mut acc, &mut scratch);
        transpose::transpose(&acc, &mut rows, h, w);
        inv.process_with_scratch(&mut rows[..oh * w], &mut scratch);
        let scale = 1.0 / (w * h) as f32;
        let mut out = vec![0.0f32; ow * oh];
        for (o, row) in out.chunks_mut(ow).zip(rows.chunks(w)) {
            for (v, z) in o.iter_mut().zip(row) {
                *v = z.re * scale;
            }
        }
        Ok(out)
    }

    /// Checks that a template of shape `t` fits the plan's image and gives
    /// the valid placements (width, height).
    fn row_template_placements(&self, t: super::correlate::MapShape) -> Result<(usize, usize)> {
        let (iw, ih) = self.image;
        if t.channels == 0 || t.is_empty() || t.width > iw || t.height > ih {
            return Err(Error::invalid(format!(
                "channel correlation: template {} x {} x {} does not fit image {iw} x {ih}",
                t.channels, t.width, t.height
            )));
        }
        Ok((iw - t.width + 1, ih - t.height + 1))
    }

    /// The body of the two channel correlations, for checked shapes.
    fn ccorr_channel_rows(
        &self,
        t: super::correlate::MapShape,
        image_row: &dyn Fn(usize, usize, &mut [f32]),
        templ_row: &dyn Fn(usize, usize, &mut [f32]),
        (ow, oh): (usize, usize),
    ) -> Vec<f32> {
        let (iw, ih) = self.image;
        let mut acc = self.transposed_zeros();
        let (mut fi, mut ft) = (self.transposed_zeros(), self.transposed_zeros());
        let mut bufs = self.buffers();
        for c in 0..t.channels {
            self.spectrum_rows_transposed(
                iw,
                ih,
                &mut |r, row| image_row(c, r, row),
                &mut fi,
                &mut bufs,
            );
            self.spectrum_rows_transposed(
                t.width,
                t.height,
                &mut |r, row| templ_row(c, r, row),
                &mut ft,
                &mut bufs,
            );
            add_product_conj(&mut acc, &fi, &ft);
        }
        let mut out = vec![0.0f32; ow * oh];
        self.inverse_crop(&mut acc, &mut bufs, ow, oh, &mut out);
        out
    }

    /// The spectra of a channel-major template and image (of the plan's
    /// size), kept so that the valid correlation summed over channels and
    /// both of its adjoints come from one set of forward transforms:
    /// [`ChannelSpectra::scores`] gives what
    /// [`correlate_valid`](super::correlate::correlate_valid) gives, and the
    /// gradients those of
    /// [`correlate_grad_template`](super::correlate::correlate_grad_template)
    /// and [`correlate_grad_image`](super::correlate::correlate_grad_image),
    /// within f32 rounding. Training the dense matcher uses it: a pair costs
    /// about 70 transforms instead of three direct sums over every placement.
    pub fn channel_spectra(
        &self,
        image: &[f32],
        templ: &[f32],
        t: super::correlate::MapShape,
    ) -> Result<ChannelSpectra<'_>> {
        let (iw, ih) = self.image;
        let g = super::correlate::MapShape {
            channels: t.channels,
            height: ih,
            width: iw,
        };
        if t.channels == 0
            || image.len() != g.len()
            || templ.len() != t.len()
            || t.width > iw
            || t.height > ih
            || t.is_empty()
        {
            return Err(Error::invalid(format!(
                "channel spectra: {} image and {} template values for {} channels of {iw} x {ih} and {} x {}",
                image.len(),
                templ.len(),
                t.channels,
                t.width,
                t.height
            )));
        }
        let n = self.h * (self.w / 2 + 1);
        let mut bufs = self.buffers();
        let mut spectra = |data: &[f32], width: usize, height: usize| {
            let mut out = vec![Complex::new(0.0f32, 0.0); t.channels * n];
            for (c, o) in out.chunks_mut(n).enumerate() {
                let grid = Grid {
                    data: &data[c * width * height..(c + 1) * width * height],
                    width,
                    height,
                };
                self.spectrum_transposed(&grid, o, &mut bufs);
            }
            out
        };
        let image = spectra(image, iw, ih);
        let templ = spectra(templ, t.width, t.height);
        Ok(ChannelSpectra {
            plan: self,
            t,
            g,
            image,
            templ,
        })
    }

    /// The top-left `width x height` values of the inverse transform of a
    /// product spectrum held transposed, scaled: one channel of a result.
    fn inverse_crop(
        &self,
        spec_t: &mut [Complex<f32>],
        bufs: &mut SpectrumBuffers,
        width: usize,
        height: usize,
        out: &mut [f32],
    ) {
        let corr = self.inverse_transposed(spec_t, bufs, height);
        let scale = 1.0 / (self.w * self.h) as f32;
        for (y, row) in out.chunks_mut(width).enumerate().take(height) {
            for (o, v) in row.iter_mut().zip(&corr[y * self.w..y * self.w + width]) {
                *o = v * scale;
            }
        }
    }
}

/// Forward spectra of a template and an image, one per channel, from
/// [`CcorrPlan::channel_spectra`].
pub struct ChannelSpectra<'p> {
    plan: &'p CcorrPlan,
    t: super::correlate::MapShape,
    g: super::correlate::MapShape,
    /// Each channel's transposed spectrum, one after the other.
    image: Vec<Complex<f32>>,
    templ: Vec<Complex<f32>>,
}

impl std::fmt::Debug for ChannelSpectra<'_> {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("ChannelSpectra")
            .field("template", &self.t)
            .field("image", &self.g)
            .finish()
    }
}

impl ChannelSpectra<'_> {
    /// Placements per side (u, v).
    fn placements(&self) -> (usize, usize) {
        (
            self.g.width - self.t.width + 1,
            self.g.height - self.t.height + 1,
        )
    }

    fn spectrum_len(&self) -> usize {
        self.plan.h * (self.plan.w / 2 + 1)
    }

    /// The valid correlation summed over channels:
    /// `(gh - th + 1) x (gw - tw + 1)` scores, row-major.
    pub fn scores(&self) -> Vec<f32> {
        let n = self.spectrum_len();
        let mut acc = vec![Complex::new(0.0f32, 0.0); n];
        for (x, y) in self.image.chunks(n).zip(self.templ.chunks(n)) {
            add_product_conj(&mut acc, x, y);
        }
        let (ow, oh) = self.placements();
        let mut out = vec![0.0f32; ow * oh];
        let mut bufs = self.plan.buffers();
        self.plan
            .inverse_crop(&mut acc, &mut bufs, ow, oh, &mut out);
        out
    }

    /// The spectrum of a gradient with respect to every score.
    fn grad_spectrum(&self, grad: &[f32], bufs: &mut SpectrumBuffers) -> Result<Vec<Complex<f32>>> {
        let (ow, oh) = self.placements();
        if grad.len() != ow * oh {
            return Err(Error::invalid("correlation gradient: shapes do not agree"));
        }
        let mut d = self.plan.transposed_zeros();
        let grid = Grid {
            data: grad,
            width: ow,
            height: oh,
        };
        self.plan.spectrum_transposed(&grid, &mut d, bufs);
        Ok(d)
    }

    /// Both gradients of a loss, given `grad` (its gradient with respect to
    /// every score): with respect to the template (`C x th x tw`) and to the
    /// image (`C x gh x gw`). The template's is the correlation of the
    /// gradient over each image channel, the image's the full convolution of
    /// the gradient with each template channel; the plan's size holds both
    /// without wrapping.
    pub fn gradients(&self, grad: &[f32]) -> Result<(Vec<f32>, Vec<f32>)> {
        let mut bufs = self.plan.buffers();
        let d = self.grad_spectrum(grad, &mut bufs)?;
        let n = self.spectrum_len();
        let (t, g) = (self.t, self.g);
        let mut grad_t = vec![0.0f32; t.len()];
        let mut grad_g = vec![0.0f32; g.len()];
        let mut prod = vec![Complex::new(0.0f32, 0.0); n];
        let plane_t = t.width * t.height;
        let plane_g = g.width * g.height;
        for c in 0..t.channels {
            let (ic, tc) = (
                &self.image[c * n..(c + 1) * n],
                &self.templ[c * n..(c + 1) * n],
            );
            for ((p, x), y) in prod.iter_mut().zip(ic).zip(&d) {
                *p = x * y.conj();
            }
            let out = &mut grad_t[c * plane_t..(c + 1) * plane_t];
            self.plan
                .inverse_crop(&mut prod, &mut bufs, t.width, t.height, out);
            for ((p, x), y) in prod.iter_mut().zip(tc).zip(&d) {
                *p = x * y;
            }
            let out = &mut grad_g[c * plane_g..(c + 1) * plane_g];
            self.plan
                .inverse_crop(&mut prod, &mut bufs, g.width, g.height, out);
        }
        Ok((grad_t, grad_g))
    }
}

/// `TM_CCORR_NORMED` of `templ` over `image` by FFT: a
/// `(iw - tw + 1) x (ih - th + 1)` score map, row-major, with the plan
/// for the image's size ([`CcorrPlan::shared`]).
pub fn ccorr_normed(image: &Grid, templ: &Grid) -> Result<Vec<f32>> {
    check(image, templ)?;
    CcorrPlan::shared(image.width, image.height).ccorr_normed(image, templ)
}

/// Divides each placement's correlation `numerator(x, y)` by the energies.
fn normalised_scores(
    image: &Grid,
    templ: &Grid,
    ow: usize,
    oh: usize,
    numerator: impl Fn(usize, usize) -> f64,
) -> Vec<f32> {
    let templ_energy: f64 = templ
        .data
        .iter()
        .map(|&v| f64::from(v) * f64::from(v))
        .sum();
    let energy = window_energy(image, templ.width, templ.height, ow, oh);
    // "No energy" is relative: the integral image's differences carry
    // rounding of the order of the whole image's energy, so a window (off
    // the map, on filled no-data) with a millionth of the strongest one's
    // energy is treated as empty rather than divided by noise.
    let floor = 1e-6 * energy.iter().copied().fold(0.0f64, f64::max);
    let mut out = vec![0.0f32; ow * oh];
    for y in 0..oh {
        for x in 0..ow {
            out[y * ow + x] = normalise(numerator(x, y), energy[y * ow + x], templ_energy, floor);
        }
    }
    out
}

/// `TM_CCORR_NORMED` summed directly: the reference for [`ccorr_normed`].
pub fn ccorr_normed_direct(image: &Grid, templ: &Grid) -> Result<Vec<f32>> {
    let (ow, oh) = check(image, templ)?;
    Ok(normalised_scores(image, templ, ow, oh, |x, y| {
        (0..templ.height)
            .map(|r| {
                let irow = &image.data[(y + r) * image.width + x..][..templ.width];
                let trow = &templ.data[r * templ.width..][..templ.width];
                irow.iter()
                    .zip(trow)
                    .map(|(a, b)| f64::from(*a) * f64::from(*b))
                    .sum::<f64>()
            })
            .sum()
    }))
}

/// GA SLAM's score map: the local map (at the global map's resolution)
/// correlated against the global map at every cell of a `window_m` square
/// around `prior`, one candidate per global cell.
pub fn ncc_score_map(
    local: &Raster,
    global: &Raster,
    prior: (f64, f64),
    window_m: f64,
) -> Result<ScoreMap> {
    let (size, region) = search_region(local, global, prior, window_m, 0)?;
    let (lw, lh) = (local.width(), local.height());
    let image = gradient_zero_nan(&region)?;
    let templ = gradient_zero_nan(local)?;
    let scores = ccorr_normed(
        &Grid {
            data: &image,
            width: region.width(),
            height: region.height(),
        },
        &Grid {
            data: &templ,
            width: lw,
            height: lh,
        },
    )?;
    Ok(ScoreMap {
        size,
        step_m: global.resolution_m(),
        prior,
        scores,
    })
}

/// GA SLAM's matcher: NCC of Sobel gradient magnitudes, by FFT.
#[derive(Debug, Clone, Copy, Default)]
pub struct NccMatcher;

impl Matcher for NccMatcher {
    fn name(&self) -> &str {
        "ncc"
    }
    fn score_range(&self) -> (f32, f32) {
        (-1.0, 1.0)
    }
    fn score_map(
        &self,
        local: &Raster,
        global: &Raster,
        prior: (f64, f64),
        window_m: f64,
    ) -> Result<ScoreMap> {
        ncc_score_map(local, global, prior, window_m)
    }

    /// The scores of one-cell score maps at each point, as the default
    /// gives them, with the local map's gradients and the FFT plan made
    /// once instead of at every point, and the points scored in parallel.
    fn score_points(
        &self,
        local: &Raster,
        global: &Raster,
        points: &[(f64, f64)],
    ) -> Result<Vec<f32>> {
        let (lw, lh) = (local.width(), local.height());
        let templ = gradient_zero_nan(local)?;
        let templ = Grid {
            data: &templ,
            width: lw,
            height: lh,
        };
        let plan = CcorrPlan::shared(lw, lh);
        score_point_regions(local, global, points, |region| {
            let image = gradient_zero_nan(region)?;
            let image = Grid {
                data: &image,
                width: lw,
                height: lh,
            };
            Ok(plan.ccorr_normed(&image, &templ)?[0])
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn pseudo_random(n: usize, seed: u32) -> Vec<f32> {
        let mut s = seed.wrapping_mul(2654435761).wrapping_add(1);
        (0..n)
            .map(|_| {
                s ^= s << 13;
                s ^= s >> 17;
                s ^= s << 5;
                (s % 1000) as f32 / 100.0
            })
            .collect()
    }

    #[test]
    fn fft_equals_direct_sum() {
        let img = pseudo_random(37 * 29, 1);
        let tpl = pseudo_random(11 * 8, 2);
        let (i, t) = (
            Grid {
                data: &img,
                width: 37,
                height: 29,
            },
            Grid {
                data: &tpl,
                width: 11,
                height: 8,
            },
        );
        let a = ccorr_normed(&i, &t).unwrap();
        let b = ccorr_normed_direct(&i, &t).unwrap();
        assert_eq!(a.len(), 27 * 22);
        let worst = a
            .iter()
            .zip(&b)
            .map(|(x, y)| (x - y).abs())
            .fold(0.0f32, f32::max);
        assert!(worst < 1e-4, "{worst}");
        // Odd FFT lengths (27 x 25 is already smooth), and a reused plan.
        let img = pseudo_random(27 * 25, 3);
        let i = Grid {
            data: &img,
            width: 27,
            height: 25,
        };
        let plan = CcorrPlan::new(27, 25);
        for _ in 0..2 {
            let a = plan.ccorr_normed(&i, &t).unwrap();
            let b = ccorr_normed_direct(&i, &t).unwrap();
            let worst = a
                .iter()
                .zip(&b)
                .map(|(x, y)| (x - y).abs())
                .fold(0.0f32, f32::max);
            assert!(worst < 1e-4, "odd sizes: {worst}");
        }
        assert!(
            plan.ccorr_normed(
                &Grid {
                    data: &img[..26 * 25],
                    width: 26,
                    height: 25
                },
                &t
            )
            .is_err()
        );
    }

    #[test]
    fn smooth_sizes() {
        assert_eq!(smooth_size(179), 192);
        assert_eq!(smooth_size(193), 216);
        assert_eq!(smooth_size(230), 256);
        assert_eq!(smooth_size(1), 4);
    }

    #[test]
    fn a_shared_plan_is_the_plan_of_its_size_and_scores_as_a_new_one() {
        let img = pseudo_random(41 * 33, 5);
        let tpl = pseudo_random(9 * 7, 6);
        let (i, t) = (
            Grid {
                data: &img,
                width: 41,
                height: 33,
            },
            Grid {
                data: &tpl,
                width: 9,
                height: 7,
            },
        );
        let want = CcorrPlan::new(41, 33).ccorr_normed(&i, &t).unwrap();
        // More sizes than are kept, then this one again: made anew if it
        // was dropped, the same scores either way.
        for round in 0..2 {
            let plan = CcorrPlan::shared(41, 33);
            assert_eq!(plan.image_size(), (41, 33));
            assert_eq!(plan.ccorr_normed(&i, &t).unwrap(), want, "round {round}");
            for k in 0..SHARED_PLANS + 1 {
                assert_eq!(CcorrPlan::shared(12 + k, 10).image_size(), (12 + k, 10));
            }
        }
        // A plan of another size refuses this image.
        assert!(CcorrPlan::shared(40, 33).ccorr_normed(&i, &t).is_err());
    }

    #[test]
    fn the_true_placement_scores_one() {
        let img = pseudo_random(40 * 40, 7);
        let (tx, ty) = (13usize, 21usize);
        let tpl: Vec<f32> = (0..10)
            .flat_map(|r| (0..12).map(move |c| (r, c)))
            .map(|(r, c)| img[(ty + r) * 40 + tx + c])
            .collect();
        let i = Grid {
            data: &img,
            width: 40,
            height: 40,
        };
        let t = Grid {
            data: &tpl,
            width: 12,
            height: 10,
        };
        let s = ccorr_normed(&i, &t).unwrap();
        let ow = 40 - 12 + 1;
        let best = s
            .iter()
            .enumerate()
            .max_by(|a, b| a.1.total_cmp(b.1))
            .unwrap();
        assert_eq!((best.0 % ow, best.0 / ow), (tx, ty));
        assert!((best.1 - 1.0).abs() < 1e-4);
        // Zero windows score 0, as in OpenCV; a template larger than the image is an error.
        let zeros = vec![0.0f32; 400];
        let z = ccorr_normed(
            &Grid {
                data: &zeros,
                width: 20,
                height: 20,
            },
            &t,
        )
        .unwrap();
        assert!(z.iter().all(|&v| v == 0.0));
        assert!(ccorr_normed(&t, &i).is_err());
    }
}
