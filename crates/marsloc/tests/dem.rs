//! `marsloc dem` run as a user runs it: the real binary on the real files.

mod common;

use common::{data, files_in, info_json, marsloc};
use predicates::prelude::*;
use std::path::Path;

#[test]
fn info_json_has_the_documented_fields() {
    let j = info_json(&data("gale_hirise_1m.IMG"), &[]);
    assert_eq!(j["format"], "PDS3");
    assert_eq!(j["width"], 348);
    assert_eq!(j["height"], 337);
    assert_eq!(j["resolution_m"], 1.0);
    assert_eq!(j["origin"], serde_json::json!([8142405.5, -276454.5]));
    assert_eq!(j["missing_cells"], 820);
    assert!((j["valid_fraction"].as_f64().unwrap() - 0.993008).abs() < 5e-7);
    assert!((j["min"].as_f64().unwrap() + 4472.670).abs() < 5e-4);
    assert!((j["max"].as_f64().unwrap() + 4437.883).abs() < 5e-4);
    assert!((j["mean"].as_f64().unwrap() + 4455.757).abs() < 5e-4);

    let g = info_json(&data("quebec_lidar_points.ply"), &["--ground-only"]);
    assert_eq!(g["valid_cells"], 7753);
    let c = info_json(&data("quebec_lidar_points.ply"), &["--resolution", "3"]);
    assert_eq!(
        (c["width"].as_u64(), c["valid_cells"].as_u64()),
        (Some(96), Some(8105))
    );
}

#[test]
fn info_table_is_readable() {
    marsloc()
        .args(["dem", "info"])
        .arg(data("mtsthelens_10m.tif"))
        .assert()
        .success()
        .stdout(
            predicate::str::contains("979 x 1400 cells").and(predicate::str::contains("0.977625")),
        );
}

#[test]
fn convert_to_geotiff_and_npy_reads_back_identically() {
    let dir = tempfile::tempdir().unwrap();
    let src = data("gale_hirise_1m.IMG");
    let tif = dir.path().join("gale.tif");
    let npy = dir.path().join("gale.npy");
    // `-o` is the spelling; the positional OUT is the old one, kept for a release.
    marsloc()
        .args(["dem", "convert"])
        .arg(&src)
        .arg("-o")
        .arg(&tif)
        .assert()
        .success();
    marsloc()
        .args(["dem", "convert"])
        .arg(&src)
        .arg(&npy)
        .assert()
        .success();
    marsloc()
        .args(["dem", "convert"])
        .arg(&src)
        .arg(&npy)
        .arg("-o")
        .arg(&tif)
        .assert()
        .code(2)
        .stderr(predicates::str::contains("cannot be used with"));
    let a = info_json(&src, &[]);
    for out in [&tif, &npy] {
        let b = info_json(out, &[]);
        for key in [
            "width",
            "height",
            "origin",
            "resolution_m",
            "valid_cells",
            "min",
            "max",
            "mean",
            "crs",
        ] {
            assert_eq!(
                a[key],
                b[key],
                "{key} differs after converting to {}",
                out.display()
            );
        }
    }
    // With GDAL installed, it reads the same placement and CRS.
    if let Ok(out) = std::process::Command::new("gdalinfo").arg(&tif).output() {
        let text = String::from_utf8_lossy(&out.stdout);
        assert!(
            text.contains("Origin = (8142405.500000000000000,-276454.500000000000000)"),
            "{text}"
        );
        assert!(text.contains("EQUIRECTANGULAR MARS"), "{text}");
        assert!(text.contains("NoData Value=nan"), "{text}");
    }
}

#[test]
fn convert_point_cloud_with_filter_resolution_and_colour() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("ground.tif");
    let png = dir.path().join("colour.png");
    marsloc()
        .args(["dem", "convert"])
        .arg(data("quebec_lidar_points.ply"))
        .arg(&out)
        .args(["--filter", "classification=2", "--color"])
        .arg(&png)
        .assert()
        .success();
    let j = info_json(&out, &[]);
    assert_eq!(j["valid_cells"], 7753);
    assert_eq!(&std::fs::read(&png).unwrap()[1..4], b"PNG");
    // Resampling a raster on conversion.
    let coarse = dir.path().join("coarse.tif");
    marsloc()
        .args(["dem", "convert"])
        .arg(data("mtsthelens_10m.tif"))
        .arg(&coarse)
        .args(["--resolution", "20"])
        .assert()
        .success();
    let c = info_json(&coarse, &[]);
    assert_eq!(
        (c["width"].as_u64(), c["height"].as_u64()),
        (Some(490), Some(700))
    );
    assert_eq!(c["resolution_m"], 20.0);
}

#[test]
fn fill_holes_makes_a_whole_dtm_from_ground_returns() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("dtm.tif");
    marsloc()
        .args(["dem", "convert", "--ground-only", "--fill-holes"])
        .arg(data("quebec_lidar_points.ply"))
        .arg(&out)
        .assert()
        .success()
        .stderr(predicate::str::contains("81796 valid, 74043 filled"));
    let (filled, sparse) = (
        info_json(&out, &[]),
        info_json(&data("quebec_lidar_points.ply"), &["--ground-only"]),
    );
    assert_eq!(filled["missing_cells"], 0);
    // Filled cells stay within the returns' range (harmonic: no overshoot).
    assert!(filled["min"].as_f64().unwrap() >= sparse["min"].as_f64().unwrap());
    assert!(filled["max"].as_f64().unwrap() <= sparse["max"].as_f64().unwrap());
}

#[test]
fn render_writes_a_png() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("gale.png");
    marsloc()
        .args(["dem", "render"])
        .arg(data("gale_hirise_1m.IMG"))
        .arg("-o")
        .arg(&out)
        .assert()
        .success();
    let img = std::fs::read(&out).unwrap();
    assert_eq!(&img[1..4], b"PNG");
    assert_eq!(files_in(dir.path()), ["gale.png"]);
}

#[test]
fn infinite_cells_are_no_data_everywhere() {
    // A DEM with +inf and -inf cells: info counts them as missing, render
    // and a traverse finish (they had run without end).
    let dir = tempfile::tempdir().unwrap();
    let dem = dir.path().join("inf.npy");
    let n = 96usize;
    let mut cells: Vec<f32> = (0..n * n)
        .map(|i| ((i % n) as f32 * 0.21).sin() * 3.0 + ((i / n) as f32 * 0.13).cos() * 4.0)
        .collect();
    cells[10] = f32::INFINITY;
    cells[500] = f32::NEG_INFINITY;
    marsloc_core::io::npy::write_npy_f32(&dem, &[n as u64, n as u64], &cells).unwrap();
    let info = info_json(&dem, &[]);
    assert_eq!(info["missing_cells"], 2, "{info}");
    assert!(info["max"].as_f64().unwrap() < 10.0, "{info}");
    marsloc()
        .args(["dem", "render"])
        .arg(&dem)
        .arg("-o")
        .arg(dir.path().join("inf.png"))
        .timeout(std::time::Duration::from_secs(120))
        .assert()
        .success();
    marsloc()
        .args(["sim", "traverse", "--dem"])
        .arg(&dem)
        .arg("-o")
        .arg(dir.path().join("log"))
        .args(["--traverses", "1", "--poses", "2", "--seed", "3"])
        .timeout(std::time::Duration::from_secs(120))
        .assert()
        .success();
}

/// Runs `args` expecting a one-line error naming `name` and no file in `dir`
/// but the inputs.
fn expect_clean_failure(dir: &Path, args: &[&std::ffi::OsStr], name: &str, what: &str) {
    let before = files_in(dir);
    let out = marsloc().args(args).output().unwrap();
    assert!(!out.status.success(), "{what}: should fail");
    let err = String::from_utf8_lossy(&out.stderr);
    assert_eq!(
        err.trim_end().lines().count(),
        1,
        "{what}: error is not one line: {err}"
    );
    assert!(
        err.starts_with("error: ") && err.contains(name),
        "{what}: {err}"
    );
    assert!(!err.contains("panicked"), "{what}: {err}");
    assert_eq!(files_in(dir), before, "{what}: left files behind");
}

#[test]
fn bad_inputs_fail_cleanly() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    let write = |name: &str, bytes: &[u8]| {
        let p = d.join(name);
        std::fs::write(&p, bytes).unwrap();
        p
    };
    let tif = std::fs::read(data("mtsthelens_10m.tif")).unwrap();
    let img = std::fs::read(data("gale_hirise_1m.IMG")).unwrap();
    let ply = std::fs::read(data("quebec_lidar_points.ply")).unwrap();
    let img_text = String::from_utf8_lossy(&img[..2784]).to_string();
    let cases = [
        ("truncated.tif", tif[..tif.len() / 2].to_vec(), "truncated GeoTIFF"),
        ("truncated.IMG", img[..img.len() - 1000].to_vec(), "truncated PDS3"),
        ("truncated.ply", ply[..ply.len() / 3].to_vec(), "truncated PLY"),
        (
            "past_end.IMG",
            [img_text.replace("^IMAGE                    = 3", "^IMAGE                    = 9").as_bytes(), &img[2784..]].concat(),
            "label pointing past the end",
        ),
        (
            "unknown_type.IMG",
            [img_text.replace("SAMPLE_TYPE             = PC_REAL", "SAMPLE_TYPE             = VAX_BCD").as_bytes(), &img[2784..]].concat(),
            "unknown sample type",
        ),
        (
            "zero.IMG",
            [img_text.replace("LINES                   = 337", "LINES                   = 0  ").as_bytes(), &img[2784..]].concat(),
            "zero-sized raster",
        ),
        (
            "no_z.ply",
            b"ply\nformat ascii 1.0\nelement vertex 2\nproperty float x\nproperty float y\nend_header\n1 2\n3 4\n".to_vec(),
            "PLY without z",
        ),
        ("empty.tif", Vec::new(), "empty file"),
    ];
    for (name, bytes, what) in cases {
        let p = write(name, &bytes);
        let out = d.join("out.tif");
        expect_clean_failure(
            d,
            &["dem".as_ref(), "info".as_ref(), p.as_os_str()],
            name,
            what,
        );
        expect_clean_failure(
            d,
            &[
                "dem".as_ref(),
                "convert".as_ref(),
                p.as_os_str(),
                out.as_os_str(),
            ],
            name,
            what,
        );
        let png = d.join("out.png");
        expect_clean_failure(
            d,
            &[
                "dem".as_ref(),
                "render".as_ref(),
                p.as_os_str(),
                "-o".as_ref(),
                png.as_os_str(),
            ],
            name,
            what,
        );
    }
    // A missing file and a bad output extension.
    let missing = d.join("missing.tif");
    expect_clean_failure(
        d,
        &["dem".as_ref(), "info".as_ref(), missing.as_os_str()],
        "missing.tif",
        "missing",
    );
    let src = data("gale_hirise_1m.tif");
    let bad_out = d.join("out.jpg");
    expect_clean_failure(
        d,
        &[
            "dem".as_ref(),
            "convert".as_ref(),
            src.as_os_str(),
            bad_out.as_os_str(),
        ],
        "out.jpg",
        "bad output extension",
    );
}

#[test]
fn help_explains_every_verb() {
    for verb in ["info", "convert", "render"] {
        marsloc()
            .args(["dem", verb, "--help"])
            .assert()
            .success()
            .stdout(predicate::str::contains("Usage: marsloc dem"));
    }
}

#[test]
fn an_output_that_is_the_input_is_refused_and_the_input_kept() {
    let dir = tempfile::tempdir().unwrap();
    let a = dir.path().join("a.tif");
    std::fs::copy(data("gale_hirise_1m.tif"), &a).unwrap();
    let before = std::fs::read(&a).unwrap();
    // The same file under another spelling is still the input.
    let same = dir.path().join(".").join("a.tif");
    for args in [
        vec![
            "dem",
            "convert",
            a.to_str().unwrap(),
            same.to_str().unwrap(),
        ],
        vec![
            "dem",
            "render",
            a.to_str().unwrap(),
            "-o",
            same.to_str().unwrap(),
        ],
        vec![
            "sim",
            "occlude",
            a.to_str().unwrap(),
            same.to_str().unwrap(),
        ],
    ] {
        marsloc()
            .args(&args)
            .assert()
            .code(1)
            .stderr(predicate::str::contains("the output is the input"));
    }
    assert_eq!(std::fs::read(&a).unwrap(), before);
    assert_eq!(files_in(dir.path()), vec!["a.tif".to_string()]);
}

#[test]
fn a_reader_that_closes_the_pipe_ends_the_run_quietly() {
    use std::process::Stdio;
    let mut child = std::process::Command::new(assert_cmd::cargo::cargo_bin("marsloc"))
        .args(["dem", "info", "--json"])
        .arg(data("gale_hirise_1m.tif"))
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    // Closed before the DEM is read and anything printed, as `| head` does
    // once it has what it wants.
    drop(child.stdout.take());
    let out = child.wait_with_output().unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(!stderr.contains("panicked"), "{stderr}");
}
