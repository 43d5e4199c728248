//! The thesis network's input, prepared in one place for every path that
//! feeds it: training pairs (simulated and from rover logs), the onboard
//! matcher and its embedding cache, `marsloc predict` and the dataset
//! previews, so that the network sees onboard what it saw in training.
//!
//! - A local map keeps its unseen cells as NaN (the network's input layer
//!   decides what they mean) and has the mean of its seen cells removed
//!   ([`local_input`], [`remove_mean`] for a bare slice).
//! - An orbital patch has its no-data cells (also those past the map's
//!   edge) inpainted, then its mean removed ([`global_input`]).
//!
//! A patch with no valid cell is an error here; a caller that must still
//! score such a candidate (a window reaching past the orbital map) decides
//! what to do with it.

use crate::error::{Error, Result};
use crate::inpaint::inpaint;
use crate::raster::Raster;

/// Removes the mean of the values that are not NaN from every value (NaN
/// stays NaN); returns the mean. When it is not finite (every value NaN,
/// or an infinity among them) nothing changes.
pub fn remove_mean(values: &mut [f32]) -> f64 {
    let (sum, n) = values
        .iter()
        .filter(|v| !v.is_nan())
        .fold((0.0f64, 0usize), |(s, c), &v| (s + f64::from(v), c + 1));
    let mean = if n == 0 { f64::NAN } else { sum / n as f64 };
    if !mean.is_finite() {
        return mean;
    }
    let m = mean as f32;
    values.iter_mut().for_each(|v| *v -= m);
    mean
}

/// A local map as the network takes it: unseen cells NaN, mean removed.
pub fn local_input(local: &Raster) -> Result<Vec<f32>> {
    if local.stats().valid == 0 {
        return Err(Error::invalid("the local map holds no valid cell"));
    }
    let mut v = local.data().to_vec();
    remove_mean(&mut v);
    Ok(v)
}

/// An orbital patch as the network takes it: no-data inpainted, mean
/// removed.
pub fn global_input(patch: &Raster) -> Result<Vec<f32>> {
    if patch.stats().valid == 0 {
        return Err(Error::invalid("the orbital patch holds no valid cell"));
    }
    let mut v = if patch.nan_fraction() > 0.0 {
        inpaint(patch)?.into_data()
    } else {
        patch.data().to_vec()
    };
    remove_mean(&mut v);
    Ok(v)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::raster::GeoTransform;

    fn raster(data: Vec<f32>) -> Raster {
        Raster::new(3, 2, data, GeoTransform::with_resolution(1.0).unwrap()).unwrap()
    }

    #[test]
    fn local_maps_keep_their_gaps_and_orbital_patches_are_filled() {
        let r = raster(vec![1.0, 2.0, f32::NAN, 4.0, 5.0, 6.0]);
        let l = local_input(&r).unwrap();
        assert!(l[2].is_nan());
        let mean: f32 = l.iter().filter(|v| v.is_finite()).sum::<f32>() / 5.0;
        assert!(mean.abs() < 1e-6, "{l:?}");
        let g = global_input(&r).unwrap();
        assert!(g.iter().all(|v| v.is_finite()), "{g:?}");
        assert!((g.iter().sum::<f32>() / 6.0).abs() < 1e-5, "{g:?}");
        // Nothing seen: an error on both sides, never a patch of zeros.
        let empty = raster(vec![f32::NAN; 6]);
        assert!(local_input(&empty).is_err());
        assert!(global_input(&empty).is_err());
        let mut none = [f32::NAN; 2];
        assert!(remove_mean(&mut none).is_nan());
    }
}
