"""The Python package against the CLI: same arrays, same fixes, clear errors."""

import json
import pathlib
import subprocess

import numpy as np
import pytest

import marsloc

GALE = "gale_hirise_1m.tif"


def run(cli, *args):
    out = subprocess.run([cli, *map(str, args)], capture_output=True, text=True)
    assert out.returncode == 0, out.stderr
    return out.stdout


def test_read_dem_exposes_the_raster_without_a_copy(data):
    dem = marsloc.read_dem(data / GALE)
    assert dem.shape == (337, 348)
    assert dem.array.dtype == np.float32 and dem.array.shape == dem.shape
    assert dem.resolution == 1.0
    x0, pw, _, y0, _, nh = dem.transform
    assert (pw, nh) == (1.0, -1.0)
    assert dem.bounds == (x0, y0 - 337, x0 + 348, y0)
    # Two reads of the attribute are one buffer: a write shows through.
    a = dem.array
    a[3, 4] = 123.0
    assert dem.array[3, 4] == 123.0
    # rasterio's xy / index: the centre of a cell and back.
    x, y = dem.xy(10, 20)
    assert (x, y) == (x0 + 20.5, y0 - 10.5)
    assert dem.index(x, y) == (10, 20)
    assert "EPSG" in (marsloc.read_dem(data / "quebec_lidar_points.ply").crs or "")


def test_synthesize_gives_the_clis_tiles(cli, tmp_path):
    for style in ["default", "varied", "mixed", "patchy"]:
        out = tmp_path / f"{style}.tif"
        run(cli, "sim", "terrain", "--size", 80, "--height", 60, "--seed", 9, "--style", style, "-o", out)
        dem = marsloc.synthesize(80, seed=9, style=style, height=60)
        assert dem.shape == (60, 80)
        np.testing.assert_array_equal(dem.array, marsloc.read_dem(out).array)
    with pytest.raises(ValueError, match="expected one of `default`, `varied`, `mixed`, `patchy`"):
        marsloc.synthesize(80, style="rough")


def test_write_round_trips_and_never_overwrites_its_input(data, tmp_path):
    dem = marsloc.read_dem(data / GALE)
    out = tmp_path / "copy.tif"
    dem.write(out)
    back = marsloc.read_dem(out)
    np.testing.assert_array_equal(back.array, dem.array)
    assert back.transform == dem.transform
    with pytest.raises(ValueError, match="input"):
        back.write(out)


def test_pairs_equal_the_clis_export(cli, data, tmp_path):
    sim = {"map_length_m": 32.0, "shift_std_m": 6.0}
    toml = tmp_path / "sim.toml"
    toml.write_text("map_length_m = 32.0\nshift_std_m = 6.0\n")
    run(cli, "dataset", "export", "--dem", data / GALE, "--count", 10, "--seed", 7,
        "--config", toml, "-o", tmp_path / "export")
    gen = marsloc.PairGenerator([data / GALE], sim, seed=7, batch_size=4)
    local, global_, distance = gen.batch(0, 10)
    assert local.shape == (10, 32, 32) and global_.shape == (10, 32, 32)
    np.testing.assert_array_equal(local, np.load(tmp_path / "export" / "local.npy"))
    np.testing.assert_array_equal(global_, np.load(tmp_path / "export" / "global.npy"))
    rows = (tmp_path / "export" / "pairs.csv").read_text().splitlines()[1:]
    np.testing.assert_allclose(distance, [float(r.split(",")[-1]) for r in rows], atol=1e-4)
    # The iterator gives the same pairs, batch after batch, from a background thread.
    batches = gen.batches(batches=2)
    first, second = next(batches), next(batches)
    np.testing.assert_array_equal(first[0], local[:4])
    np.testing.assert_array_equal(second[1], global_[4:8])
    with pytest.raises(StopIteration):
        next(batches)
    # A Dem object works as well as a path.
    same = marsloc.PairGenerator([marsloc.read_dem(data / GALE)], sim, seed=7)
    np.testing.assert_array_equal(same.batch(0, 10)[0], local)


def test_localize_gives_the_clis_fix(cli, data, tmp_path):
    dem = marsloc.read_dem(data / GALE)
    x0, _, _, y0, _, _ = dem.transform
    truth = (x0 + 182.0, y0 - 179.0)
    r, c = dem.index(*truth)
    crop = dem.array[r - 40 : r + 40, c - 40 : c + 40].copy()
    local = marsloc.Dem.from_array(crop, resolution=1.0, origin=(truth[0] - 40, truth[1] + 40))
    local.write(tmp_path / "local.tif")
    prior = (x0 + 170.0, y0 - 170.0)
    for method in ("ncc", "census"):
        fix = marsloc.localize(local, dem, prior, method=method)
        cli_fix = json.loads(run(cli, "localize", "--dem", data / GALE, "--local", tmp_path / "local.tif",
                                 "--prior", f"{prior[0]},{prior[1]}", "--method", method, "--json"))
        assert (fix.x, fix.y, fix.accepted) == (cli_fix["x"], cli_fix["y"], cli_fix["accepted"])
        assert fix.score == pytest.approx(cli_fix["score"], abs=1e-6)
        assert fix.accepted and abs(fix.x - truth[0]) < 1.5 and abs(fix.y - truth[1]) < 1.5
        assert fix.score_map.shape == (100, 100)
    # An array works too, at the DEM's cells unless told; another cell size is resampled.
    fine = np.kron(crop, np.ones((2, 2), np.float32))
    fix = marsloc.localize(fine, dem, prior, local_resolution=0.5)
    assert fix.resampled == (0.5, 1.0) and fix.accepted


def test_bad_arguments_raise_with_the_clis_messages(data, tmp_path):
    with pytest.raises(OSError, match="nope.tif"):
        marsloc.read_dem(tmp_path / "nope.tif")
    dem = marsloc.read_dem(data / GALE)
    x0, _, _, y0, _, _ = dem.transform
    local = dem.array[100:180, 100:180]
    with pytest.raises(ValueError, match='unknown method "sift"'):
        marsloc.localize(local, dem, (x0 + 150, y0 - 150), method="sift")
    with pytest.raises(ValueError, match="needs --model"):
        marsloc.localize(local, dem, (x0 + 150, y0 - 150), method="dense")
    with pytest.raises(ValueError, match="outside"):
        marsloc.localize(local, dem, (0.0, 0.0))
    with pytest.raises(ValueError, match="sim"):
        marsloc.PairGenerator([dem], {"map_lenght_m": 3.0})
    with pytest.raises(ValueError, match="shift_std_m is not used by evaluate"):
        marsloc.evaluate(dem, count=2, sim={"shift_std_m": 3.0})
    with pytest.raises(ValueError, match="min_feature_fraction must be a fraction from 0 to 1"):
        marsloc.localize(local, dem, (x0 + 150, y0 - 150), min_feature_fraction=2.0)
    with pytest.raises(ValueError, match="2-D"):
        marsloc.localize(np.zeros(5), dem, (x0 + 150, y0 - 150))
    # Refused before any case is simulated: a million would take hours.
    dense = pathlib.Path(__file__).resolve().parents[2] / "models" / "dense"
    with pytest.raises(ValueError, match="the coarse search makes no score map"):
        marsloc.evaluate(dem, methods=["dense"], dense_model=str(dense), count=1_000_000, search="coarse")


def test_evaluate_returns_the_report(data):
    report = marsloc.evaluate(data / GALE, methods=["census"], count=4, seed=3)
    (census,) = report["summary"]
    assert census["method"] == "census" and census["fixes"] == 4
    assert census["median_m"] < 2.0
    assert len(report["fixes"]) == 4
    lenient = marsloc.evaluate(data / GALE, methods=["census"], count=2, seed=3, min_feature_fraction=0.0)
    assert lenient["acceptance"]["min_feature_fraction"] == 0.0
    assert report["acceptance"]["min_feature_fraction"] == 0.05
    try:
        import pandas  # noqa: F401
    except ImportError:
        with pytest.raises(ImportError, match="pandas"):
            marsloc.evaluate(data / GALE, methods=["census"], count=2, as_frame=True)
    else:
        frame = marsloc.evaluate(data / GALE, methods=["census"], count=2, as_frame=True)
        assert len(frame) == 2


def test_model_predicts_on_generated_pairs(data):
    root = pathlib.Path(__file__).resolve().parents[2] / "models" / "shipped"
    model = marsloc.Model.load(root)
    l, g = model.cells
    gen = marsloc.PairGenerator([data / GALE], {"map_length_m": float(l)}, seed=1)
    local, global_, _ = gen.batch(0, 2)
    d = model.predict(local[0], global_[0])
    assert np.isfinite(d)
    e = model.embed("global", global_)
    assert e.shape[0] == 2 and np.isfinite(e).all()
    with pytest.raises(ValueError, match="takes 80 x 80"):
        model.predict(local[0][:10, :10], global_[0])
    # The same weights in int8 arithmetic predict within a metre.
    assert model.arithmetic == "f32"
    q = marsloc.Model.load(root, arithmetic="int8")
    assert q.arithmetic == "int8"
    assert abs(q.predict(local[0], global_[0]) - d) < 1.0
    with pytest.raises(ValueError, match="arithmetic"):
        marsloc.Model.load(root, arithmetic="int4")


def test_torch_dataset_yields_tensor_batches(data):
    torch = pytest.importorskip("torch")
    from marsloc.torch import PairDataset

    ds = PairDataset([data / GALE], {"map_length_m": 32.0}, seed=2, batch_size=3, batches=2)
    items = list(ds)
    assert len(items) == 2
    local, global_, distance = items[0]
    assert local.shape == (3, 1, 32, 32) and distance.dtype == torch.float64


def test_ctrl_c_stops_a_long_evaluation(data):
    import signal
    import sys
    import time

    script = (
        "import signal, marsloc\n"
        "signal.signal(signal.SIGINT, signal.default_int_handler)\n"
        "print('started', flush=True)\n"
        "try:\n"
        f"    marsloc.evaluate({str(data / GALE)!r}, methods=['census'], count=5000, seed=1)\n"
        "    print('finished')\n"
        "except KeyboardInterrupt:\n"
        "    print('interrupted')\n"
    )
    child = subprocess.Popen([sys.executable, "-c", script], stdout=subprocess.PIPE, text=True)
    assert child.stdout.readline().strip() == "started"
    time.sleep(2.0)
    child.send_signal(signal.SIGINT)
    # 5,000 census fixes take minutes; the interrupt ends it at the next fix.
    out, _ = child.communicate(timeout=60)
    assert out.strip() == "interrupted"
