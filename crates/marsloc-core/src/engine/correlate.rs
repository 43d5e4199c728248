//! The correlation comparison of two feature maps (`comparison =
//! "correlation"`, [`crate::netconfig::Comparison::Correlation`]): the mean
//! product of the overlapping cells at every offset up to half the side, a
//! softmax over the offsets, and the expected offset length in metres; the
//! same sums as the burn network's grouped convolution.
//!
//! Why not [`crate::matching::correlate::correlate_valid`] over the global
//! map with a zero border, as this module first did: a search compares
//! every candidate of its window, and that correlation adds rows of the
//! offsets' width (11 values for the shipped network) one template value
//! at a time, 133 us a candidate. With both maps laid out cell by cell
//! (each cell's channels together), the overlap of one row at one offset is
//! one contiguous run in each map, so each offset's sum is a few vector dot
//! products ([`offset_sums`]).

use crate::simd::multiversion;

/// The offsets compared along each axis for maps of `side` cells:
/// `-radius..=radius`, half the side, so at least half of each map's
/// rows or columns overlap.
pub fn radius(side: usize) -> usize {
    side / 2
}

/// For maps of `side` x `side` cells, each compared offset `(dy, dx)`,
/// row-major over `-r..=r` x `-r..=r` with `r = radius(side)`: one over the
/// number of cells that overlap there, and the offset's length in cells.
/// One home for both the engine and the burn network.
pub fn offsets(side: usize) -> Vec<(f32, f32)> {
    let r = radius(side);
    let k = 2 * r + 1;
    (0..k * k)
        .map(|i| {
            let (dy, dx) = ((i / k).abs_diff(r), (i % k).abs_diff(r));
            (
                1.0 / ((side - dy) * (side - dx)) as f32,
                (dy as f32).hypot(dx as f32),
            )
        })
        .collect()
}

/// The comparison's geometry and its two learned scalars.
#[derive(Debug, Clone)]
pub struct Correlation {
    side: usize,
    channels: usize,
    sharpness: f32,
    metres_per_cell: f32,
    /// [`offsets`] of `side`, computed once: every candidate of a search
    /// is one comparison.
    offsets: Vec<(f32, f32)>,
}

impl Correlation {
    /// From `correlation.log_scales` (`[ln sharpness, ln metres per cell]`)
    /// for maps of `side` x `side` cells of `channels` channels.
    pub fn new(side: usize, channels: usize, log_scales: &[f32]) -> Self {
        Self {
            side,
            channels,
            sharpness: log_scales[0].exp(),
            metres_per_cell: log_scales[1].exp(),
            offsets: offsets(side),
        }
    }

    /// Offsets compared along each axis: `-radius..=radius` cells.
    pub fn radius(&self) -> usize {
        radius(self.side)
    }

    /// The length of each map's embedding: `channels * side * side`.
    fn map_len(&self) -> usize {
        self.channels * self.side * self.side
    }

    /// Mean products of the overlapping cells at each offset `(dy, dx)`,
    /// row-major over `-r..=r` x `-r..=r`, the global map moved by the
    /// offset: the softmax's inputs before the sharpness. Both maps are
    /// channel-major (burn's flattening), `channels * side * side` values
    /// each.
    pub fn scores(&self, local: &[f32], global: &[f32]) -> Vec<f32> {
        self.scores_laid_out(&self.lay_out(local), global)
    }

    /// A local map laid out as [`Self::distance_laid_out`] takes it, once
    /// for all the candidates it is compared with.
    pub fn lay_out(&self, local: &[f32]) -> Vec<f32> {
        assert!(local.len() == self.map_len());
        cell_major(local, self.channels)
    }

    /// [`Self::scores`] of a local map laid out by [`Self::lay_out`].
    fn scores_laid_out(&self, local: &[f32], global: &[f32]) -> Vec<f32> {
        let (n, c) = (self.side, self.channels);
        assert!(local.len() == self.map_len() && global.len() == self.map_len());
        let global = cell_major(global, c);
        let mut s = vec![0.0f32; self.offsets.len()];
        offset_sums(local, &global, (n, c, self.radius()), &mut s);
        for (v, &(per_cell, _)) in s.iter_mut().zip(&self.offsets) {
            *v *= per_cell;
        }
        s
    }

    /// The predicted distance, metres, between two flattened feature maps.
    pub fn distance(&self, local: &[f32], global: &[f32]) -> f32 {
        self.distance_laid_out(&self.lay_out(local), global)
    }

    /// [`Self::distance`] of a local map laid out by [`Self::lay_out`]: a
    /// search compares one local map with every candidate of its window.
    pub fn distance_laid_out(&self, local: &[f32], global: &[f32]) -> f32 {
        let s = self.scores_laid_out(local, global);
        let max = s.iter().copied().fold(f32::NEG_INFINITY, f32::max);
        let (mut z, mut acc) = (0.0f64, 0.0f64);
        for (v, &(_, length)) in s.iter().zip(&self.offsets) {
            let e = f64::from((v - max) * self.sharpness).exp();
            z += e;
            acc += e * f64::from(length);
        }
        (acc / z) as f32 * self.metres_per_cell
    }
}

/// A channel-major map (`channels` planes) laid out cell by cell: each
/// cell's `channels` values together, cells row-major.
fn cell_major(map: &[f32], channels: usize) -> Vec<f32> {
    let cells = map.len() / channels.max(1);
    let mut out = vec![0.0f32; map.len()];
    for (ch, plane) in map.chunks_exact(cells.max(1)).enumerate() {
        for (cell, &v) in plane.iter().enumerate() {
            out[cell * channels + ch] = v;
        }
    }
    out
}

multiversion! {
/// Each offset's sum of products of the overlapping cells, into `out`
/// (row-major over `-r..=r` x `-r..=r`, the global map moved by the
/// offset): `local` and `global` are `n x n` cell-major maps of `c`
/// channels ([`cell_major`]). Each overlapping row is one dot product of
/// two contiguous runs, summed in four sets of eight lanes (one set would
/// wait on each addition's latency).
fn offset_sums(local: &[f32], global: &[f32], geometry: (usize, usize, usize), out: &mut [f32]) {
    let (n, c, r) = geometry;
    let k = 2 * r + 1;
    let row = n * c;
    // The cells `lo..hi` of a row whose partner, `d` cells on, is inside
    // the map too.
    let overlap = |d: isize| {
        let lo = (-d).max(0) as usize;
        let hi = (n as isize - d.max(0)).max(lo as isize) as usize;
        (lo, hi)
    };
    for (i, o) in out.iter_mut().enumerate().take(k * k) {
        let (dy, dx) = ((i / k) as isize - r as isize, (i % k) as isize - r as isize);
        let ((y0, y1), (x0, x1)) = (overlap(dy), overlap(dx));
        let mut lanes = [[0.0f32; 8]; 4];
        let mut tail = 0.0f32;
        for y in y0..y1 {
            let a = &local[y * row + x0 * c..y * row + x1 * c];
            let gy = (y as isize + dy) as usize;
            let gx = (x0 as isize + dx) as usize;
            let b = &global[gy * row + gx * c..][..a.len()];
            let (wa, a) = a.as_chunks::<32>();
            let (wb, b) = b.as_chunks::<32>();
            for (va, vb) in wa.iter().zip(wb) {
                for (set, lane) in lanes.iter_mut().enumerate() {
                    for l in 0..8 {
                        lane[l] += va[set * 8 + l] * vb[set * 8 + l];
                    }
                }
            }
            let (ca, ra) = a.as_chunks::<8>();
            let (cb, rb) = b.as_chunks::<8>();
            for (set, (va, vb)) in lanes.iter_mut().zip(ca.iter().zip(cb)) {
                for l in 0..8 {
                    set[l] += va[l] * vb[l];
                }
            }
            tail += ra.iter().zip(rb).map(|(p, q)| p * q).sum::<f32>();
        }
        *o = lanes.iter().flatten().sum::<f32>() + tail;
    }
}
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::matching::correlate::{MapShape, correlate_valid};

    #[test]
    fn offset_sums_equal_the_valid_correlation_over_a_zero_border() {
        // Odd and even sides, channel counts below, at and between the
        // eight lanes, so every tail of the dot products is taken.
        for (n, c) in [(10, 16), (7, 3), (5, 8), (4, 20), (1, 1), (3, 37)] {
            let value = |i: usize, k: usize| (((i * 31 + k * 17) % 23) as f32 - 11.0) / 7.0;
            let local: Vec<f32> = (0..c * n * n).map(|i| value(i, 1)).collect();
            let global: Vec<f32> = (0..c * n * n).map(|i| value(i, 5)).collect();
            let r = radius(n);
            let p = n + 2 * r;
            let mut padded = vec![0.0f32; c * p * p];
            for ch in 0..c {
                for y in 0..n {
                    let row = &global[(ch * n + y) * n..][..n];
                    padded[(ch * p + y + r) * p + r..][..n].copy_from_slice(row);
                }
            }
            let shape = |side| MapShape {
                channels: c,
                height: side,
                width: side,
            };
            let want = correlate_valid(&local, shape(n), &padded, shape(p)).unwrap();
            let mut got = vec![0.0f32; want.len()];
            offset_sums(
                &cell_major(&local, c),
                &cell_major(&global, c),
                (n, c, r),
                &mut got,
            );
            for (i, (g, w)) in got.iter().zip(&want).enumerate() {
                assert!(
                    (g - w).abs() <= 1e-4 * (1.0 + w.abs()),
                    "side {n}, {c} channels, offset {i}: {g} against {w}"
                );
            }
        }
    }

    #[test]
    fn a_map_moved_by_an_offset_scores_highest_at_that_offset() {
        // One channel of distinct values; the global map is the local one
        // moved 2 cells down and 1 left, zero where it has no data.
        let n = 8;
        let local: Vec<f32> = (0..n * n)
            .map(|i| ((i * 37 % 11) as f32 - 5.0) / 5.0)
            .collect();
        let mut global = vec![0.0f32; n * n];
        for y in 0..n {
            for x in 0..n {
                let (sy, sx) = (y as isize - 2, x as isize + 1);
                if (0..n as isize).contains(&sy) && (0..n as isize).contains(&sx) {
                    global[y * n + x] = local[sy as usize * n + sx as usize];
                }
            }
        }
        let c = Correlation::new(n, 1, &[8.0f32.ln(), 0.0]);
        let s = c.scores(&local, &global);
        let k = 2 * c.radius() + 1;
        let best = (0..s.len()).max_by(|&a, &b| s[a].total_cmp(&s[b])).unwrap();
        assert_eq!((best / k, best % k), (c.radius() + 2, c.radius() - 1));
        // A sharp softmax puts the distance at that offset's length.
        let sharp = Correlation::new(n, 1, &[100.0f32.ln(), 2.0f32.ln()]);
        let d = sharp.distance(&local, &global);
        assert!((d - 2.0 * 5.0f32.sqrt()).abs() < 0.5, "{d}");
    }
}
