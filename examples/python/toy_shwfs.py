#!/usr/bin/env python3
"""A small Shack-Hartmann system in numpy, as pwfc's external hardware through
the Python SDK (pwfc_hardware.py): a camera of any size (80 × 76 by default:
not the OCAM2k's 240 × 240), a DM on the Fried grid that corrects tip/tilt
itself (no tip/tilt mirror), lock-step (each frame waits for the command of
the one before, so it runs at whatever speed Python manages).

    python3 examples/python/toy_shwfs.py --prefix lab &
    pwfcd --set service.prefix=lab --set service.hardware=external \\
          --set loop.latency_frames=1 run

The optics, simply: the wavefront is sampled at the actuators' points (2 m
pupil, 10 lenslets across, 0.2 m apart); a subaperture's slope is the
Fried-geometry difference of its four corners; its spot, a Gaussian of
1 pixel σ, moves by the slope (2 500 nm/m per pixel), with photon and read
noise. The turbulence is a few drifting sinusoids (and tip/tilt) below the
actuators' Nyquist frequency, so that the DM can correct all of it: the true
residual closed loop is the noise's and the servo's. The truth (residual and
open loop, piston removed, at the actuators' points) goes out in every
frame's FrameInfo, and a summary goes to stdout as JSON at the end.
"""

import argparse
import json
import os
import signal
import sys

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import pwfc_hardware as hw  # noqa: E402


class ToyShwfs:
    def __init__(self, lenslets=10, pixels=6, margin=(4, 8), seed=1, flux_e=20000.0,
                 open_loop_nm=300.0, drift_m_per_frame=0.002):
        self.n, self.p = lenslets, pixels
        self.rng = np.random.default_rng(seed)
        self.pitch = 2.0 / lenslets
        r = lenslets / 2
        # Valid subapertures: centre inside the pupil.
        ij = [(i, j) for j in range(lenslets) for i in range(lenslets)
              if (i + 0.5 - r) ** 2 + (j + 0.5 - r) ** 2 <= r * r]
        self.subs = np.array(ij)
        self.width = lenslets * pixels + 2 * margin[0]
        self.height = lenslets * pixels + 2 * margin[1]
        self.origins = [(margin[0] + i * pixels, margin[1] + j * pixels) for i, j in ij]
        # Actuators: every corner of a valid subaperture, in row order.
        corners = sorted({(i + di, j + dj) for i, j in ij for di in (0, 1) for dj in (0, 1)},
                         key=lambda c: (c[1], c[0]))
        self.corners = np.array(corners)
        index = {c: k for k, c in enumerate(corners)}
        self.positions = [((i - r) * self.pitch, (j - r) * self.pitch) for i, j in corners]
        self.xy = np.array(self.positions)
        # Each subaperture's four corners: (i, j), (i+1, j), (i, j+1), (i+1, j+1).
        self.quad = np.array([[index[(i, j)], index[(i + 1, j)], index[(i, j + 1)], index[(i + 1, j + 1)]]
                              for i, j in ij])
        self.px_per_nm_per_m = 1.0 / 2500.0
        self.flux_e, self.bias_adu, self.read_adu = flux_e, 100.0, 2.0
        self.command = np.zeros(len(corners))
        self.pending = None
        # Turbulence: drifting sinusoids, k below 1 / (2 · pitch).
        k_max = 1.0 / (2.0 * self.pitch)
        self.waves = []
        for _ in range(12):
            k = self.rng.uniform(0.1, 0.7) * k_max
            th = self.rng.uniform(0, 2 * np.pi)
            self.waves.append((k * np.cos(th), k * np.sin(th), self.rng.uniform(0, 2 * np.pi)))
        self.drift = drift_m_per_frame
        self.tilt = self.rng.normal(size=2)
        self.t = 0
        base = self._turbulence_shape()
        self.scale = open_loop_nm / np.sqrt(np.mean((base - base.mean()) ** 2))

    def _turbulence_shape(self):
        x, y = self.xy[:, 0] + self.drift * self.t, self.xy[:, 1] + 0.3 * self.drift * self.t
        w = sum(np.sin(2 * np.pi * (kx * x + ky * y) + ph) for kx, ky, ph in self.waves)
        return w + 0.5 * (self.tilt[0] * self.xy[:, 0] + self.tilt[1] * self.xy[:, 1]) / self.pitch

    def wavefront(self, science):
        return self.scale * self._turbulence_shape() if science else np.zeros(len(self.corners))

    def expose(self, light):
        """One frame (uint16) and its truth under `light`."""
        w = self.wavefront(light == hw.SCIENCE)
        residual = w - self.command
        q = residual[self.quad]
        sx = ((q[:, 1] + q[:, 3]) - (q[:, 0] + q[:, 2])) / (2 * self.pitch)
        sy = ((q[:, 2] + q[:, 3]) - (q[:, 0] + q[:, 1])) / (2 * self.pitch)
        cx = self.p / 2 + sx * self.px_per_nm_per_m
        cy = self.p / 2 + sy * self.px_per_nm_per_m
        frame = np.full((self.height, self.width), self.bias_adu)
        if light != hw.DARK:
            g = np.arange(self.p) + 0.5
            ex = np.exp(-0.5 * (g[None, :] - cx[:, None]) ** 2)
            ey = np.exp(-0.5 * (g[None, :] - cy[:, None]) ** 2)
            spots = ey[:, :, None] * ex[:, None, :]
            spots *= self.flux_e / spots.sum(axis=(1, 2), keepdims=True)
            spots = self.rng.poisson(spots)
            for s, (x0, y0) in enumerate(self.origins):
                frame[y0:y0 + self.p, x0:x0 + self.p] += spots[s]
        frame += self.rng.normal(0, self.read_adu, frame.shape)
        pixels = np.clip(np.rint(frame), 0, 65535).astype(np.uint16)
        rms = lambda v: float(np.sqrt(np.mean((v - v.mean()) ** 2)))  # noqa: E731
        truth = hw.TruthMetrics()
        truth.residual_rms_nm = truth.residual_rms_no_tt_nm = rms(residual)
        truth.open_loop_rms_nm = truth.open_loop_rms_no_tt_nm = rms(w)
        truth.strehl_k = float(np.exp(-(2 * np.pi * rms(residual) / 2190.0) ** 2))
        if light == hw.SCIENCE:
            self.t += 1
        return pixels, truth

    def description(self):
        return hw.Description(
            width=self.width, height=self.height, pixels_per_subaperture=self.p,
            origins=self.origins, actuator_positions_m=self.positions, stroke_nm=4000.0,
            bits_per_pixel=16, saturation_adu=65535, electrons_per_adu=1.0,
            frame_rate_hz=0.0, tip_tilt_mirror=False, lock_step=True, settle_frames=1)


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--prefix", default="pwfc")
    ap.add_argument("--iceoryx2-root", default="/tmp/iceoryx2/")
    ap.add_argument("--camera-buffer-frames", type=int, default=128,
                    help="pwfcd's service.camera_buffer_frames")
    ap.add_argument("--lenslets", type=int, default=10)
    ap.add_argument("--pixels", type=int, default=6)
    ap.add_argument("--fault", action="append", default=[],
                    help="break a rule on purpose: no-event, wrong-clock, no-echo, wrong-layout")
    ap.add_argument("--last", type=int, default=1000, help="frames the summary's medians cover")
    a = ap.parse_args()
    toy = ToyShwfs(a.lenslets, a.pixels)
    h = hw.Hardware(toy.description(), prefix=a.prefix, iceoryx2_root=a.iceoryx2_root,
                    camera_buffer_frames=a.camera_buffer_frames, faults=a.fault)
    print(f"toy SHWFS publishing: {toy.width} × {toy.height} frame, {len(toy.origins)} subapertures, "
          f"{len(toy.positions)} actuators, no tip/tilt mirror, lock-step", file=sys.stderr, flush=True)
    stop = []
    signal.signal(signal.SIGTERM, lambda *_: stop.append(1))
    signal.signal(signal.SIGINT, lambda *_: stop.append(1))
    true, open_loop, commanded = [], [], 0
    while not stop:
        pixels, truth = toy.expose(h.light_source)
        # The command computed from frame k acts on frame k + 1 (settle 1).
        last = h.last_command
        report = hw.MIRROR_FLAT if last is None else last.frame_counter
        k = h.publish_frame(pixels, truth, mirror_command_frame=report)
        if h.light_source == hw.SCIENCE:
            true.append(truth.residual_rms_nm)
            open_loop.append(truth.open_loop_rms_nm)
            true, open_loop = true[-a.last:], open_loop[-a.last:]
        c = h.wait_command(k)
        if c is not None and c.frame_counter >= k:
            commanded += 1
        if c is not None:
            toy.command = c.actuators_nm.astype(np.float64)
    summary = {"frames": h.frame_counter, "commanded": commanded,
               "width": toy.width, "height": toy.height,
               "true_residual_median_nm": float(np.median(true)) if true else None,
               "open_loop_median_nm": float(np.median(open_loop)) if open_loop else None}
    print(json.dumps(summary), flush=True)


if __name__ == "__main__":
    main()
