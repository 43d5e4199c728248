//! The correlation comparison of two feature maps (`comparison =
//! "correlation"`, [`crate::netconfig::Comparison::Correlation`]): the mean
//! product of the overlapping cells at every offset up to half the side, a
//! softmax over the offsets, and the expected offset length in metres; the
//! same sums as the burn network's grouped convolution. The correlation
//! itself is [`crate::matching::correlate::correlate_valid`] over the global
//! map with a zero border of the radius.

use crate::matching::correlate::{MapShape, correlate_valid};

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
        let (n, c, r) = (self.side, self.channels, self.radius());
        assert!(local.len() == self.map_len() && global.len() == self.map_len());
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
        let mut s = correlate_valid(local, shape(n), &padded, shape(p))
            .expect("the padded map holds the template at every offset");
        for (v, &(per_cell, _)) in s.iter_mut().zip(&self.offsets) {
            *v *= per_cell;
        }
        s
    }

    /// The predicted distance, metres, between two flattened feature maps.
    pub fn distance(&self, local: &[f32], global: &[f32]) -> f32 {
        let s = self.scores(local, global);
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

#[cfg(test)]
mod tests {
    use super::*;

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
