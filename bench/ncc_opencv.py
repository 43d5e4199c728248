"""OpenCV's matchTemplate(TM_CCORR_NORMED) on the arrays the matching bench
dumped, 1 thread; prints its time per full grid and the largest difference
from marsloc's scores. Usage: python ncc_opencv.py DUMP_DIR"""
import sys
import time

import cv2
import numpy as np

cv2.setNumThreads(1)
d = sys.argv[1]
image = np.load(f"{d}/ncc_image.npy")
templ = np.load(f"{d}/ncc_templ.npy")
ours = np.load(f"{d}/ncc_scores.npy")
res = cv2.matchTemplate(image, templ, cv2.TM_CCORR_NORMED)
reps = 500
start = time.perf_counter()
for _ in range(reps):
    cv2.matchTemplate(image, templ, cv2.TM_CCORR_NORMED)
ms = (time.perf_counter() - start) * 1e3 / reps
print(f"| OpenCV {cv2.__version__} matchTemplate | {ms:.2f} |")
print(f"max |marsloc - OpenCV| score difference: {np.abs(res - ours).max():.2e}")
