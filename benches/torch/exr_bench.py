#!/usr/bin/env python3
"""OpenCV side of `cargo xtask bench-torch --exr`: writes a synthetic scan as OpenCV does
(3 x float32, channels B,G,R = X,Y,Z, ZIP) and times `cv2.imread` of a file.

    exr_bench.py --write PATH --width 516 --height 386
    exr_bench.py --read PATH      # then lines `ITERS` on stdin -> {"ms": [...]} per line
"""

import argparse
import json
import os
import sys
import time

os.environ.setdefault("OPENCV_IO_ENABLE_OPENEXR", "1")

import cv2  # noqa: E402
import numpy as np  # noqa: E402


def synthetic_scan(width, height):
    r, c = np.mgrid[0:height, 0:width].astype(np.float32)
    z = 900.0 + 0.05 * r + 0.02 * c + ((r.astype(np.int64) ^ c.astype(np.int64)) % 7) * 0.1
    f = 2240.0 * width / 2064.0
    x = (c - width / 2) * z / f
    y = (r - height / 2) * z / f
    pts = np.stack([x, y, z], axis=-1).astype(np.float32)
    missing = ((r * 31 + c * 17) % 23 == 0) | ((r > height / 3) & (r < height / 2) & (c < width / 5))
    pts[missing] = 0.0
    return pts


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--write")
    ap.add_argument("--read")
    ap.add_argument("--width", type=int, default=516)
    ap.add_argument("--height", type=int, default=386)
    args = ap.parse_args()
    cv2.setNumThreads(1)
    if args.write:
        if not cv2.imwrite(args.write, synthetic_scan(args.width, args.height)):
            sys.exit(f"cv2.imwrite failed on {args.write}")
        print(json.dumps({"written": args.write, "opencv": cv2.__version__}), flush=True)
        return
    print(json.dumps({"ready": True, "opencv": cv2.__version__}), flush=True)
    for line in sys.stdin:
        if not line.strip():
            continue
        iters = int(line.split()[-1])
        times = []
        for _ in range(iters):
            t0 = time.perf_counter()
            img = cv2.imread(args.read, cv2.IMREAD_UNCHANGED)
            times.append((time.perf_counter() - t0) * 1e3)
            if img is None:
                sys.exit(f"cv2.imread failed on {args.read}")
        print(json.dumps({"ms": times}), flush=True)


if __name__ == "__main__":
    main()
