//! Multi-channel cross-correlation of a descriptor map over a larger one,
//! and its two adjoints: the score map of the learned dense matcher and the
//! gradients that train it.
//!
//! Channel-major (`[c][row][col]`) maps. For a template `t` (`C x th x tw`)
//! and an image `g` (`C x gh x gw`) the valid correlation is
//!
//! `s[v][u] = sum_c sum_j sum_i t[c][j][i] * g[c][j + v][i + u]`
//!
//! over the `(gh - th + 1) x (gw - tw + 1)` placements fully inside `g`.
//! [`correlate_valid`] computes it directly, [`correlate_grad_template`] and
//! [`correlate_grad_image`] give the gradient of a loss with respect to the
//! template and the image from its gradient with respect to `s`. Every loop
//! is an axpy over contiguous rows (`out[..] += a * row[..]`), which the
//! compiler vectorises without reordering a floating-point sum, so results
//! do not depend on the CPU. They are the reference: the onboard matcher
//! correlates its 100 x 100 m windows by FFT
//! ([`super::ncc::CcorrPlan::ccorr_channels`]), training computes the scores
//! and both adjoints from one set of spectra
//! ([`super::ncc::CcorrPlan::channel_spectra`]), and tests check that each
//! agrees with these.
//!
//! Written here because no crate offers a multi-channel valid correlation
//! with its adjoints; the FFT path reuses `realfft`/`rustfft` through the
//! NCC plan.

use crate::error::{Error, Result};

/// The shape of a channel-major map: channels, rows, columns.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct MapShape {
    /// Channels.
    pub channels: usize,
    /// Rows.
    pub height: usize,
    /// Columns.
    pub width: usize,
}

impl MapShape {
    /// Values in a map of this shape.
    pub fn len(&self) -> usize {
        self.channels * self.height * self.width
    }

    /// True for a map without values.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }
}

/// Checks a template and image pair; returns the placements per side (u, v).
fn placements(t: MapShape, g: MapShape, tv: usize, gv: usize) -> Result<(usize, usize)> {
    if tv != t.len() || gv != g.len() {
        return Err(Error::invalid(
            "correlation: a map's size does not match its shape",
        ));
    }
    if t.channels != g.channels || t.width > g.width || t.height > g.height || t.is_empty() {
        return Err(Error::invalid(format!(
            "correlation: template {}x{}x{} does not fit image {}x{}x{}",
            t.channels, t.height, t.width, g.channels, g.height, g.width
        )));
    }
    Ok((g.width - t.width + 1, g.height - t.height + 1))
}

#[inline]
fn axpy(out: &mut [f32], a: f32, x: &[f32]) {
    for (o, &v) in out.iter_mut().zip(x) {
        *o += a * v;
    }
}

/// The valid correlation of `templ` over `image`, summed over channels:
/// `(gh - th + 1) x (gw - tw + 1)` scores, row-major.
pub fn correlate_valid(templ: &[f32], t: MapShape, image: &[f32], g: MapShape) -> Result<Vec<f32>> {
    let (ow, oh) = placements(t, g, templ.len(), image.len())?;
    let mut out = vec![0.0f32; ow * oh];
    // For each template value, add its row of the image into every
    // placement row it touches.
    for c in 0..t.channels {
        let tc = &templ[c * t.height * t.width..(c + 1) * t.height * t.width];
        let gc = &image[c * g.height * g.width..(c + 1) * g.height * g.width];
        for v in 0..oh {
            let orow = &mut out[v * ow..(v + 1) * ow];
            for j in 0..t.height {
                let grow = &gc[(j + v) * g.width..(j + v + 1) * g.width];
                for (i, &a) in tc[j * t.width..(j + 1) * t.width].iter().enumerate() {
                    if a != 0.0 {
                        axpy(orow, a, &grow[i..i + ow]);
                    }
                }
            }
        }
    }
    Ok(out)
}

/// The gradient with respect to the template, given `grad` (the gradient
/// with respect to every score of [`correlate_valid`]): `C x th x tw`.
pub fn correlate_grad_template(
    grad: &[f32],
    image: &[f32],
    g: MapShape,
    t: MapShape,
) -> Result<Vec<f32>> {
    let (ow, oh) = placements(t, g, t.len(), image.len())?;
    if grad.len() != ow * oh {
        return Err(Error::invalid("correlation gradient: shapes do not agree"));
    }
    let mut out = vec![0.0f32; t.len()];
    for c in 0..t.channels {
        let gc = &image[c * g.height * g.width..(c + 1) * g.height * g.width];
        let oc = &mut out[c * t.height * t.width..(c + 1) * t.height * t.width];
        for j in 0..t.height {
            let orow = &mut oc[j * t.width..(j + 1) * t.width];
            for v in 0..oh {
                let grow = &gc[(j + v) * g.width..(j + v + 1) * g.width];
                for (u, &a) in grad[v * ow..(v + 1) * ow].iter().enumerate() {
                    if a != 0.0 {
                        axpy(orow, a, &grow[u..u + t.width]);
                    }
                }
            }
        }
    }
    Ok(out)
}

/// The gradient with respect to the image, given `grad` (the gradient with
/// respect to every score of [`correlate_valid`]): `C x gh x gw`.
pub fn correlate_grad_image(
    grad: &[f32],
    templ: &[f32],
    t: MapShape,
    g: MapShape,
) -> Result<Vec<f32>> {
    let (ow, oh) = placements(t, g, templ.len(), g.len())?;
    if grad.len() != ow * oh {
        return Err(Error::invalid("correlation gradient: shapes do not agree"));
    }
    let mut out = vec![0.0f32; g.len()];
    for c in 0..t.channels {
        let tc = &templ[c * t.height * t.width..(c + 1) * t.height * t.width];
        let oc = &mut out[c * g.height * g.width..(c + 1) * g.height * g.width];
        for v in 0..oh {
            for j in 0..t.height {
                let trow = &tc[j * t.width..(j + 1) * t.width];
                let orow = &mut oc[(j + v) * g.width..(j + v + 1) * g.width];
                for (u, &a) in grad[v * ow..(v + 1) * ow].iter().enumerate() {
                    if a != 0.0 {
                        axpy(&mut orow[u..u + t.width], a, trow);
                    }
                }
            }
        }
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{RngExt, SeedableRng};

    fn random(n: usize, seed: u64) -> Vec<f32> {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
        (0..n).map(|_| rng.random_range(-1.0f32..1.0)).collect()
    }

    #[test]
    fn direct_correlation_matches_its_definition() {
        let t = MapShape {
            channels: 2,
            height: 3,
            width: 4,
        };
        let g = MapShape {
            channels: 2,
            height: 6,
            width: 7,
        };
        let (tv, gv) = (random(t.len(), 1), random(g.len(), 2));
        let s = correlate_valid(&tv, t, &gv, g).unwrap();
        assert_eq!(s.len(), 4 * 4);
        for v in 0..4 {
            for u in 0..4 {
                let mut want = 0.0f64;
                for c in 0..2 {
                    for j in 0..3 {
                        for i in 0..4 {
                            want += f64::from(tv[c * 12 + j * 4 + i])
                                * f64::from(gv[c * 42 + (j + v) * 7 + i + u]);
                        }
                    }
                }
                assert!((f64::from(s[v * 4 + u]) - want).abs() < 1e-4);
            }
        }
        let wrong = MapShape { channels: 3, ..t };
        assert!(correlate_valid(&random(wrong.len(), 3), wrong, &gv, g).is_err());
    }

    /// Row `r` of channels `2p` (real) and `2p + 1` (imaginary, 0 past the
    /// last) of a channel-major map.
    fn pair_row(
        v: &[f32],
        s: MapShape,
        p: usize,
        r: usize,
        row: &mut [rustfft::num_complex::Complex<f32>],
    ) {
        let at = |c: usize, x: usize| {
            if c < s.channels {
                v[(c * s.height + r) * s.width + x]
            } else {
                0.0
            }
        };
        for (x, z) in row.iter_mut().enumerate() {
            *z = rustfft::num_complex::Complex::new(at(2 * p, x), at(2 * p + 1, x));
        }
    }

    #[test]
    fn the_fft_path_gives_the_direct_scores() {
        let t = MapShape {
            channels: 3,
            height: 7,
            width: 6,
        };
        let g = MapShape {
            channels: 3,
            height: 19,
            width: 23,
        };
        let (tv, gv) = (random(t.len(), 7), random(g.len(), 8));
        let direct = correlate_valid(&tv, t, &gv, g).unwrap();
        let plan = crate::matching::ncc::CcorrPlan::new(g.width, g.height);
        let fft = plan.ccorr_channels(&gv, &tv, t).unwrap();
        assert_eq!(fft.len(), direct.len());
        for (a, b) in fft.iter().zip(&direct) {
            assert!((a - b).abs() < 1e-3, "{a} {b}");
        }
        assert!(plan.ccorr_channels(&gv[1..], &tv, t).is_err());
        // Channels in complex pairs, by rows: the same sums, for an odd
        // count (the last pair's imaginary part empty) and an even one.
        for channels in [3, 4] {
            let t = MapShape { channels, ..t };
            let g = MapShape { channels, ..g };
            let (tv, gv) = (random(t.len(), 10), random(g.len(), 11));
            let direct = correlate_valid(&tv, t, &gv, g).unwrap();
            let paired = plan
                .ccorr_channel_pairs_by_rows(
                    t,
                    &|p, r, row| pair_row(&gv, g, p, r, row),
                    &|p, r, row| pair_row(&tv, t, p, r, row),
                )
                .unwrap();
            assert_eq!(paired.len(), direct.len());
            for (a, b) in paired.iter().zip(&direct) {
                assert!((a - b).abs() < 1e-3, "{channels} channels: {a} {b}");
            }
        }
        let too_wide = MapShape { width: 24, ..t };
        assert!(
            plan.ccorr_channel_pairs_by_rows(too_wide, &|_, _, _| (), &|_, _, _| ())
                .is_err()
        );
        // The library's own pair rows for channel-major maps read the same.
        let mut a = vec![rustfft::num_complex::Complex::new(0.0f32, 0.0); g.width];
        let mut b = a.clone();
        for p in 0..2 {
            crate::matching::ncc::channel_pairs(&gv, g.width, g.height, 3)(p, 4, &mut a);
            pair_row(&gv, g, p, 4, &mut b);
            assert_eq!(a, b);
        }
        // The kept spectra give the same scores and both adjoints.
        let spectra = plan.channel_spectra(&gv, &tv, t).unwrap();
        let close = |a: &[f32], b: &[f32], what: &str| {
            assert_eq!(a.len(), b.len(), "{what}");
            let scale = b.iter().fold(1.0f32, |m, v| m.max(v.abs()));
            for (x, y) in a.iter().zip(b) {
                assert!((x - y).abs() < 1e-5 * scale, "{what}: {x} {y}");
            }
        };
        close(&spectra.scores(), &direct, "scores");
        let grad = random(direct.len(), 9);
        let (gt, gg) = spectra.gradients(&grad).unwrap();
        close(
            &gt,
            &correlate_grad_template(&grad, &gv, g, t).unwrap(),
            "template",
        );
        close(
            &gg,
            &correlate_grad_image(&grad, &tv, t, g).unwrap(),
            "image",
        );
        assert!(spectra.gradients(&grad[1..]).is_err());
        assert!(plan.channel_spectra(&gv, &tv[1..], t).is_err());
        // An image of another size than the plan's.
        assert!(plan.channel_spectra(&gv[..g.len() - 1], &tv, t).is_err());
    }

    #[test]
    fn adjoints_are_the_transposes_of_the_correlation() {
        // <grad, corr(t, g)> = <grad_t(grad, g), t> = <grad_g(grad, t), g>.
        let t = MapShape {
            channels: 3,
            height: 5,
            width: 4,
        };
        let g = MapShape {
            channels: 3,
            height: 9,
            width: 11,
        };
        let (tv, gv) = (random(t.len(), 4), random(g.len(), 5));
        let s = correlate_valid(&tv, t, &gv, g).unwrap();
        let grad = random(s.len(), 6);
        let dot =
            |a: &[f32], b: &[f32]| a.iter().zip(b).map(|(x, y)| f64::from(x * y)).sum::<f64>();
        let lhs = dot(&grad, &s);
        let gt = correlate_grad_template(&grad, &gv, g, t).unwrap();
        let gg = correlate_grad_image(&grad, &tv, t, g).unwrap();
        assert!((dot(&gt, &tv) - lhs).abs() < 1e-3 * lhs.abs().max(1.0));
        assert!((dot(&gg, &gv) - lhs).abs() < 1e-3 * lhs.abs().max(1.0));
    }
}
