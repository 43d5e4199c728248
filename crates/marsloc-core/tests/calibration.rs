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
