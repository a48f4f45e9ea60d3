"""Peer for deepfly-core's normalisation: the same formula in NumPy.

Reads a raw little-endian f32 disparity map (H*W values), times
grey = round(min(255, 255*d / P99(valid d))), invalid -> 255, over N runs, prints JSON with the
median milliseconds and the resulting map's checksum so the two implementations can be
compared for equality as well as speed.
"""
import json
import sys
import time

import numpy as np


def normalise(d, pct=99.0, invalid_grey=255):
    valid = np.isfinite(d) & (d >= 0)
    v = d[valid]
    n = v.size
    # Nearest-rank percentile, as deepfly-core: rank ceil(p/100 * n), 1-based.
    rank = min(max(int(np.ceil(pct / 100.0 * n)), 1), n)
    scale = np.partition(v, rank - 1)[rank - 1]
    out = np.full(d.shape, invalid_grey, dtype=np.uint8)
    g = np.minimum(255.0, np.float32(255.0) * v / np.float32(scale))
    # Round half away from zero, as Rust's f32::round.
    out[valid] = np.floor(g + np.float32(0.5)).astype(np.uint8)
    return out


def main():
    path, h, w, runs = sys.argv[1], int(sys.argv[2]), int(sys.argv[3]), int(sys.argv[4])
    d = np.fromfile(path, dtype="<f4").reshape(h, w)
    times = []
    for _ in range(runs):
        t0 = time.perf_counter()
        out = normalise(d)
        times.append((time.perf_counter() - t0) * 1e3)
    print(json.dumps({"median_ms": float(np.median(times)), "sum": int(out.astype(np.uint64).sum())}))


if __name__ == "__main__":
    main()
