"""Where the thesis network's distance error lies, pair by pair.

Draws simulated pairs from one DEM with marsloc's own pair generator and
predicts each with the onboard engine, then prints the correlation and MAE
of the predictions (1) with each part of the simulated sensor switched
off, (2) by true distance and (3) by the orbital patch's relief (its
fraction of cells steeper than 0.1, in quarters).

    python experiments/error_by_pair/error_by_pair.py DEM MODEL [PAIRS] [SEED]
"""

import sys

import numpy as np

import marsloc


def predict(model, local, global_):
    return np.array([model.predict(local[i], global_[i]) for i in range(len(local))])


def summary(p, d):
    return f"r {np.corrcoef(p, d)[0, 1]:.3f}  MAE {np.mean(np.abs(p - d)):5.2f} m"


def relief(patch):
    filled = np.where(np.isfinite(patch), patch, np.nanmean(patch))
    gy, gx = np.gradient(filled)
    return np.mean(np.hypot(gx, gy) > 0.1)


def main():
    if len(sys.argv) < 3:
        sys.exit(__doc__)
    dem = marsloc.read_dem(sys.argv[1])
    model = marsloc.Model.load(sys.argv[2])
    n = int(sys.argv[3]) if len(sys.argv) > 3 else 800
    seed = int(sys.argv[4]) if len(sys.argv) > 4 else 11

    print(f"{n} pairs of {sys.argv[1]}, seed {seed}, model {sys.argv[2]}")
    print("\nthe simulated sensor:")
    for name, sim in [
        ("as trained (noise, occlusion, warp)", {}),
        ("no noise", {"noise_m": 0.0}),
        ("no occlusion", {"occlusion": False}),
        ("no perspective warp", {"perspective_scale": 0.0}),
        ("none of the three", {"noise_m": 0.0, "occlusion": False, "perspective_scale": 0.0}),
    ]:
        gen = marsloc.PairGenerator([dem], sim=sim, seed=seed, batch_size=n, threads=1)
        local, global_, d = gen.batch(0, n)
        print(f"  {name:38s} {summary(predict(model, local, global_), d)}")

    gen = marsloc.PairGenerator([dem], seed=seed, batch_size=n, threads=1)
    local, global_, d = gen.batch(0, n)
    p = predict(model, local, global_)
    print("\nby true distance (as trained):")
    for lo, hi in [(0, 5), (5, 10), (10, 20), (20, 30), (30, 1e9)]:
        s = (d >= lo) & (d < hi)
        if s.any():
            label = f"{lo}-{hi} m" if hi < 1e9 else f"{lo} m and over"
            print(
                f"  {label:14s} {s.sum():4d} pairs, mean predicted {p[s].mean():5.1f} m,"
                f" MAE {np.mean(np.abs(p[s] - d[s])):5.2f} m"
            )
    r = np.array([relief(g) for g in global_])
    edges = np.quantile(r, [0.0, 0.25, 0.5, 0.75, 1.0])
    print("\nby the orbital patch's relief (quarters, fraction of cells steeper than 0.1):")
    for k in range(4):
        s = (r >= edges[k]) & ((r < edges[k + 1]) if k < 3 else (r <= edges[k + 1]))
        print(f"  {edges[k]:.2f}-{edges[k + 1]:.2f}  {summary(p[s], d[s])}")


if __name__ == "__main__":
    main()
