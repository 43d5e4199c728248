"""A PyTorch data source: marsloc's pair generator as an ``IterableDataset``.

Needs torch (not a dependency of marsloc)::

    from marsloc.torch import PairDataset
    loader = torch.utils.data.DataLoader(PairDataset(["gale.tif"], seed=1), batch_size=None)
    for local, global_, distance in loader:
        ...

Each item is one batch of tensors: local maps (B x 1 x L x L, NaN where
unseen), global patches (B x 1 x G x G) and distances (B, metres). With
several DataLoader workers, worker k takes batches k, k + n, k + 2n, ...,
so no pair is repeated and the stream stays reproducible.
"""

from __future__ import annotations

from typing import Iterator, Optional, Sequence, Tuple, Union

import torch
from torch.utils.data import IterableDataset, get_worker_info

from . import PairGenerator


class PairDataset(IterableDataset):
    """Batches of marsloc pairs as tensors (see the module docstring)."""

    def __init__(
        self,
        dems: Sequence[object],
        sim: Union[None, str, dict] = None,
        seed: int = 0,
        batch_size: int = 32,
        batches: Optional[int] = None,
        threads: int = 0,
    ) -> None:
        super().__init__()
        self.dems = list(dems)
        self.sim = sim
        self.seed = seed
        self.batch_size = batch_size
        self.batches = batches
        self.threads = threads

    def __iter__(self) -> Iterator[Tuple[torch.Tensor, torch.Tensor, torch.Tensor]]:
        info = get_worker_info()
        worker, workers = (0, 1) if info is None else (info.id, info.num_workers)
        generator = PairGenerator(
            self.dems, self.sim, seed=self.seed, batch_size=self.batch_size, threads=self.threads
        )
        k = worker
        while self.batches is None or k < self.batches:
            local, global_, distance = generator.batch(k * self.batch_size, self.batch_size)
            yield (
                torch.from_numpy(local).unsqueeze(1),
                torch.from_numpy(global_).unsqueeze(1),
                torch.from_numpy(distance),
            )
            k += workers
