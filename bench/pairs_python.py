"""Pair-generation throughput from Python: marsloc.PairGenerator on 1 and 2
threads, iterating batches of 512 (made on a background thread with the GIL
released), on the same DEM and settings as the Rust bench (80 x 80 maps,
noise + warp + occlusion). Run by bench/pairs.sh beside it.

Usage: python bench/pairs_python.py DEM [PAIRS]
"""

import sys
import time

import marsloc


def main() -> None:
    dem = sys.argv[1]
    count = int(sys.argv[2]) if len(sys.argv) > 2 else 20000
    batch = 512
    print("| measurement (from Python, same settings) | value |")
    print("|---|---|")
    for threads in (1, 2):
        gen = marsloc.PairGenerator([dem], None, seed=1, batch_size=batch, threads=threads)
        gen.batch(0, 64)  # warm up
        start = time.perf_counter()
        made = 0
        for local, _global, _distance in gen.batches(batches=(count + batch - 1) // batch):
            made += len(local)
        secs = time.perf_counter() - start
        label = "thread" if threads == 1 else "threads"
        print(f"| marsloc.PairGenerator pairs/s, {threads} {label} | {made / secs:.0f} |")


if __name__ == "__main__":
    main()
