//! The thesis's network's calibrated acceptance, on the shipped model: the
//! bar calibration chooses is the one the localizer then applies, and on
//! the calibration's own fixes it accepts exactly what calibration counted,
//! none of them wrong.

use marsloc_core::calibration::{
    NetCalibrationPlan, calibrate_net, calibration_cases, case_seed, worst_wrong,
};
use marsloc_core::engine::Engine;
use marsloc_core::engine::descriptors::Precision;
use marsloc_core::engine::embed::EmbeddingMap;
use marsloc_core::eval::wrong_threshold_m;
use marsloc_core::localize::{Acceptance, localize};
use marsloc_core::matching::Matcher;
use marsloc_core::matching::net::{MAX_PREDICTED_DISTANCE_M, NetMatcher, distance_score};
use marsloc_core::search::Search;
use marsloc_core::sim::pairs::SimConfig;
use marsloc_core::sim::terrain::{TerrainConfig, synthesize};
use std::path::{Path, PathBuf};

fn shipped() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../models/shipped")
}

/// Calibration fixes on the test's one tile.
const FIXES: usize = 12;

#[test]
fn the_localizer_accepts_what_calibration_counted_and_no_wrong_fix() {
    let dem = synthesize(&TerrainConfig {
        width: 172,
        height: 172,
        seed: 3300,
        ..TerrainConfig::default()
    })
    .unwrap();
    let plan = NetCalibrationPlan::for_sensor(&SimConfig::default(), FIXES, 84, 5);
    let cal = calibrate_net(
        Engine::load(&shipped()).unwrap(),
        &[("tile".to_string(), dem.clone())],
        &plan,
        |_, _, _| {},
    )
    .unwrap();
    assert!(cal.max_distance_m <= MAX_PREDICTED_DISTANCE_M, "{cal:?}");
    assert_eq!(cal.wrong_m, wrong_threshold_m(1.0));
    assert_eq!(cal.dems, ["tile"]);
    assert!(cal.fixes > 0 && cal.accepted <= cal.fixes, "{cal:?}");

    // The same fixes through the localizer, with the calibrated model.
    let engine = Engine::load(&shipped())
        .unwrap()
        .with_calibration(Some(cal.clone()));
    let mut e = engine;
    let cache = EmbeddingMap::compute(&mut e, &dem, "tile", 1, |_, _| {})
        .unwrap()
        .compacted(Precision::F16, None, e.config())
        .unwrap();
    let matcher = NetMatcher::new(e)
        .with_cache(cache, &dem, Path::new("tile"))
        .unwrap();
    assert_eq!(matcher.max_distance_m(), cal.max_distance_m);
    assert_eq!(
        matcher.min_distinctiveness_floor(),
        cal.min_distinctiveness.unwrap_or(f32::NEG_INFINITY)
    );
    assert_eq!(
        matcher.min_score_floor(),
        distance_score(cal.max_distance_m, 15.0)
    );
    let window = plan.window_cells as f64;
    let cases = calibration_cases(
        &dem,
        &plan.sim,
        &plan.hard,
        FIXES,
        window,
        case_seed(plan.seed, 0),
    )
    .unwrap();
    let (mut searched, mut accepted) = (0, 0);
    for c in &cases {
        let (fix, map) = localize(
            &matcher,
            &c.local,
            &dem,
            c.prior,
            window,
            &Search::FULL,
            &Acceptance::default(),
        )
        .unwrap();
        searched += usize::from(map.is_some());
        if fix.accepted {
            accepted += 1;
            let error = (fix.x - c.truth.0).hypot(fix.y - c.truth.1);
            assert!(error <= cal.wrong_m, "accepted {error} m off: {fix:?}");
        }
    }
    assert_eq!((searched, accepted), (cal.fixes, cal.accepted), "{cal:?}");
}

#[test]
fn the_bar_is_the_surest_wrong_fix() {
    use marsloc_core::calibration::Seen;
    let fix = |accepted| marsloc_core::localize::Fix {
        method: "nn".into(),
        x: 0.0,
        y: 0.0,
        col: 0.0,
        row: 0.0,
        score: 0.5,
        distinctiveness: 0.1,
        confidence: None,
        yaw_deg: None,
        accepted,
        reason: None,
        resampled: None,
        evaluations: 1,
        search_ms: 0.0,
    };
    let seen = |value, error_cells| Seen {
        fix: fix(true),
        value,
        error_cells,
    };
    let all = [
        seen(0.9, 1.0),
        seen(0.7, 6.0),
        seen(0.8, 5.5),
        seen(0.95, 5.0),
    ];
    // 5 cells off is not wrong at a bar of 5 cells; 5.5 is.
    assert_eq!(worst_wrong(&all, 5.0), Some(0.8));
    assert_eq!(worst_wrong(&all, 10.0), None);
}

mod bars {
    use marsloc_core::calibration::{
        NET_CALIBRATION_GAP_MARGIN, NET_CALIBRATION_MARGIN_M, NetSeen, choose_net_bars,
    };
    use proptest::prelude::*;

    fn seen(distance_m: f64, distinctiveness: f32, wrong: bool) -> NetSeen {
        NetSeen {
            distance_m,
            distinctiveness,
            wrong,
        }
    }

    fn passes(b: &marsloc_core::calibration::NetBars, s: &NetSeen) -> bool {
        s.distance_m <= b.max_distance_m
            && b.min_distinctiveness.is_none_or(|g| s.distinctiveness >= g)
    }

    #[test]
    fn with_no_wrong_fix_the_distance_bar_is_the_ceiling() {
        let b = choose_net_bars(&[seen(1.0, 0.1, false), seen(6.0, 0.1, false)], 5.0);
        assert_eq!(
            (b.max_distance_m, b.min_distinctiveness, b.accepted),
            (5.0, None, 1)
        );
    }

    #[test]
    fn a_distinctiveness_bar_is_added_only_where_it_lets_more_through() {
        // A close wrong fix that stands out little, and a far one that stands out.
        let all = [
            seen(1.0, 0.01, true),
            seen(3.0, 0.2, true),
            seen(0.5, 0.05, false),
            seen(2.0, 0.3, false),
            seen(4.0, 0.3, false),
        ];
        let b = choose_net_bars(&all, 5.0);
        // Distance alone: 0.75 m, one fix. Above the first wrong gap: bounded
        // by the second wrong fix, 2.75 m, two. Above both: 5 m, two (a tie,
        // so the lower gap).
        assert_eq!(
            b.min_distinctiveness,
            Some(0.01 + NET_CALIBRATION_GAP_MARGIN)
        );
        assert_eq!(b.max_distance_m, 3.0 - NET_CALIBRATION_MARGIN_M);
        assert_eq!(b.accepted, 2);
        // A wrong fix that stands out no more than the rights keeps the
        // distance bar alone.
        let b = choose_net_bars(&[seen(1.0, 0.5, true), seen(0.5, 0.1, false)], 5.0);
        assert_eq!((b.min_distinctiveness, b.accepted), (None, 1));
        assert_eq!(b.max_distance_m, 1.0 - NET_CALIBRATION_MARGIN_M);
    }

    #[test]
    fn a_fix_with_no_rival_bounds_the_distance_alone() {
        let all = [
            seen(1.0, f32::NAN, true),
            seen(0.2, 0.01, true),
            seen(2.0, 0.2, false),
        ];
        let b = choose_net_bars(&all, 5.0);
        assert_eq!(
            b.min_distinctiveness,
            Some(0.01 + NET_CALIBRATION_GAP_MARGIN)
        );
        assert_eq!((b.max_distance_m, b.accepted), (5.0, 1));
    }

    proptest! {
        #[test]
        fn the_bars_accept_what_they_count_and_no_wrong_fix(
            fixes in prop::collection::vec((0.0f64..8.0, 0.0f32..0.3, any::<bool>()), 0..40),
        ) {
            let all: Vec<NetSeen> = fixes.iter().map(|&(d, g, w)| seen(d, g, w)).collect();
            let b = choose_net_bars(&all, 5.0);
            prop_assert!(b.max_distance_m <= 5.0 && b.max_distance_m >= 0.0);
            prop_assert!(!all.iter().any(|s| s.wrong && passes(&b, s)));
            prop_assert_eq!(all.iter().filter(|s| passes(&b, s)).count(), b.accepted);
            // Never fewer than the distance bar alone.
            let alone = choose_net_bars(
                &all.iter().map(|s| seen(s.distance_m, 0.0, s.wrong)).collect::<Vec<_>>(),
                5.0,
            );
            prop_assert!(b.accepted >= alone.accepted);
        }
    }
}
