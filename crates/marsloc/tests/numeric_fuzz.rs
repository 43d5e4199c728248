//! Every numeric argument of every verb, fed awkward values (zero,
//! negatives, NaN, infinities, huge and tiny numbers, overflowing
//! integers): the answer is success, a one-line error (exit 1) or a usage
//! error (exit 2), never a panic, an abort or an allocation past the
//! documented limits (each run has 8 GB of address space and a minute).
//! Every value meets every template.

mod common;

use common::{data, marsloc};
use std::path::Path;
use std::process::Command;

const AWKWARD: &[&str] = &[
    "0",
    "-1",
    "-0",
    "0.5",
    "3",
    "1e-12",
    "1e9",
    "1e300",
    "NaN",
    "inf",
    "-inf",
    "99999999999999999999",
];

/// Runs the binary under an address-space limit; returns (exit code, stderr).
fn run_limited(dir: &Path, args: &[String]) -> (Option<i32>, String) {
    let bin = assert_cmd::cargo::cargo_bin("marsloc");
    let quoted: Vec<String> = std::iter::once(bin.display().to_string())
        .chain(args.iter().cloned())
        .map(|a| format!("'{}'", a.replace('\'', "'\\''")))
        .collect();
    let script = format!("ulimit -v 8000000; exec timeout 60 {}", quoted.join(" "));
    let out = Command::new("sh")
        .arg("-c")
        .arg(script)
        .current_dir(dir)
        .output()
        .unwrap();
    (
        out.status.code(),
        String::from_utf8_lossy(&out.stderr).into_owned(),
    )
}

#[test]
fn awkward_numbers_never_crash_a_verb() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    for (size, name) in [("48", "g.tif"), ("16", "l.tif")] {
        marsloc()
            .current_dir(d)
            .args(["sim", "terrain", "--size", size, "--seed", "1", "-o", name])
            .assert()
            .success();
    }
    let gale = data("gale_hirise_1m.tif").display().to_string();
    // `{}` is the awkward value.
    let templates: &[&str] = &[
        "sim terrain --size {} -o t.tif",
        "sim terrain --size 32 --resolution {} -o t.tif",
        "sim terrain --size 32 --height {} -o t.tif",
        "sim occlude g.tif -o o.tif --mast-height {}",
        "sim occlude g.tif -o o.tif --max-range {}",
        "sim traverse --dem GALE -o log --traverses 1 --poses {}",
        "dem convert g.tif -o c.tif --resolution {}",
        "dem render g.tif -o r.png --max-size {}",
        "dem render g.tif -o r.png --z-factor {}",
        "localize --dem g.tif --local l.tif --prior 24,24 --window {}",
        "localize --dem g.tif --local l.tif --prior {},24 --window 30",
        "localize --dem g.tif --local l.tif --prior 24,24 --window 30 --min-score {}",
        "localize --dem g.tif --local l.tif --prior 24,24 --window 30 --yaw-range {}",
        "localize --dem g.tif --local l.tif --prior 24,24 --window 30 --yaw-range 4 --yaw-step {}",
        "localize --dem g.tif --local l.tif --prior 24,24 --window 30 --search coarse --coarse-step {}",
        "localize --dem g.tif --local l.tif --prior 24,24 --window 30 --search particles --particles {}",
        "localize --dem g.tif --local l.tif --prior 24,24 --window 30 --search particles --rounds {}",
        "localize --dem g.tif --local l.tif --prior 24,24 --window 30 --truth {},3",
        "evaluate --dem GALE --methods ncc --count {} -o ev",
        "evaluate --dem GALE --methods ncc --count 2 --window {} -o ev",
        "dataset preview --dem GALE --count {} -o p.png",
        "dataset export --dem GALE --count {} -o pairs",
        "--threads {} dem info g.tif",
    ];
    let mut crashes = Vec::new();
    for t in templates {
        for v in AWKWARD {
            let args: Vec<String> = t
                .replace("GALE", &gale)
                .split(' ')
                .map(|a| a.replace("{}", v))
                .collect();
            let (code, err) = run_limited(d, &args);
            let clean = matches!(code, Some(0..=2)) && !err.contains("panicked");
            let one_line = code != Some(1) || err.trim().lines().count() == 1;
            if !(clean && one_line) {
                crashes.push(format!("{}: exit {code:?}: {}", args.join(" "), err.trim()));
            }
        }
    }
    assert!(crashes.is_empty(), "{}", crashes.join("\n"));
}
