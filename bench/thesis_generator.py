"""The thesis's pair generator, reimplemented in Python as thesis section 2.1
and chapter 3.3.3 describe it, to time against marsloc on the same DEM.

Per pair: a random 80 x 80 m local patch (cv2.getRectSubPix), rejected when
more than 5 % NaN; imgaug-style simplex noise (low-resolution simplex noise
upscaled, scaled to 0.2 m); a small random perspective warp (scale 0.01,
cv2.warpPerspective); ray-cast occlusion from a sensor 2 m above the patch
centre, marching every cell's ray (numba, the CPU version of the thesis's
CUDA kernel); a global patch shifted by N(0, 15 m) per axis, NaN-inpainted
with OpenCV's Navier-Stokes inpainting; means subtracted.

Usage: python thesis_generator.py DEM.tif [COUNT]  (prints pairs/s, 1 thread)
"""
import os
import sys
import time

os.environ.setdefault("NUMBA_NUM_THREADS", "1")
import cv2  # noqa: E402
import numba  # noqa: E402
import numpy as np  # noqa: E402
import opensimplex  # noqa: E402
import tifffile  # noqa: E402

cv2.setNumThreads(1)
SIZE = 80
MAST = 2.0
MAX_NAN = 0.05
SHIFT_STD = 15.0
NOISE_M = 0.2


@numba.njit(cache=True)
def occlude(z, mast):
    """NaN where the ray from the sensor to the cell dips below the terrain."""
    h, w = z.shape
    cy, cx = (h - 1) / 2.0, (w - 1) / 2.0
    iy, ix = int(cy), int(cx)
    zs = z[iy, ix] + mast
    out = z.copy()
    for r in range(h):
        for c in range(w):
            dy, dx = r - cy, c - cx
            dist = np.sqrt(dx * dx + dy * dy)
            steps = int(dist / 0.5)
            for k in range(1, steps):
                t = k / steps
                if t > 1.0 - 0.5 / max(dist, 0.5):
                    break
                sr = int(round(cy + t * dy))
                sc = int(round(cx + t * dx))
                ray = zs + t * (z[r, c] - zs)
                if z[sr, sc] > ray:
                    out[r, c] = np.nan
                    break
    return out


def simplex_noise(rng):
    """imgaug-style: simplex noise at low resolution, upscaled."""
    small = 12
    xs = np.arange(small) * 0.35 + rng.uniform(0, 1000)
    ys = np.arange(small) * 0.35 + rng.uniform(0, 1000)
    n = opensimplex.noise2array(xs, ys).astype(np.float32)
    n = (n + 1.0) / 2.0
    return cv2.resize(n, (SIZE, SIZE), interpolation=cv2.INTER_CUBIC) * NOISE_M


def perspective(img, rng, scale=0.01):
    s = SIZE - 1
    src = np.float32([[0, 0], [s, 0], [s, s], [0, s]])
    dst = (src + rng.normal(0, scale * s, size=(4, 2))).astype(np.float32)
    m = cv2.getPerspectiveTransform(src, dst)
    return cv2.warpPerspective(img, m, (SIZE, SIZE), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)


def inpaint(p):
    mask = np.isnan(p)
    if not mask.any():
        return p
    filled = np.where(mask, 0, p).astype(np.float32)
    return cv2.inpaint(filled, mask.astype(np.uint8), 3, cv2.INPAINT_NS)


def patch(dem, x, y):
    return cv2.getRectSubPix(dem, (SIZE, SIZE), (float(x), float(y)))


def make_pair(dem, rng):
    h, w = dem.shape
    while True:
        x, y = rng.uniform(SIZE / 2, w - SIZE / 2), rng.uniform(SIZE / 2, h - SIZE / 2)
        local = patch(dem, x, y)
        if np.isnan(local).mean() > MAX_NAN:
            continue
        dx, dy = rng.normal(0, SHIFT_STD, 2)
        glob = patch(dem, x + dx, y + dy)
        if np.isnan(glob).mean() > MAX_NAN:
            continue
        local = inpaint(local)
        glob = inpaint(glob)
        seen = occlude(local, MAST)
        noisy = perspective(local + simplex_noise(rng), rng)
        noisy[np.isnan(seen)] = np.nan
        noisy -= np.nanmean(noisy)
        glob -= glob.mean()
        return noisy, glob, float(np.hypot(dx, dy))


def main():
    dem = tifffile.imread(sys.argv[1]).astype(np.float32)
    dem[dem <= -32767] = np.nan
    count = int(sys.argv[2]) if len(sys.argv) > 2 else 1000
    rng = np.random.default_rng(0)
    make_pair(dem, rng)  # compile the numba kernel
    start = time.perf_counter()
    occ_time = 0.0
    for _ in range(count):
        make_pair(dem, rng)
    secs = time.perf_counter() - start
    z = patch(dem, 170.0, 170.0)
    t0 = time.perf_counter()
    for _ in range(50):
        occlude(z, MAST)
    occ_time = (time.perf_counter() - t0) / 50
    print(f"| Python reference (numpy, OpenCV, numba) pairs/s, 1 thread | {count / secs:.1f} |")
    print(f"| Python reference occlusion per patch, 1 thread | {occ_time * 1e3:.2f} ms |")


if __name__ == "__main__":
    main()
