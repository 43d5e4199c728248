"""marsloc from Python: where is the rover on the orbital map?

The Rust library behind the ``marsloc`` CLI, with numpy arrays in and out:

- :func:`read_dem` reads any DEM the CLI reads (GeoTIFF, PDS3 ``.IMG``,
  PLY point clouds, NPY) into a :class:`Dem`, whose ``array`` is the
  raster itself, not a copy; :func:`synthesize` makes terrain in the
  styles of ``marsloc sim terrain --style`` (the training tiles
  ``synth:``, ``synthvar:``, ``synthmix:`` and ``synthpatch:``).
- :class:`PairGenerator` makes the training pairs of ``marsloc train`` and
  ``marsloc dataset export`` (same seed, same pairs) on background threads,
  without holding the GIL.
- :func:`localize` finds a local map on a DEM with any method
  (``ncc``, ``census``, ``dense``, ``nn``) and returns a :class:`Fix`.
- :func:`evaluate` localizes many simulated local maps and returns the
  report that ``marsloc evaluate`` writes as ``report.json``.
- :class:`Model` loads a trained Siamese network for predictions.

Errors are :class:`ValueError` (bad arguments or files) or :class:`OSError`
(files that cannot be read or written), with the CLI's one-line messages.
"""

from __future__ import annotations

from typing import Any, Iterable, Optional, Sequence, Tuple, Union

import numpy as np

from . import _marsloc
from ._marsloc import Dem, Fix, Model, PairGenerator, __version__, read_dem, synthesize

__all__ = [
    "Dem",
    "Fix",
    "Model",
    "PairGenerator",
    "evaluate",
    "localize",
    "read_dem",
    "synthesize",
    "__version__",
]

_DemLike = Union[Dem, str, "np.ndarray"]


def _as_dem(value: Any, resolution: Optional[float], name: str) -> Dem:
    """A Dem from a Dem, a path or a 2-D array (placed at the origin)."""
    if isinstance(value, Dem):
        return value
    if isinstance(value, (str, bytes)) or hasattr(value, "__fspath__"):
        return read_dem(value)
    array = np.asarray(value, dtype=np.float32)
    if array.ndim != 2:
        raise ValueError(f"{name} must be a Dem, a path or a 2-D array, got {array.ndim} dimensions")
    if resolution is None:
        raise ValueError(f"{name} is an array: give its cell size (local_resolution=...)")
    return Dem.from_array(array, resolution=resolution)


def localize(
    local: _DemLike,
    dem: _DemLike,
    prior: Tuple[float, float],
    *,
    method: str = "census",
    model: Optional[str] = None,
    embeddings: Optional[str] = None,
    window: float = 100.0,
    search: str = "full",
    local_resolution: Optional[float] = None,
    min_score: Optional[float] = None,
    accept_window_edge: bool = False,
    min_feature_fraction: Optional[float] = None,
) -> Fix:
    """Localizes ``local`` on ``dem`` around ``prior`` (world x, y in metres).

    ``local`` may be a :class:`Dem`, a path or a 2-D array (then
    ``local_resolution`` gives its cell size; default the DEM's). Any cell
    size works: it is resampled to what the method needs, and the fix's
    ``resampled`` says so. ``method`` is ``ncc``, ``census``, ``dense`` or
    ``nn`` (the last two need ``model``, a model directory);
    ``embeddings`` is a cache made by ``marsloc embed``. ``search`` is
    ``full``, ``coarse`` or ``particles``. ``min_score``,
    ``accept_window_edge`` and ``min_feature_fraction`` (GA SLAM's
    feature criterion; 0 turns it off) are the CLI's acceptance options.
    Gives the CLI's fix for the same inputs.
    """
    dem = _as_dem(dem, None, "dem")
    local = _as_dem(local, local_resolution or dem.resolution, "local")
    return _marsloc.localize(
        local,
        dem,
        (float(prior[0]), float(prior[1])),
        method,
        None if model is None else str(model),
        None if embeddings is None else str(embeddings),
        float(window),
        search,
        min_score,
        accept_window_edge,
        min_feature_fraction,
    )


def evaluate(
    dem: _DemLike,
    *,
    methods: Sequence[str] = ("ncc", "census"),
    count: int = 100,
    seed: int = 0,
    model: Optional[str] = None,
    dense_model: Optional[str] = None,
    window: Optional[float] = None,
    sim: Union[None, str, dict] = None,
    search: str = "full",
    min_score: Optional[float] = None,
    accept_window_edge: bool = False,
    min_feature_fraction: Optional[float] = None,
    as_frame: bool = False,
) -> Any:
    """Localizes ``count`` simulated local maps with each method.

    Returns the report ``marsloc evaluate`` writes as ``report.json`` (a
    dict: ``summary`` per method, ``fixes`` per case, the setup), or with
    ``as_frame=True`` a pandas DataFrame of the fixes (pandas must be
    installed). ``sim`` is a dict or TOML text of the simulation fields
    evaluate uses. The acceptance options are :func:`localize`'s. Ctrl-C
    stops it.
    """
    import json

    dem = _as_dem(dem, None, "dem")
    text = _marsloc.evaluate(
        dem,
        list(methods),
        int(count),
        int(seed),
        None if model is None else str(model),
        None if dense_model is None else str(dense_model),
        window,
        sim,
        search,
        min_score,
        accept_window_edge,
        min_feature_fraction,
    )
    report = json.loads(text)
    if not as_frame:
        return report
    try:
        import pandas as pd
    except ImportError as e:
        raise ImportError("evaluate(as_frame=True) needs pandas: pip install pandas") from e
    return pd.DataFrame(report["fixes"])
