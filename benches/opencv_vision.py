#!/usr/bin/env python3
"""agvloc's vision against OpenCV on the same frames, in the same run, on the same core.

For each view (distance, bearing off the target's normal, roll), `agvloc render` draws a frame
with its truth; then:
  * OpenCV's SimpleBlobDetector with the paper's parameters (thresholds 50..140 step 15, blobs
    closer than 4 px merged, 16..60 px area, bright blobs; OpenCV's other defaults) is timed,
    and its centres are compared with the truth;
  * `agvloc locate --json` gives agvloc's blobs and correspondence; its matched centres are the
    2D points both PnPs get: OpenCV's solvePnP EPNP, SQPNP and ITERATIVE are timed and scored
    against the true camera centre beside agvloc's pose;
  * `agvloc bench vision --image F --json` times agvloc on the same frame.
Prints a table and the ratios (OpenCV time / agvloc time). Run pinned to one core:

    pip install opencv-python-headless numpy
    cargo build --release
    taskset -c 1 python3 benches/opencv_vision.py [--agvloc target/release/agvloc] [--json]
"""
import argparse
import json
import os
import subprocess
import sys
import tempfile
import time

import cv2
import numpy as np

VIEWS = [(3.5, 0, 0), (6, 20, 5), (6, -45, 15), (8, 30, -10), (10, -10, 0)]


def median_us(f, n):
    t = []
    for _ in range(n):
        t0 = time.perf_counter()
        f()
        t.append((time.perf_counter() - t0) * 1e6)
    t.sort()
    return t[len(t) // 2]


def detector():
    p = cv2.SimpleBlobDetector_Params()
    p.minThreshold = 50
    p.maxThreshold = 141  # OpenCV stops before maxThreshold: 50, 65, ..., 140
    p.thresholdStep = 15
    p.minDistBetweenBlobs = 4
    p.filterByArea = True
    p.minArea = 16
    p.maxArea = 60
    p.filterByColor = True
    p.blobColor = 255
    return cv2.SimpleBlobDetector_create(p)


def run(agvloc, args):
    out = subprocess.run([agvloc] + args, check=True, capture_output=True, text=True)
    return json.loads(out.stdout)


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--agvloc", default="target/release/agvloc")
    ap.add_argument("--iterations", type=int, default=50)
    ap.add_argument("--json", action="store_true")
    a = ap.parse_args()
    det = detector()
    rows = []
    with tempfile.TemporaryDirectory() as d:
        for k, (dist, bearing, roll) in enumerate(VIEWS):
            png = os.path.join(d, f"f{k}.png")
            truth = run(a.agvloc, ["render", "--view", f"{dist},{bearing},{roll}", "--seed", str(10 + k), "--out", png, "--json"])
            img = cv2.imread(png, cv2.IMREAD_GRAYSCALE)
            kps = det.detect(img)
            cv_detect_us = median_us(lambda: det.detect(img), a.iterations)
            true_px = {l["id"]: np.array([l["u"], l["v"]]) for l in truth["leds"]}
            cv_err = []
            for p in true_px.values():
                dd = [np.linalg.norm(np.array(kp.pt) - p) for kp in kps]
                if dd and min(dd) < 2.0:
                    cv_err.append(min(dd))
            loc = run(a.agvloc, ["locate", "--image", png, "--json"])
            ag_err = []
            pts2d, pts3d = [], []
            world = {l["id"]: [l["x_mm"] / 1e3, l["y_mm"] / 1e3, l["z_mm"] / 1e3] for l in truth["target"]}
            for b, lid in zip(loc["blobs"], loc["led_ids"]):
                if lid is None:
                    continue
                c = np.array([b["u"], b["v"]])
                ag_err.append(np.linalg.norm(c - true_px[lid]))
                pts2d.append(c)
                pts3d.append(world[lid])
            pts2d = np.array(pts2d, dtype=np.float64)
            pts3d = np.array(pts3d, dtype=np.float64)
            cam = truth["camera"]
            K = np.array([[cam["fx"], 0, cam["cx"]], [0, cam["fy"], cam["cy"]], [0, 0, 1.0]])
            dist_c = np.array(cam["distortion"], dtype=np.float64)
            true_c = np.array([truth["camera_in_world"][k] for k in ("x_mm", "y_mm", "z_mm")])
            pnp = {}
            for name, flag in (("epnp", cv2.SOLVEPNP_EPNP), ("sqpnp", cv2.SOLVEPNP_SQPNP), ("iterative", cv2.SOLVEPNP_ITERATIVE)):
                ok, rvec, tvec = cv2.solvePnP(pts3d, pts2d, K, dist_c, flags=flag)
                R, _ = cv2.Rodrigues(rvec)
                centre = (-R.T @ tvec).ravel() * 1e3
                us = median_us(lambda: cv2.solvePnP(pts3d, pts2d, K, dist_c, flags=flag), a.iterations)
                proj, _ = cv2.projectPoints(pts3d, rvec, tvec, K, dist_c)
                rms = float(np.sqrt(np.mean(np.sum(np.square(proj.reshape(-1, 2) - pts2d), axis=1))))
                pnp[name] = {"us": us, "camera_error_mm": float(np.linalg.norm(centre - true_c)), "rms_px": rms}
            ag_c = np.array([loc["camera_in_world"][k] for k in ("x_mm", "y_mm", "z_mm")])
            bench = run(a.agvloc, ["bench", "vision", "--image", png, "--iterations", str(a.iterations), "--json"])
            rows.append({
                "view": {"distance_m": dist, "bearing_deg": bearing, "roll_deg": roll},
                "opencv": {
                    "detect_us": cv_detect_us,
                    "centre_rms_px": float(np.sqrt(np.mean(np.square(cv_err)))) if cv_err else None,
                    "found": len(cv_err),
                    "pnp": pnp,
                },
                "agvloc": {
                    "detect_us": bench["detect_us"]["median"],
                    "roi_detect_us": bench["roi_detect_us"]["median"],
                    "pnp_us": bench["pnp_us"]["median"],
                    "centre_rms_px": float(np.sqrt(np.mean(np.square(ag_err)))),
                    "found": len(ag_err),
                    "camera_error_mm": float(np.linalg.norm(ag_c - true_c)),
                    "rms_px": loc["reprojection_rms_px"],
                },
                "leds": len(true_px),
            })
    if a.json:
        print(json.dumps({"views": rows}))
        return
    print(f"{'view':<16} {'detect µs cv/agv (×)':>24} {'centre RMS px cv/agv':>22} {'PnP µs sqpnp/agv (×)':>22} {'camera err mm iter/agv':>24}")
    for r in rows:
        v, o, g = r["view"], r["opencv"], r["agvloc"]
        name = f"{v['distance_m']}m {v['bearing_deg']}° {v['roll_deg']}°"
        cvr = o["centre_rms_px"]
        print(f"{name:<16} {o['detect_us']:>8.0f}/{g['detect_us']:<6.0f} ({o['detect_us'] / g['detect_us']:>4.1f}×) "
              f"{(cvr if cvr is not None else float('nan')):>10.4f}/{g['centre_rms_px']:<8.4f} ({o['found']}/{r['leds']} found) "
              f"{o['pnp']['sqpnp']['us']:>7.1f}/{g['pnp_us']:<5.1f} ({o['pnp']['sqpnp']['us'] / g['pnp_us']:>4.1f}×) "
              f"{o['pnp']['iterative']['camera_error_mm']:>8.3f}/{g['camera_error_mm']:<8.3f}")
    print("(OpenCV EPnP / SQPnP / ITERATIVE µs and errors per view: --json)")


if __name__ == "__main__":
    sys.exit(main())
