//! Property tests over every matcher: random local maps, windows, NaN
//! patterns and placements across the orbital map's edges. Scores stay in
//! each matcher's documented range ([`Matcher::score_range`]), nothing
//! panics, and no accepted fix lies mostly off the orbital data.

use super::{CensusMatcher, Matcher, NccMatcher};
use crate::engine::Engine;
use crate::localize::{Acceptance, localize, orbital_coverage};
use crate::matching::dense::DenseMatcher;
use crate::matching::net::NetMatcher;
use crate::netconfig::ModelConfig;
use crate::raster::{GeoTransform, Raster};
use crate::search::Search;
use proptest::prelude::*;
use rand::{RngExt, SeedableRng};
use rand_chacha::ChaCha8Rng;

/// The side of the local map the network matcher takes.
const NET_CELLS: usize = 12;

fn matchers() -> Vec<Box<dyn Matcher>> {
    let cfg = ModelConfig {
        alpha: 0.35,
        local_cells: NET_CELLS,
        global_cells: NET_CELLS,
        ..ModelConfig::default()
    };
    vec![
        Box::new(NccMatcher),
        Box::new(CensusMatcher),
        Box::new(DenseMatcher::new(
            crate::engine::dense::tests::random_model(false),
        )),
        Box::new(DenseMatcher::new({
            // A zero-mean template stays within -1..1 too.
            let mut m = crate::engine::dense::tests::random_model(false);
            m.file.dense.centre_local = true;
            m
        })),
        Box::new(NetMatcher::new(
            Engine::random(cfg, 5).expect("a valid config"),
        )),
    ]
}

/// A raster of rough terrain (or, with `flat`, constant), `nan` of its
/// cells no data, placed with its north-west corner at `origin`.
fn raster(
    rng: &mut ChaCha8Rng,
    w: usize,
    h: usize,
    nan: f64,
    flat: bool,
    origin: (f64, f64),
) -> Raster {
    let gt = GeoTransform::new(origin.0, origin.1, 1.0, 1.0).expect("a valid transform");
    let (a, b) = (rng.random_range(0.1..2.0f32), rng.random_range(0.1..2.0f32));
    Raster::from_fn(w, h, gt, |c, r| {
        if rng.random_bool(nan) {
            f32::NAN
        } else if flat {
            3.0
        } else {
            (c as f32 * a).sin() * 4.0 + (r as f32 * b).cos() * 3.0 + rng.random_range(-0.5..0.5)
        }
    })
    .expect("a valid raster")
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 64, ..ProptestConfig::default() })]

    #[test]
    fn scores_stay_in_range_and_nothing_is_accepted_off_the_map(
        seed in any::<u64>(),
        local_side in 8usize..20,
        global_w in 14usize..48,
        global_h in 14usize..48,
        local_nan in 0.0f64..0.95,
        global_nan in 0.0f64..0.6,
        flat in any::<bool>(),
        // The prior anywhere from outside the west/north edge to outside the east/south.
        px in -0.3f64..1.3,
        py in -0.3f64..1.3,
        extra_window in 0usize..16,
    ) {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let global = raster(&mut rng, global_w, global_h, global_nan, false, (0.0, global_h as f64));
        let prior = (px * global_w as f64, py * global_h as f64);
        for m in matchers() {
            let side = if m.name() == "nn" { NET_CELLS } else { local_side };
            let half = side as f64 / 2.0;
            let local = raster(&mut rng, side, side, local_nan, flat, (prior.0 - half, prior.1 + half));
            let window = (side + extra_window) as f64;
            let (lo, hi) = m.score_range();
            // The score map: an error is allowed (say, a prior off the map), a panic or a
            // score out of range is not.
            if let Ok(map) = m.score_map(&local, &global, prior, window) {
                for &s in &map.scores {
                    prop_assert!(s.is_nan() || (lo..=hi).contains(&s),
                        "{}: score {s} outside {lo}..{hi}", m.name());
                }
            }
            if let Ok((fix, _)) = localize(
                m.as_ref(), &local, &global, prior, window, &Search::FULL, &Acceptance::default(),
            ) {
                prop_assert!(fix.score.is_nan() || (lo..=hi).contains(&fix.score),
                    "{}: fix score {} outside {lo}..{hi}", m.name(), fix.score);
                if fix.accepted {
                    let coverage = orbital_coverage(&local, &global, (fix.x, fix.y)).unwrap();
                    prop_assert!(coverage >= Acceptance::default().min_orbital_coverage,
                        "{}: accepted with {coverage} of the local map on orbital data", m.name());
                    prop_assert!(local.stats().valid_fraction >= Acceptance::default().min_observed_fraction);
                }
            }
        }
    }
}
