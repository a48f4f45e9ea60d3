"""Peer for deepfly-stereo: OpenCV StereoSGBM (mode SGBM_3WAY) on the same scenes.

usage: stereo_opencv.py OUT_DIR RUNS SCENE_DIR:NUM_DISPARITIES ...

For each scene writes OUT_DIR/NAME.pfm (OpenCV's disparity, inf = no estimate) and
OUT_DIR/NAME_filled.pfm (holes filled along the row with the lower of the nearest valid
neighbours, the README's "after row hole filling"), and prints one JSON line with the median
time over RUNS runs with OpenCV's default threads and with one thread, and OpenCV's version
(the peer's speed moves with it). Scoring is done by the Rust bench with the same code as
deepfly's own maps.
"""
import json
import os
import sys
import time

import cv2
import numpy as np


def write_pfm(path, d):
    h, w = d.shape
    with open(path, "wb") as f:
        f.write(f"Pf\n{w} {h}\n-1\n".encode())
        f.write(np.ascontiguousarray(d[::-1]).astype("<f4").tobytes())


def fill_rows(d):
    out = d.copy()
    for row in out:
        valid = np.isfinite(row)
        if not valid.any():
            row[:] = 0
            continue
        idx = np.arange(row.size)
        left = np.maximum.accumulate(np.where(valid, idx, -1))
        right = np.minimum.accumulate(np.where(valid, idx, row.size)[::-1])[::-1]
        lv = np.where(left >= 0, row[np.clip(left, 0, None)], np.inf)
        rv = np.where(right < row.size, row[np.clip(right, None, row.size - 1)], np.inf)
        fill = np.minimum(lv, rv)
        row[~valid] = fill[~valid]
    return out


def sgbm(n):
    bs = 5
    return cv2.StereoSGBM_create(
        minDisparity=0, numDisparities=n, blockSize=bs, P1=8 * bs * bs, P2=32 * bs * bs,
        disp12MaxDiff=1, uniquenessRatio=10, speckleWindowSize=100, speckleRange=2,
        preFilterCap=63, mode=cv2.STEREO_SGBM_MODE_SGBM_3WAY)


def timed(m, l, r, runs):
    # Warm-up: OpenCV's worker threads need several calls to settle (measured here at
    # 640x368, two threads: the median of 5 runs after one warm-up call was 13.7 ms, of 30
    # runs 9.8 ms), so that a short bench would have understated the peer.
    for _ in range(10):
        m.compute(l, r)
    t = []
    for _ in range(runs):
        t0 = time.perf_counter()
        raw = m.compute(l, r)
        t.append((time.perf_counter() - t0) * 1e3)
    return raw, float(np.median(t))


def main():
    out, runs = sys.argv[1], int(sys.argv[2])
    os.makedirs(out, exist_ok=True)
    for arg in sys.argv[3:]:
        d, n = arg.rsplit(":", 1)
        n = int(n)
        name = os.path.basename(d.rstrip("/"))
        l = cv2.imread(os.path.join(d, "left.png"), cv2.IMREAD_GRAYSCALE)
        r = cv2.imread(os.path.join(d, "right.png"), cv2.IMREAD_GRAYSCALE)
        m = sgbm(n)
        cv2.setNumThreads(-1)
        raw, ms = timed(m, l, r, runs)
        cv2.setNumThreads(1)
        _, ms1 = timed(m, l, r, runs)
        cv2.setNumThreads(-1)
        disp = raw.astype(np.float32) / 16.0
        disp[raw < 0] = np.inf
        write_pfm(os.path.join(out, name + ".pfm"), disp)
        write_pfm(os.path.join(out, name + "_filled.pfm"), fill_rows(disp))
        print(json.dumps({"scene": name, "ms": ms, "ms_1thread": ms1, "threads": cv2.getNumThreads(),
                          "version": cv2.__version__}), flush=True)


if __name__ == "__main__":
    main()
