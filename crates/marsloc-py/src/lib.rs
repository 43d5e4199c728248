//! `marsloc._marsloc`: the Python extension module (PyO3, abi3) behind the
//! `marsloc` package in `python/`.
//!
//! Everything here is a thin layer over `marsloc-core`: the readers, the
//! pair generator, the matchers and the evaluation are the CLI's own, so
//! the same inputs give the same arrays and fixes. Work that takes long runs
//! with the GIL released; calls that can run for minutes (evaluation, a
//! pair iterator waiting on its background thread) check for Ctrl-C. The
//! `python/marsloc/__init__.py` wrappers take Python-friendly arguments
//! (paths, arrays, dicts) and document the API.

use marsloc_core::engine::Engine;
use marsloc_core::engine::input::{global_input, local_input};
use marsloc_core::eval::{ReportSetup, orbital_map, simulate_cases};
use marsloc_core::io::{self, ReadOptions};
use marsloc_core::localize::{Acceptance, localize as core_localize};
use marsloc_core::matching::{Method, Models, load_matcher, matcher};
use marsloc_core::raster::{Crs, GeoTransform};
use marsloc_core::search::{Search, Strategy};
use marsloc_core::sim::pairs::{PairGenerator as CoreGenerator, PairMix, PairSource, SimConfig};
use marsloc_core::sim::terrain::{TerrainStyle, synthesize as synthesize_terrain};
use marsloc_core::{Error, Raster};
use numpy::{PyArray1, PyArray2, PyArrayMethods, PyReadonlyArray2, PyUntypedArrayMethods};
use pyo3::exceptions::{PyOSError, PyValueError};
use pyo3::prelude::*;
use pyo3::types::{PyDict, PyString};
use std::path::{Path, PathBuf};
use std::sync::mpsc::{Receiver, RecvTimeoutError, sync_channel};
use std::sync::{Arc, Mutex};
use std::time::Duration;

/// A core error as the Python exception a user expects: `OSError` for a
/// file that cannot be read or written, `ValueError` for everything else;
/// the message is the CLI's.
fn py_err(e: Error) -> PyErr {
    match e {
        Error::Io { .. } => PyOSError::new_err(e.to_string()),
        e => PyValueError::new_err(e.to_string()),
    }
}

/// A `ValueError` with `msg`.
fn value_err(msg: impl Into<String>) -> PyErr {
    PyValueError::new_err(msg.into())
}

/// A DEM: its elevations as a numpy array (rows from the north, NaN where
/// no data) and where it lies on the ground.
#[pyclass(module = "marsloc._marsloc", frozen)]
pub struct Dem {
    array: Py<PyArray2<f32>>,
    transform: GeoTransform,
    crs: Option<Crs>,
    nodata: Option<f64>,
    /// The file it was read from, so that `write` never overwrites it.
    source: Option<PathBuf>,
}

impl Dem {
    fn of(
        py: Python<'_>,
        raster: Raster,
        nodata: Option<f64>,
        source: Option<PathBuf>,
    ) -> PyResult<Self> {
        let (w, h) = (raster.width(), raster.height());
        let transform = *raster.transform();
        let crs = raster.crs().cloned();
        // The raster's own buffer becomes the array's: no copy.
        let array = PyArray1::from_vec(py, raster.into_data()).reshape([h, w])?;
        Ok(Self {
            array: array.unbind(),
            transform,
            crs,
            nodata,
            source,
        })
    }

    /// The DEM as a core raster (a copy of the array as it is now).
    fn raster(&self, py: Python<'_>) -> PyResult<Raster> {
        let a = self.array.bind(py).readonly();
        let [h, w] = [a.shape()[0], a.shape()[1]];
        let data = a.as_array().iter().copied().collect();
        Raster::new(w, h, data, self.transform)
            .map(|r| r.with_crs(self.crs.clone()))
            .map_err(py_err)
    }
}

#[pymethods]
impl Dem {
    /// A DEM from a 2-D float32 array (rows from the north) with square
    /// cells of `resolution` metres and its upper-left corner at `origin`.
    #[staticmethod]
    #[pyo3(signature = (array, resolution = 1.0, origin = (0.0, 0.0)))]
    fn from_array(
        py: Python<'_>,
        array: PyReadonlyArray2<'_, f32>,
        resolution: f64,
        origin: (f64, f64),
    ) -> PyResult<Self> {
        let gt = GeoTransform::new(origin.0, origin.1, resolution, resolution).map_err(py_err)?;
        let [h, w] = [array.shape()[0], array.shape()[1]];
        let data = array.as_array().iter().copied().collect();
        Self::of(py, Raster::new(w, h, data, gt).map_err(py_err)?, None, None)
    }

    /// The elevations, metres: rows from the north edge, NaN where no data.
    /// This is the DEM's own buffer, not a copy.
    #[getter]
    fn array<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray2<f32>> {
        self.array.bind(py).clone()
    }

    /// (rows, columns).
    #[getter]
    fn shape(&self, py: Python<'_>) -> (usize, usize) {
        let a = self.array.bind(py);
        (a.shape()[0], a.shape()[1])
    }

    /// The affine transform in GDAL order: (x of the upper-left corner,
    /// cell width, 0, y of the upper-left corner, 0, -cell height).
    #[getter]
    fn transform(&self) -> (f64, f64, f64, f64, f64, f64) {
        let t = &self.transform;
        (
            t.origin_x(),
            t.pixel_width(),
            0.0,
            t.origin_y(),
            0.0,
            -t.pixel_height(),
        )
    }

    /// Cell size, metres.
    #[getter]
    fn resolution(&self) -> f64 {
        self.transform.resolution_m()
    }

    /// The coordinate reference system as the file named it, or None.
    #[getter]
    fn crs(&self) -> Option<String> {
        self.crs.as_ref().map(|c| c.text.clone())
    }

    /// The file's no-data value (already NaN in `array`), or None.
    #[getter]
    fn nodata(&self) -> Option<f64> {
        self.nodata
    }

    /// (left, bottom, right, top) in world metres.
    #[getter]
    fn bounds(&self, py: Python<'_>) -> (f64, f64, f64, f64) {
        let (h, w) = self.shape(py);
        let (x0, y0) = self.transform.pixel_to_world(0.0, 0.0);
        let (x1, y1) = self.transform.pixel_to_world(w as f64, h as f64);
        (x0, y1, x1, y0)
    }

    /// World (x, y) of the centre of cell (`row`, `col`), as rasterio's
    /// `xy`.
    fn xy(&self, row: f64, col: f64) -> (f64, f64) {
        self.transform.pixel_to_world(col + 0.5, row + 0.5)
    }

    /// The (row, col) of the cell holding world (`x`, `y`), as rasterio's
    /// `index` (it may lie outside the DEM).
    fn index(&self, x: f64, y: f64) -> (i64, i64) {
        let (c, r) = self.transform.world_to_pixel(x, y);
        (r.floor() as i64, c.floor() as i64)
    }

    /// Writes the DEM (GeoTIFF, NPY or PNG by extension); never over the
    /// file it was read from.
    fn write(&self, py: Python<'_>, path: PathBuf) -> PyResult<()> {
        let inputs: Vec<&Path> = self.source.iter().map(PathBuf::as_path).collect();
        io::check_output(&path, &inputs).map_err(py_err)?;
        let raster = self.raster(py)?;
        py.detach(|| io::write_raster(&raster, &path))
            .map_err(py_err)
    }

    fn __repr__(&self, py: Python<'_>) -> String {
        let (h, w) = self.shape(py);
        format!(
            "Dem({w} x {h} cells at {} m, crs {})",
            self.resolution(),
            self.crs().unwrap_or_else(|| "unknown".into())
        )
    }
}

/// Reads a DEM (GeoTIFF, PDS3 `.IMG`, PLY point cloud rasterized at
/// `point_resolution` metres, NPY).
#[pyfunction]
#[pyo3(signature = (path, point_resolution = 1.0))]
fn read_dem(py: Python<'_>, path: PathBuf, point_resolution: f64) -> PyResult<Dem> {
    let opts = ReadOptions {
        point_resolution_m: point_resolution,
        ..ReadOptions::default()
    };
    let dem = py.detach(|| io::read_dem(&path, &opts)).map_err(py_err)?;
    Dem::of(py, dem.raster, dem.nodata, Some(path))
}

/// Synthesizes terrain, metres: `size` columns (and rows, unless `height`
/// is given) of `resolution` m in a named `style` (`default`, `varied`,
/// `mixed`, `patchy`), the same tiles as `marsloc sim terrain --style` and
/// training configs' `synth:`, `synthvar:`, `synthmix:` and `synthpatch:` names.
#[pyfunction]
#[pyo3(signature = (size, seed = 0, style = "default", resolution = 1.0, height = None))]
fn synthesize(
    py: Python<'_>,
    size: usize,
    seed: u64,
    style: &str,
    resolution: f64,
    height: Option<usize>,
) -> PyResult<Dem> {
    let style: TerrainStyle = style.parse().map_err(py_err)?;
    let cfg = style.config(size, height.unwrap_or(size), resolution, seed);
    let raster = py.detach(|| synthesize_terrain(&cfg)).map_err(py_err)?;
    Dem::of(py, raster, None, None)
}

/// Simulation settings from a dict or TOML text (None: the defaults).
fn sim_config(
    py: Python<'_>,
    sim: Option<&Bound<'_, PyAny>>,
    used: Option<&[&str]>,
) -> PyResult<Option<SimConfig>> {
    let Some(sim) = sim else {
        return Ok(None);
    };
    let text = if sim.is_instance_of::<PyString>() {
        sim.extract::<String>()?
    } else if sim.is_instance_of::<PyDict>() {
        let json: String = py
            .import("json")?
            .call_method1("dumps", (sim,))?
            .extract()?;
        let table: toml::Table =
            serde_json::from_str(&json).map_err(|e| value_err(format!("sim: {e}")))?;
        table.to_string()
    } else {
        return Err(value_err("sim must be a dict or TOML text"));
    };
    let cfg = match used {
        Some(used) => SimConfig::from_toml_using(&text, used, "evaluate"),
        None => SimConfig::from_toml(&text),
    };
    cfg.map(Some).map_err(|e| value_err(format!("sim: {e}")))
}

/// One batch of pairs as flat arrays: local maps, global patches, distances.
type FlatBatch = (Vec<f32>, Vec<f32>, Vec<f64>);

/// Makes training pairs on DEMs, exactly as `marsloc train` and `marsloc
/// dataset export` do: the same DEMs, settings and seed give the same pairs.
#[pyclass(module = "marsloc._marsloc", frozen)]
pub struct PairGenerator {
    source: Arc<PairMix>,
    pool: Arc<rayon::ThreadPool>,
    seed: u64,
    batch_size: usize,
    local_cells: usize,
    global_cells: usize,
}

impl PairGenerator {
    fn make(&self, start: u64, count: usize) -> marsloc_core::Result<FlatBatch> {
        make_batch(&self.source, &self.pool, self.seed, start, count)
    }
}

/// A batch as numpy: (count x L x L, count x G x G, count), no copies.
fn batch_to_numpy<'py>(
    py: Python<'py>,
    (local, global, distance): FlatBatch,
    l: usize,
    g: usize,
) -> PyResult<Bound<'py, pyo3::types::PyTuple>> {
    let n = distance.len();
    let local = PyArray1::from_vec(py, local).reshape([n, l, l])?;
    let global = PyArray1::from_vec(py, global).reshape([n, g, g])?;
    let distance = PyArray1::from_vec(py, distance);
    pyo3::types::PyTuple::new(
        py,
        [local.into_any(), global.into_any(), distance.into_any()],
    )
}

fn make_batch(
    source: &PairMix,
    pool: &rayon::ThreadPool,
    seed: u64,
    start: u64,
    count: usize,
) -> marsloc_core::Result<FlatBatch> {
    let pairs = pool.install(|| source.batch(seed, start, count))?;
    let mut out = (Vec::new(), Vec::new(), Vec::with_capacity(count));
    for p in pairs {
        out.0.extend_from_slice(&p.local);
        out.1.extend_from_slice(&p.global);
        out.2.push(p.distance_m);
    }
    Ok(out)
}

#[pymethods]
impl PairGenerator {
    /// Pairs on `dems` (Dem objects or paths; pair i comes from DEM
    /// i mod len(dems)), simulated as `sim` says (a dict or TOML text of
    /// SimConfig fields; None: the thesis's defaults), from `seed`.
    /// Batches are made on `threads` worker threads (0: all cores).
    #[new]
    #[pyo3(signature = (dems, sim = None, seed = 0, batch_size = 32, threads = 0))]
    fn new(
        py: Python<'_>,
        dems: &Bound<'_, PyAny>,
        sim: Option<&Bound<'_, PyAny>>,
        seed: u64,
        batch_size: usize,
        threads: usize,
    ) -> PyResult<Self> {
        if batch_size == 0 {
            return Err(value_err("batch_size must be at least 1"));
        }
        let cfg = sim_config(py, sim, None)?.unwrap_or_default();
        let mut rasters = Vec::new();
        for item in dems.try_iter()? {
            let item = item?;
            rasters.push(match item.cast::<Dem>() {
                Ok(d) => d.get().raster(py)?,
                Err(_) => read_dem(py, item.extract()?, 1.0)?.raster(py)?,
            });
        }
        if rasters.is_empty() {
            return Err(value_err("dems must name at least one DEM"));
        }
        let generators = py
            .detach(|| {
                rasters
                    .iter()
                    .map(|r| CoreGenerator::new(r, cfg.clone()))
                    .collect::<marsloc_core::Result<Vec<_>>>()
            })
            .map_err(py_err)?;
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(threads)
            .build()
            .map_err(|e| value_err(format!("threads: {e}")))?;
        Ok(Self {
            source: Arc::new(PairMix::new(generators).map_err(py_err)?),
            pool: Arc::new(pool),
            seed,
            batch_size,
            local_cells: cfg.local_size().cells,
            global_cells: cfg.global_size().cells,
        })
    }

    /// Pairs `start .. start + count` as (local, global, distance): float32
    /// arrays of count x L x L (NaN where unseen) and count x G x G, and
    /// float64 distances in metres.
    fn batch<'py>(
        &self,
        py: Python<'py>,
        start: u64,
        count: usize,
    ) -> PyResult<Bound<'py, pyo3::types::PyTuple>> {
        let flat = py.detach(|| self.make(start, count)).map_err(py_err)?;
        batch_to_numpy(py, flat, self.local_cells, self.global_cells)
    }

    /// Consecutive batches of `batch_size` pairs from pair `start`
    /// (`batches` of them, or without end), each made on a background
    /// thread while the previous one is used.
    #[pyo3(signature = (start = 0, batches = None, prefetch = 2))]
    fn batches(&self, start: u64, batches: Option<u64>, prefetch: usize) -> Batches {
        let (tx, rx) = sync_channel(prefetch.max(1));
        let (source, pool, seed, size) = (
            self.source.clone(),
            self.pool.clone(),
            self.seed,
            self.batch_size,
        );
        std::thread::spawn(move || {
            let mut k = 0u64;
            while batches.is_none_or(|n| k < n) {
                let b = make_batch(&source, &pool, seed, start + k * size as u64, size);
                let failed = b.is_err();
                // The iterator was dropped: stop.
                if tx.send(b).is_err() || failed {
                    break;
                }
                k += 1;
            }
        });
        Batches {
            rx: Mutex::new(Some(rx)),
            local_cells: self.local_cells,
            global_cells: self.global_cells,
        }
    }

    fn __iter__(&self) -> Batches {
        self.batches(0, None, 2)
    }

    /// Cells per side of the local maps.
    #[getter]
    fn local_cells(&self) -> usize {
        self.local_cells
    }

    /// Cells per side of the global patches.
    #[getter]
    fn global_cells(&self) -> usize {
        self.global_cells
    }

    /// Pairs per batch of the iterator.
    #[getter]
    fn batch_size(&self) -> usize {
        self.batch_size
    }
}

/// An iterator over a generator's batches, made on a background thread.
#[pyclass(module = "marsloc._marsloc", frozen)]
pub struct Batches {
    /// Taken out while a call waits on it (so that the wait can release
    /// the GIL), put back after.
    rx: Mutex<Option<Receiver<marsloc_core::Result<FlatBatch>>>>,
    local_cells: usize,
    global_cells: usize,
}

#[pymethods]
impl Batches {
    fn __iter__(slf: Bound<'_, Self>) -> Bound<'_, Self> {
        slf
    }

    fn __next__<'py>(&self, py: Python<'py>) -> PyResult<Option<Bound<'py, pyo3::types::PyTuple>>> {
        let mut slot = self.rx.lock().unwrap_or_else(|e| e.into_inner());
        let Some(mut rx) = slot.take() else {
            return Ok(None);
        };
        loop {
            let (back, got) = py.detach(move || {
                let got = rx.recv_timeout(Duration::from_millis(100));
                (rx, got)
            });
            rx = back;
            match got {
                Ok(batch) => {
                    *slot = Some(rx);
                    let flat = batch.map_err(py_err)?;
                    return batch_to_numpy(py, flat, self.local_cells, self.global_cells).map(Some);
                }
                Err(RecvTimeoutError::Timeout) => {
                    if let Err(e) = py.check_signals() {
                        *slot = Some(rx);
                        return Err(e);
                    }
                }
                Err(RecvTimeoutError::Disconnected) => return Ok(None),
            }
        }
    }
}

/// The answer of one localization (the CLI's `--json` fix, as attributes).
#[pyclass(module = "marsloc._marsloc", frozen, get_all)]
pub struct Fix {
    /// The method.
    method: String,
    /// Best position, world x (east), metres.
    x: f64,
    /// Best position, world y (north), metres.
    y: f64,
    /// Best position, column in the orbital map.
    col: f64,
    /// Best position, row in the orbital map.
    row: f64,
    /// Score of the best candidate.
    score: f32,
    /// How much the best peak stands out from the next-best place.
    distinctiveness: f32,
    /// The matcher's own confidence (dense), or None.
    confidence: Option<f32>,
    /// The yaw that matched best, degrees (yaw search), or None.
    yaw_deg: Option<f64>,
    /// True when every acceptance rule passed.
    accepted: bool,
    /// Why it was rejected (a sentence), or None.
    reason: Option<String>,
    /// The rejection's short name (`observed`, `relief`, `score`, ...), or None.
    reject: Option<String>,
    /// (from_m, to_m) when the local map was resampled, or None.
    resampled: Option<(f64, f64)>,
    /// Candidates scored.
    evaluations: usize,
    /// Search time, milliseconds.
    search_ms: f64,
    /// The full search's score map (rows from the north), or None.
    score_map: Option<Py<PyArray2<f32>>>,
    /// Distance between score-map candidates, metres.
    score_map_step_m: Option<f64>,
}

#[pymethods]
impl Fix {
    fn __repr__(&self) -> String {
        format!(
            "Fix({}: ({:.2}, {:.2}), score {:.3}, {})",
            self.method,
            self.x,
            self.y,
            self.score,
            match &self.reason {
                None => "accepted".to_string(),
                Some(r) => format!("rejected: {r}"),
            }
        )
    }
}

/// A search by name, with the CLI's default settings.
fn search_named(name: &str, seed: u64) -> PyResult<Search> {
    Ok(Search::new(Strategy::named(name, seed).map_err(py_err)?))
}

/// The core of `marsloc.localize` (see its docstring).
#[pyfunction]
#[allow(clippy::too_many_arguments)]
#[pyo3(signature = (local, dem, prior, method, model, embeddings, window, search, min_score, accept_window_edge, min_feature_fraction))]
fn localize(
    py: Python<'_>,
    local: &Dem,
    dem: &Dem,
    prior: (f64, f64),
    method: &str,
    model: Option<PathBuf>,
    embeddings: Option<PathBuf>,
    window: f64,
    search: &str,
    min_score: Option<f32>,
    accept_window_edge: bool,
    min_feature_fraction: Option<f64>,
) -> PyResult<Fix> {
    let method: Method = method.parse().map_err(py_err)?;
    let search = search_named(search, 0)?;
    let (local, global) = (local.raster(py)?, dem.raster(py)?);
    let acceptance = Acceptance::with_options(min_score, accept_window_edge, min_feature_fraction)
        .map_err(py_err)?;
    let (fix, map) = py
        .detach(|| {
            let m = load_matcher(method, model.as_deref(), embeddings.as_deref(), &global)?;
            search.check_for(m.as_ref())?;
            core_localize(
                m.as_ref(),
                &local,
                &global,
                prior,
                window,
                &search,
                &acceptance,
            )
        })
        .map_err(py_err)?;
    let (score_map, score_map_step_m) = match map {
        Some(m) => (
            Some(
                PyArray1::from_vec(py, m.scores)
                    .reshape([m.size, m.size])?
                    .unbind(),
            ),
            Some(m.step_m),
        ),
        None => (None, None),
    };
    Ok(Fix {
        method: fix.method,
        x: fix.x,
        y: fix.y,
        col: fix.col,
        row: fix.row,
        score: fix.score,
        distinctiveness: fix.distinctiveness,
        confidence: fix.confidence,
        yaw_deg: fix.yaw_deg,
        accepted: fix.accepted,
        reject: fix.reason.as_ref().map(|r| r.kind().to_string()),
        reason: fix.reason.map(|r| r.to_string()),
        resampled: fix.resampled.map(|r| (r.from_m, r.to_m)),
        evaluations: fix.evaluations,
        search_ms: fix.search_ms,
        score_map,
        score_map_step_m,
    })
}

/// The core of `marsloc.evaluate`: the report as JSON text.
#[pyfunction]
#[allow(clippy::too_many_arguments)]
#[pyo3(signature = (dem, methods, count, seed, model, dense_model, window, sim, search, min_score, accept_window_edge, min_feature_fraction))]
fn evaluate(
    py: Python<'_>,
    dem: &Dem,
    methods: Vec<String>,
    count: usize,
    seed: u64,
    model: Option<PathBuf>,
    dense_model: Option<PathBuf>,
    window: Option<f64>,
    sim: Option<&Bound<'_, PyAny>>,
    search: &str,
    min_score: Option<f32>,
    accept_window_edge: bool,
    min_feature_fraction: Option<f64>,
) -> PyResult<String> {
    if count == 0 {
        return Err(value_err("count must be at least 1"));
    }
    let acceptance = Acceptance::with_options(min_score, accept_window_edge, min_feature_fraction)
        .map_err(py_err)?;
    let methods: Vec<Method> = methods
        .iter()
        .map(|m| m.parse().map_err(py_err))
        .collect::<PyResult<_>>()?;
    let search = search_named(search, seed)?;
    let dem = dem.raster(py)?;
    let sim = match sim_config(py, sim, Some(marsloc_core::eval::SIM_FIELDS))? {
        Some(s) => s,
        None => SimConfig::for_dem(&dem),
    };
    let window = window.unwrap_or(100.0 * sim.global_resolution_m.unwrap_or(dem.resolution_m()));
    let models = Models::of(model.as_deref(), dense_model.as_deref(), None);
    models.check_search(&methods, &search).map_err(py_err)?;
    let interrupted = Mutex::new(None);
    let text = py.detach(|| -> marsloc_core::Result<String> {
        let cases = simulate_cases(&dem, &sim, count, window, seed)?;
        let dem = orbital_map(dem, &sim)?;
        let matchers = methods
            .iter()
            .map(|&m| matcher(m, &models, &dem))
            .collect::<marsloc_core::Result<Vec<_>>>()?;
        let refs: Vec<&dyn marsloc_core::matching::Matcher> =
            matchers.iter().map(|m| m.as_ref()).collect();
        let setup = ReportSetup {
            acceptance,
            ..ReportSetup::new(
                "array",
                &marsloc_core::eval::simulated_description(&sim, count),
                search,
                window,
                seed,
                Some(&sim),
                models.infos(&methods)?,
            )?
        };
        let result = marsloc_core::eval::evaluate(
            &dem,
            &cases,
            &refs,
            &search,
            window,
            seed,
            &setup.acceptance,
            0,
            |_| {
                // Ctrl-C: Python's handler only runs with the GIL held.
                Python::attach(|py| match py.check_signals() {
                    Ok(()) => Ok(()),
                    Err(e) => {
                        *interrupted.lock().unwrap_or_else(|p| p.into_inner()) = Some(e);
                        Err(Error::invalid("interrupted"))
                    }
                })
            },
        )?;
        Ok(result.json(&setup).to_string())
    });
    if let Some(e) = interrupted.into_inner().unwrap_or_else(|p| p.into_inner()) {
        return Err(e);
    }
    text.map_err(py_err)
}

/// A trained Siamese network (`marsloc train`), on the onboard engine.
#[pyclass(module = "marsloc._marsloc", frozen)]
pub struct Model {
    engine: Mutex<Engine>,
    dir: PathBuf,
}

#[pymethods]
impl Model {
    /// Loads a model directory written by `marsloc train`. `arithmetic`
    /// ("f32" or "int8") overrides the default: int8 for a model exported
    /// with int8 weights, f32 otherwise.
    #[staticmethod]
    #[pyo3(signature = (dir, arithmetic=None))]
    fn load(py: Python<'_>, dir: PathBuf, arithmetic: Option<&str>) -> PyResult<Self> {
        let arithmetic = match arithmetic {
            None => None,
            Some("f32") => Some(marsloc_core::engine::Arithmetic::F32),
            Some("int8") => Some(marsloc_core::engine::Arithmetic::Int8),
            Some(other) => {
                return Err(value_err(format!(
                    "arithmetic must be \"f32\" or \"int8\", got {other:?}"
                )));
            }
        };
        let engine = py.detach(|| Engine::load(&dir)).map_err(py_err)?;
        let engine = match arithmetic {
            Some(a) => engine.with_arithmetic(a),
            None => engine,
        };
        Ok(Self {
            engine: Mutex::new(engine),
            dir,
        })
    }

    /// The predicted distance, metres, between a local map (L x L, NaN
    /// where unseen) and an orbital patch (G x G), prepared as the CLI's
    /// `predict` prepares them (means removed, the patch's no-data
    /// inpainted), so raw crops and `PairGenerator` arrays both work.
    fn predict(
        &self,
        py: Python<'_>,
        local: PyReadonlyArray2<'_, f32>,
        global: PyReadonlyArray2<'_, f32>,
    ) -> PyResult<f32> {
        let (l, g) = self.cells();
        let local = prepared(&local, l, "local", false)?;
        let global = prepared(&global, g, "global", true)?;
        py.detach(|| self.lock().predict(&local, &global))
            .map_err(py_err)
    }

    /// The embeddings of a batch of maps (N x C x C) through the "local"
    /// or "global" branch, as an N x D float32 array (maps prepared as in
    /// `predict`).
    fn embed<'py>(
        &self,
        py: Python<'py>,
        side: &str,
        maps: numpy::PyReadonlyArray3<'_, f32>,
    ) -> PyResult<Bound<'py, PyArray2<f32>>> {
        let side = match side {
            "local" => marsloc_core::engine::Side::Local,
            "global" => marsloc_core::engine::Side::Global,
            other => {
                return Err(value_err(format!(
                    "side must be \"local\" or \"global\", got {other:?}"
                )));
            }
        };
        let (c, dim) = {
            let e = self.lock();
            (e.cells(side), e.embedding_len(side))
        };
        let shape = maps.shape().to_vec();
        if shape[1] != c || shape[2] != c {
            return Err(value_err(format!(
                "maps are {} x {} cells; the {} branch takes {c} x {c}",
                shape[1],
                shape[2],
                if matches!(side, marsloc_core::engine::Side::Local) {
                    "local"
                } else {
                    "global"
                }
            )));
        }
        let is_global = matches!(side, marsloc_core::engine::Side::Global);
        let all = maps.as_array();
        let mut data = Vec::with_capacity(shape[0] * c * c);
        for k in 0..shape[0] {
            let one = all
                .index_axis(numpy::ndarray::Axis(0), k)
                .iter()
                .copied()
                .collect();
            data.extend(prepare_map(one, c, is_global)?);
        }
        let mut out = vec![0.0; shape[0] * dim];
        py.detach(|| self.lock().embed(side, &data, &mut out))
            .map_err(py_err)?;
        PyArray1::from_vec(py, out).reshape([shape[0], dim])
    }

    /// The model directory.
    #[getter]
    fn dir(&self) -> PathBuf {
        self.dir.clone()
    }

    /// How its pointwise layers compute: "f32" or "int8".
    #[getter]
    fn arithmetic(&self) -> &'static str {
        self.lock().arithmetic().name()
    }

    /// (local cells, global cells) per side of the maps it takes.
    #[getter]
    fn cells(&self) -> (usize, usize) {
        let e = self.lock();
        (
            e.cells(marsloc_core::engine::Side::Local),
            e.cells(marsloc_core::engine::Side::Global),
        )
    }
}

impl Model {
    fn lock(&self) -> std::sync::MutexGuard<'_, Engine> {
        // Every engine call overwrites its arenas before reading them, so a
        // panic that poisoned the lock left nothing to trust or distrust.
        self.engine.lock().unwrap_or_else(|e| e.into_inner())
    }
}

/// One map checked against the branch's size and prepared for it.
fn prepared(
    map: &PyReadonlyArray2<'_, f32>,
    cells: usize,
    name: &str,
    global: bool,
) -> PyResult<Vec<f32>> {
    let [h, w] = [map.shape()[0], map.shape()[1]];
    if w != cells || h != cells {
        return Err(value_err(format!(
            "{name}: the map is {w} x {h} cells; the model takes {cells} x {cells}"
        )));
    }
    prepare_map(map.as_array().iter().copied().collect(), cells, global)
}

/// One `cells` x `cells` map as a branch takes it: a local map's mean
/// removed, or an orbital patch inpainted and its mean removed.
fn prepare_map(values: Vec<f32>, cells: usize, global: bool) -> PyResult<Vec<f32>> {
    let gt = GeoTransform::with_resolution(1.0).map_err(py_err)?;
    let r = Raster::new(cells, cells, values, gt).map_err(py_err)?;
    if global {
        global_input(&r)
    } else {
        local_input(&r)
    }
    .map_err(py_err)
}

/// The extension module.
#[pymodule]
fn _marsloc(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add("__version__", env!("CARGO_PKG_VERSION"))?;
    m.add_class::<Dem>()?;
    m.add_class::<PairGenerator>()?;
    m.add_class::<Batches>()?;
    m.add_class::<Fix>()?;
    m.add_class::<Model>()?;
    m.add_function(wrap_pyfunction!(read_dem, m)?)?;
    m.add_function(wrap_pyfunction!(synthesize, m)?)?;
    m.add_function(wrap_pyfunction!(localize, m)?)?;
    m.add_function(wrap_pyfunction!(evaluate, m)?)?;
    Ok(())
}
