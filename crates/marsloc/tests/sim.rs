//! `marsloc sim` and `marsloc dataset` run as a user runs them.

mod common;

use assert_cmd::Command;
use common::{data, info_json, marsloc};
use std::path::Path;

fn info(path: &Path) -> serde_json::Value {
    info_json(path, &[])
}

fn stderr_of(cmd: &mut Command) -> String {
    let out = cmd.output().unwrap();
    assert!(!out.status.success(), "should fail");
    let e = String::from_utf8_lossy(&out.stderr).to_string();
    assert_eq!(e.trim_end().lines().count(), 1, "not one line: {e}");
    e
}

#[test]
fn terrain_is_seeded_and_sized() {
    let dir = tempfile::tempdir().unwrap();
    let (a, b, c) = (
        dir.path().join("a.tif"),
        dir.path().join("b.tif"),
        dir.path().join("c.tif"),
    );
    for (p, seed) in [(&a, "4"), (&b, "4"), (&c, "5")] {
        marsloc()
            .args([
                "sim",
                "terrain",
                "--size",
                "300",
                "--height",
                "200",
                "--resolution",
                "0.5",
                "--seed",
                seed,
                "-o",
            ])
            .arg(p)
            .assert()
            .success();
    }
    assert_eq!(std::fs::read(&a).unwrap(), std::fs::read(&b).unwrap());
    assert_ne!(std::fs::read(&a).unwrap(), std::fs::read(&c).unwrap());
    let j = info(&a);
    assert_eq!(
        (j["width"].as_u64(), j["height"].as_u64()),
        (Some(300), Some(200))
    );
    assert_eq!(j["resolution_m"], 0.5);
    assert_eq!(j["valid_fraction"], 1.0);
}

#[test]
fn terrain_styles_are_the_training_tiles_and_refuse_a_config_beside_them() {
    let dir = tempfile::tempdir().unwrap();
    let tile = |style: &str, seed: &str| {
        let p = dir.path().join(format!("{style}-{seed}.tif"));
        marsloc()
            .args([
                "sim", "terrain", "--size", "96", "--style", style, "--seed", seed, "-o",
            ])
            .arg(&p)
            .assert()
            .success();
        std::fs::read(&p).unwrap()
    };
    let plain = dir.path().join("plain.tif");
    marsloc()
        .args(["sim", "terrain", "--size", "96", "--seed", "3", "-o"])
        .arg(&plain)
        .assert()
        .success();
    assert_eq!(tile("default", "3"), std::fs::read(&plain).unwrap());
    let (varied, mixed) = (tile("varied", "3"), tile("mixed", "3"));
    assert_ne!(varied, mixed);
    assert_ne!(varied, std::fs::read(&plain).unwrap());
    assert_eq!(mixed, tile("mixed", "3"));
    let cfg = dir.path().join("t.toml");
    std::fs::write(&cfg, "hurst = 0.5\n").unwrap();
    let e = marsloc()
        .args(["sim", "terrain", "--style", "mixed", "--config"])
        .arg(&cfg)
        .arg("-o")
        .arg(dir.path().join("never.tif"))
        .output()
        .unwrap();
    assert_eq!(e.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&e.stderr).contains("--config"));
    let e = marsloc()
        .args(["sim", "terrain", "--style", "rough", "-o"])
        .arg(dir.path().join("never.tif"))
        .output()
        .unwrap();
    assert!(
        String::from_utf8_lossy(&e.stderr).contains("expected one of `default`, `varied`, `mixed`")
    );
    assert!(!dir.path().join("never.tif").exists());
}

#[test]
fn occlude_hides_cells_of_a_real_dem() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("occ.tif");
    marsloc()
        .args(["sim", "occlude"])
        .arg(data("gale_hirise_1m.tif"))
        .arg("-o")
        .arg(&out)
        .args(["--threads", "1"])
        .assert()
        .success();
    // --threads belongs to every verb, and a bad count is named.
    marsloc()
        .args(["--threads", "0", "sim", "occlude"])
        .arg(data("gale_hirise_1m.tif"))
        .arg("-o")
        .arg(dir.path().join("never.tif"))
        .assert()
        .code(1)
        .stderr(predicates::str::contains("--threads must be at least 1"));
    assert!(!dir.path().join("never.tif").exists());
    let hidden = 1.0 - info(&out)["valid_fraction"].as_f64().unwrap();
    assert!(hidden > 0.05 && hidden < 0.99, "hidden {hidden}");
    // A higher mast sees more; a range limit sees less.
    let high = dir.path().join("high.tif");
    marsloc()
        .args(["sim", "occlude", "--mast-height", "20"])
        .arg(data("gale_hirise_1m.tif"))
        .arg(&high)
        .assert()
        .success();
    assert!(info(&high)["valid_fraction"].as_f64().unwrap() > 1.0 - hidden);
    let near = dir.path().join("near.tif");
    marsloc()
        .args(["sim", "occlude", "--max-range", "30"])
        .arg(data("gale_hirise_1m.tif"))
        .arg(&near)
        .assert()
        .success();
    assert!(info(&near)["valid_cells"].as_u64().unwrap() < 3000);
}

#[test]
fn traverse_log_preview_and_export() {
    let dir = tempfile::tempdir().unwrap();
    let dem = dir.path().join("mars.tif");
    marsloc()
        .args(["sim", "terrain", "--size", "400", "--seed", "1", "-o"])
        .arg(&dem)
        .assert()
        .success();
    let log = dir.path().join("log");
    marsloc()
        .args([
            "sim",
            "traverse",
            "--traverses",
            "2",
            "--poses",
            "20",
            "--dem",
        ])
        .arg(&dem)
        .arg("-o")
        .arg(&log)
        .assert()
        .success();
    for f in [
        "manifest.toml",
        "poses.csv",
        "global.tif",
        "overview.png",
        "local/000039.tif",
    ] {
        assert!(log.join(f).exists(), "{f} missing");
    }
    let csv = std::fs::read_to_string(log.join("poses.csv")).unwrap();
    assert!(csv.starts_with("id,traverse,time,x,y,heading"));
    assert_eq!(csv.lines().count(), 41);
    // Writing over an existing log is refused.
    let e = stderr_of(
        marsloc()
            .args(["sim", "traverse", "--dem"])
            .arg(&dem)
            .arg("-o")
            .arg(&log),
    );
    assert!(e.contains("already exists"), "{e}");

    let png = dir.path().join("pairs.png");
    marsloc()
        .args(["dataset", "preview", "--count", "4", "--dem"])
        .arg(&dem)
        .arg("-o")
        .arg(&png)
        .assert()
        .success();
    assert_eq!(&std::fs::read(&png).unwrap()[1..4], b"PNG");
    let png2 = dir.path().join("log.png");
    marsloc()
        .args(["dataset", "preview", "--log"])
        .arg(&log)
        .arg("-o")
        .arg(&png2)
        .assert()
        .success();

    let out = dir.path().join("export");
    marsloc()
        .args(["dataset", "export", "--count", "20", "--seed", "3", "--dem"])
        .arg(&dem)
        .arg("-o")
        .arg(&out)
        .assert()
        .success();
    let csv = std::fs::read_to_string(out.join("pairs.csv")).unwrap();
    assert!(csv.starts_with("index,x,y,dx,dy,distance_m\n"));
    assert_eq!(csv.lines().count(), 21);
    let local = std::fs::read(out.join("local.npy")).unwrap();
    // 20 x 80 x 80 float32 plus the header.
    assert!(local.len() >= 20 * 80 * 80 * 4 && local.len() < 20 * 80 * 80 * 4 + 256);
    // The same seed gives the same file.
    let again = dir.path().join("again");
    marsloc()
        .args(["dataset", "export", "--count", "20", "--seed", "3", "--dem"])
        .arg(&dem)
        .arg("-o")
        .arg(&again)
        .assert()
        .success();
    assert_eq!(local, std::fs::read(again.join("local.npy")).unwrap());
}

#[test]
fn bad_simulation_inputs_fail_cleanly() {
    let dir = tempfile::tempdir().unwrap();
    // A DEM smaller than one patch.
    let small = dir.path().join("small.tif");
    marsloc()
        .args(["sim", "terrain", "--size", "40", "-o"])
        .arg(&small)
        .assert()
        .success();
    let e = stderr_of(
        marsloc()
            .args(["dataset", "export", "--count", "2", "--dem"])
            .arg(&small)
            .arg("-o")
            .arg(dir.path().join("x")),
    );
    assert!(e.contains("smaller than one"), "{e}");
    // An all-NaN DEM: occlusion of the gale IMG's corner is fine, but a DEM of NaN is refused.
    let nan = dir.path().join("nan.npy");
    let mut bytes =
        b"\x93NUMPY\x01\x00v\x00{'descr': '<f4', 'fortran_order': False, 'shape': (100, 100), }"
            .to_vec();
    while bytes.len() % 64 != 63 {
        bytes.push(b' ');
    }
    bytes.push(b'\n');
    for _ in 0..10_000 {
        bytes.extend_from_slice(&f32::NAN.to_le_bytes());
    }
    std::fs::write(&nan, bytes).unwrap();
    let e = stderr_of(
        marsloc()
            .args(["dataset", "preview", "--dem"])
            .arg(&nan)
            .arg("-o")
            .arg(dir.path().join("p.png")),
    );
    assert!(e.contains("no valid cell"), "{e}");
    let e = stderr_of(
        marsloc()
            .args(["sim", "occlude"])
            .arg(&nan)
            .arg(dir.path().join("o.tif")),
    );
    assert!(e.contains("no terrain under the sensor"), "{e}");
    // A bad config key is named.
    let cfg = dir.path().join("sim.toml");
    std::fs::write(&cfg, "noise_mm = 0.3\n").unwrap();
    let e = stderr_of(
        marsloc()
            .args(["dataset", "preview", "--config"])
            .arg(&cfg)
            .arg("--dem")
            .arg(data("gale_hirise_1m.tif"))
            .arg("-o")
            .arg(dir.path().join("p.png")),
    );
    assert!(e.contains("noise_mm"), "{e}");
    let leftovers: Vec<_> = std::fs::read_dir(dir.path())
        .unwrap()
        .map(|e| e.unwrap().file_name())
        .collect();
    assert_eq!(leftovers.len(), 3, "{leftovers:?}");
}

#[test]
fn negative_numbers_are_values_not_flags() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("o.tif");
    // A negative mast is read as a value and refused for what it is (exit 1),
    // not taken for an unknown flag (a usage error, exit 2).
    marsloc()
        .args(["sim", "occlude"])
        .arg(data("gale_hirise_1m.tif"))
        .arg(&out)
        .args(["--mast-height", "-2"])
        .assert()
        .code(1)
        .stderr(predicates::str::contains(
            "mast height must be a non-negative",
        ));
    assert!(!out.exists());
    // An unsigned flag given a negative number is a usage error naming it.
    marsloc()
        .args(["sim", "terrain", "--size", "64", "--seed", "-3", "-o"])
        .arg(&out)
        .assert()
        .code(2)
        .stderr(predicates::str::contains("--seed"));
}
