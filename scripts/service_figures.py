#!/usr/bin/env python3
"""The service's figures from a metrics recording (pwfcd record --service metrics).

    python3 scripts/service_figures.py DIR/metrics.fits [--json]

Prints the camera rate the loop saw, its deadline misses, frames lost, and the
median reconstructed residual with the integrator and with the predictor
(frames whose command mixed a filter in, filter_id != 0), with the share of
predictor frames above 100 nm. Needs numpy and astropy (scripts/test.sh
installs them).
"""
import argparse
import json
import sys

import numpy as np
from astropy.io import fits


def read_metrics(paths):
    """The METRICS rows of one file or of rotated files (in order), joined."""
    parts = []
    for path in [paths] if isinstance(paths, str) else paths:
        with fits.open(path) as f:
            parts.append(np.array(f["METRICS"].data))
    return np.concatenate(parts)


def figures(path):
    """The figures of a metrics recording: one file, or its rotated files in order."""
    m = read_metrics(path)
    frames = m["frame_counter"].astype(np.int64)
    if len(frames) < 2:
        sys.exit(f"{path}: {len(frames)} frames: nothing to measure")
    t = m["timestamp_ns"].astype(np.float64) * 1e-9
    span_frames = int(frames[-1] - frames[0]) + 1
    # Frames the camera produced that never reached the loop: gaps in the
    # counter the recorder saw, and the loop's own count of lost frames.
    missing = span_frames - len(frames)
    lost_by_loop = int(m["frames_lost_before"].astype(np.int64).sum())
    residual = m["residual_rms_nm"].astype(np.float64)
    predictor = m["filter_id"] != 0
    out = {
        "file": path if isinstance(path, str) else [str(p) for p in path],
        "frames_recorded": int(len(frames)),
        "seconds": float(t[-1] - t[0]),
        "camera_rate_hz": float((span_frames - 1) / (t[-1] - t[0])),
        "deadline_miss_fraction": float(np.mean(m["deadline_missed"] != 0)),
        "frames_lost_by_loop": lost_by_loop,
        "frames_missing_from_recording": int(missing),
        "integrator_median_nm": float(np.median(residual[~predictor])) if (~predictor).any() else None,
        "predictor_median_nm": float(np.median(residual[predictor])) if predictor.any() else None,
        "predictor_frames": int(predictor.sum()),
        "predictor_fraction_above_100nm": float(np.mean(residual[predictor] > 100.0)) if predictor.any() else None,
        # Frames a newer one overtook while they waited: observed, no command
        # (command_published_ns 0, so a compute latency of 0).
        "frames_overtaken": int(np.sum(m["compute_latency_ns"] == 0)),
        "compute_latency_us_p50": float(np.median(m["compute_latency_ns"][m["compute_latency_ns"] != 0]) / 1e3)
        if (m["compute_latency_ns"] != 0).any() else None,
    }
    return out


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("metrics", help="metrics.fits from pwfcd record --service metrics")
    ap.add_argument("--json", action="store_true", help="print one JSON object")
    a = ap.parse_args()
    try:
        out = figures(a.metrics)
    except (OSError, KeyError) as e:
        sys.exit(f"{a.metrics}: cannot read the METRICS table: {e}")
    if a.json:
        print(json.dumps(out))
        return
    for k, v in out.items():
        print(f"{k:32} {v:.4g}" if isinstance(v, float) else f"{k:32} {v}")
    p, i = out["predictor_median_nm"], out["integrator_median_nm"]
    if p is not None and i is not None:
        print(f"{'predictor below integrator':32} {100 * (1 - p / i):.1f}%")


if __name__ == "__main__":
    main()
