"""Type stubs of the extension module (see marsloc/__init__.py for the API docs)."""

from os import PathLike
from typing import Iterator, Optional, Sequence, Tuple, Union

import numpy as np
import numpy.typing as npt

__version__: str

_Path = Union[str, PathLike]
_Batch = Tuple[npt.NDArray[np.float32], npt.NDArray[np.float32], npt.NDArray[np.float64]]

class Dem:
    @staticmethod
    def from_array(
        array: npt.NDArray[np.float32], resolution: float = 1.0, origin: Tuple[float, float] = (0.0, 0.0)
    ) -> Dem: ...
    @property
    def array(self) -> npt.NDArray[np.float32]: ...
    @property
    def shape(self) -> Tuple[int, int]: ...
    @property
    def transform(self) -> Tuple[float, float, float, float, float, float]: ...
    @property
    def resolution(self) -> float: ...
    @property
    def crs(self) -> Optional[str]: ...
    @property
    def nodata(self) -> Optional[float]: ...
    @property
    def bounds(self) -> Tuple[float, float, float, float]: ...
    def xy(self, row: float, col: float) -> Tuple[float, float]: ...
    def index(self, x: float, y: float) -> Tuple[int, int]: ...
    def write(self, path: _Path) -> None: ...

def read_dem(path: _Path, point_resolution: float = 1.0) -> Dem: ...
def synthesize(
    size: int,
    seed: int = 0,
    style: str = "default",
    resolution: float = 1.0,
    height: Optional[int] = None,
) -> Dem: ...

class Batches(Iterator[_Batch]):
    def __iter__(self) -> Batches: ...
    def __next__(self) -> _Batch: ...

class PairGenerator:
    def __init__(
        self,
        dems: Sequence[Union[Dem, _Path]],
        sim: Union[None, str, dict] = None,
        seed: int = 0,
        batch_size: int = 32,
        threads: int = 0,
    ) -> None: ...
    def batch(self, start: int, count: int) -> _Batch: ...
    def batches(self, start: int = 0, batches: Optional[int] = None, prefetch: int = 2) -> Batches: ...
    def __iter__(self) -> Batches: ...
    @property
    def local_cells(self) -> int: ...
    @property
    def global_cells(self) -> int: ...
    @property
    def batch_size(self) -> int: ...

class Fix:
    method: str
    x: float
    y: float
    col: float
    row: float
    score: float
    distinctiveness: float
    confidence: Optional[float]
    yaw_deg: Optional[float]
    accepted: bool
    reason: Optional[str]
    reject: Optional[str]
    resampled: Optional[Tuple[float, float]]
    evaluations: int
    search_ms: float
    score_map: Optional[npt.NDArray[np.float32]]
    score_map_step_m: Optional[float]

class Model:
    @staticmethod
    def load(dir: _Path, arithmetic: Optional[str] = None) -> Model: ...
    def predict(self, local: npt.NDArray[np.float32], global_: npt.NDArray[np.float32]) -> float: ...
    def embed(self, side: str, maps: npt.NDArray[np.float32]) -> npt.NDArray[np.float32]: ...
    @property
    def dir(self) -> str: ...
    @property
    def arithmetic(self) -> str: ...
    @property
    def cells(self) -> Tuple[int, int]: ...

def localize(
    local: Dem,
    dem: Dem,
    prior: Tuple[float, float],
    method: str,
    model: Optional[str],
    embeddings: Optional[str],
    window: float,
    search: str,
    min_score: Optional[float],
    accept_window_edge: bool,
    min_feature_fraction: Optional[float],
) -> Fix: ...
def evaluate(
    dem: Dem,
    methods: Sequence[str],
    count: int,
    seed: int,
    model: Optional[str],
    dense_model: Optional[str],
    window: Optional[float],
    sim: Union[None, str, dict],
    search: str,
    min_score: Optional[float],
    accept_window_edge: bool,
    min_feature_fraction: Optional[float],
) -> str: ...
