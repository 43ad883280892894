#!/usr/bin/env python3
"""OpenCV's StereoSGBM on the pair `pointd bench` renders: speed (Mpixels*disparities/s), bad-pixel rate
and density, next to pointd's own numbers.

Usage:
    pointd bench --only stereo --sizes 1k --out-dir /tmp/sb   # writes stereo_*.png/.pfm, pointd.json
    python3 benches/compare_opencv.py /tmp/sb                  # needs: pip install opencv-python-headless numpy

Scores: over the pixels that are not occluded in the right view (stereo_occluded.png = 0), density is
the fraction with a valid disparity and the bad-pixel rate the fraction of those valid ones with
|d - d_true| > 1 px. Times are the best of --repeat runs, wall clock, on this machine.
"""
import argparse
import json
import os
import sys
import time

import numpy as np


def read_pfm(path):
    with open(path, "rb") as f:
        tag = f.readline().strip()
        w, h = map(int, f.readline().split())
        scale = float(f.readline())
        data = np.frombuffer(f.read(), dtype="<f4" if scale < 0 else ">f4")
    ch = 3 if tag == b"PF" else 1
    return np.flipud(data.reshape(h, w, ch) if ch == 3 else data.reshape(h, w))


def score(disp, truth, occluded):
    keep = ~occluded
    valid = np.isfinite(disp) & keep
    bad = valid & (np.abs(np.where(valid, disp, 0) - truth) > 1.0)
    return bad.sum() / max(valid.sum(), 1), valid.sum() / max(keep.sum(), 1)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("dir", help="directory written by `pointd bench --only stereo --out-dir`")
    ap.add_argument("--repeat", type=int, default=3)
    args = ap.parse_args()
    try:
        import cv2
    except ImportError as e:
        sys.exit(f"OpenCV is not installed ({e}); pip install opencv-python-headless")
    with open(os.path.join(args.dir, "pointd.json")) as f:
        report = json.load(f)
    st = report["stereo"]
    w, h, nd, bs = st["width"], st["height"], st["numDisparities"], st["blockSize"]
    left = cv2.imread(os.path.join(args.dir, "stereo_left.png"), cv2.IMREAD_GRAYSCALE)
    right = cv2.imread(os.path.join(args.dir, "stereo_right.png"), cv2.IMREAD_GRAYSCALE)
    occluded = cv2.imread(os.path.join(args.dir, "stereo_occluded.png"), cv2.IMREAD_GRAYSCALE) > 0
    truth = read_pfm(os.path.join(args.dir, "stereo_truth.pfm"))
    ours = read_pfm(os.path.join(args.dir, "stereo_pointd.pfm"))
    cells = w * h * nd / 1e6
    rows = []
    pointd_row = next((r for r in report["rows"] if r["operation"] == "stereo-sgm"), None)
    bad, dens = score(ours, truth, occluded)
    if pointd_row:
        rows.append(("pointd sgm (8 paths, census)", pointd_row["seconds"], bad, dens))
    # OpenCV's numDisparities must be a multiple of 16.
    ndc = (nd + 15) // 16 * 16
    for label, mode in [("opencv SGBM MODE_HH (8 paths)", cv2.STEREO_SGBM_MODE_HH),
                        ("opencv SGBM MODE_SGBM (5 paths)", cv2.STEREO_SGBM_MODE_SGBM),
                        ("opencv SGBM MODE_SGBM_3WAY", cv2.STEREO_SGBM_MODE_SGBM_3WAY)]:
        sgbm = cv2.StereoSGBM_create(
            minDisparity=st["minDisparity"], numDisparities=ndc, blockSize=bs,
            P1=8 * bs * bs, P2=32 * bs * bs, disp12MaxDiff=1,
            uniquenessRatio=st["uniqueness"], speckleWindowSize=0, mode=mode)
        best, out = float("inf"), None
        for _ in range(args.repeat):
            t = time.perf_counter()
            out = sgbm.compute(left, right)
            best = min(best, time.perf_counter() - t)
        disp = out.astype(np.float32) / 16.0
        disp[out < st["minDisparity"] * 16] = np.nan
        b, d = score(disp, truth, occluded)
        rows.append((label, best, b, d))
    print(f"pair {w}x{h}, {nd} disparities ({cells:.1f} M px*disp), threads: cv2 {cv2.getNumThreads()}, "
          f"pointd {report['threads']}")
    print(f"{'method':<34} {'seconds':>8} {'Mpx*disp/s':>11} {'bad>1px':>8} {'density':>8}")
    for label, secs, b, d in rows:
        print(f"{label:<34} {secs:>8.4f} {cells / secs:>11.1f} {b:>8.4f} {d:>8.4f}")
    if pointd_row:
        hh = rows[1][1]
        print(f"pointd / OpenCV MODE_HH speed ratio: {hh / pointd_row['seconds']:.2f}x")


if __name__ == "__main__":
    main()
