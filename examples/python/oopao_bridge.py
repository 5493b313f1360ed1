#!/usr/bin/env python3
"""OOPAO (Object Oriented Python Adaptive Optics, pip install oopao==1.0.0) as
pwfc's external hardware: a Keck-II-like system — a 20 × 20 Shack-Hartmann
with 8 × 8 pixels a lenslet (a 160 × 160 frame), the 349-actuator DM on the
Fried grid (i² + j² ≤ 112), no tip/tilt mirror (the DM takes it), KAON 303's
profile merged into three layers, a V = 6.5 star — driven in lock-step
through the Python SDK (pwfc_hardware.py, which is docs/hardware.md in code).

    python3 examples/python/oopao_bridge.py --prefix lab &
    pwfcd --set service.prefix=lab --set service.hardware=external \\
          --set loop.latency_frames=1 run

Every frame: the atmosphere moves on by one sampling time (1 / --rate-hz of
OOPAO's time; lock-step runs as fast as OOPAO computes), the star goes
through the telescope, the atmosphere and the DM (whose shape is the last
command pwfc sent, in nm of wavefront), and the SH camera's frame is
published with OOPAO's own truth: the residual OPD's RMS over the pupil
(piston removed, and tip/tilt removed too), the atmosphere's, the Strehl at
2.19 µm by Maréchal. A dark is the frame with no star; the flat is the
telescope without the atmosphere. At the end (SIGTERM) a JSON summary of the
last --last science frames goes to stdout.
"""

import argparse
import contextlib
import json
import os
import signal
import sys
import time

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import pwfc_hardware as hw  # noqa: E402

# KAON 303 (Keck Adaptive Optics Note 303, the Mauna Kea median profile)
# merged into three layers: fractions of r0^(-5/3), altitudes (m), winds (m/s).
LAYERS = {
    "fractional_r0": [0.52, 0.28, 0.20],
    "altitude_m": [0.0, 4000.0, 12000.0],
    "wind_speed_m_s": [6.8, 10.0, 20.0],
    "wind_direction_deg": [0.0, 72.0, 144.0],
}


def keck_actuators(pitch):
    """The 349 actuators of Keck-II's Xinetics DM, (x, y) in m, row order."""
    return [(i * pitch, j * pitch) for j in range(-10, 11) for i in range(-10, 11)
            if i * i + j * j <= 112]


class OopaoSystem:
    def __init__(self, rate_hz, r0_m, magnitude, seed, photon_noise=True, threads=1):
        from OOPAO.Atmosphere import Atmosphere
        from OOPAO.DeformableMirror import DeformableMirror
        from OOPAO.ShackHartmann import ShackHartmann
        from OOPAO.Source import Source
        from OOPAO.Telescope import Telescope
        self.n_sub, self.n_pix = 20, 8
        self.diameter = 10.949
        self.pitch = self.diameter / self.n_sub
        res = self.n_sub * self.n_pix
        self.tel = Telescope(resolution=res, diameter=self.diameter, samplingTime=1.0 / rate_hz,
                             centralObstruction=0.0)
        self.ngs = Source(optBand="V", magnitude=magnitude)
        self.ngs * self.tel
        self.positions = keck_actuators(self.pitch)
        self.dm = DeformableMirror(telescope=self.tel, nSubap=self.n_sub, mechCoupling=0.35,
                                   coordinates=np.array(self.positions), pitch=self.pitch,
                                   print_dm_properties=False)
        self.wfs = ShackHartmann(nSubap=self.n_sub, telescope=self.tel, lightRatio=0.5)
        self.atm = Atmosphere(telescope=self.tel, r0=r0_m, L0=25.0,
                              windSpeed=LAYERS["wind_speed_m_s"],
                              fractionalR0=LAYERS["fractional_r0"],
                              windDirection=LAYERS["wind_direction_deg"],
                              altitude=LAYERS["altitude_m"])
        np.random.seed(seed)
        self.atm.initializeAtmosphere(self.tel)
        self.wfs.cam.photonNoise = photon_noise
        # OOPAO's FFTs take every core unless told: leave pwfc its own.
        self.wfs.fft_workers = threads
        self.atm.fft_workers = threads
        valid = np.array(self.wfs.valid_subapertures, dtype=bool)
        # valid[row, column]: the frame's blocks, row = y.
        self.origins = [(c * self.n_pix, r * self.n_pix)
                        for r in range(self.n_sub) for c in range(self.n_sub) if valid[r, c]]
        self.pupil = np.array(self.tel.pupil, dtype=bool)
        yy, xx = np.nonzero(self.pupil)
        self.tilt_basis = np.stack([np.ones(len(xx)), xx - xx.mean(), yy - yy.mean()], axis=1)
        self.coupled = False  # the atmosphere is not in the beam yet
        # Photo-electrons to ADU: 1, unless the flat's brightest pixel would
        # pass an eighth of full scale (turbulent spots peak higher).
        self.adu_scale = 1.0
        flat, _ = self.expose(hw.FLAT, np.zeros(len(self.positions)))
        self.adu_scale = min(1.0, 8000.0 / max(float(flat.max()) - 100.0, 1.0))

    def _rms(self, opd_m):
        v = opd_m[self.pupil] * 1e9
        v = v - v.mean()
        fit, *_ = np.linalg.lstsq(self.tilt_basis, v, rcond=None)
        return float(np.sqrt(np.mean(v * v))), float(np.sqrt(np.mean((v - self.tilt_basis @ fit) ** 2)))

    def expose(self, light, command_nm):
        science = light == hw.SCIENCE
        if science and self.coupled is not True:
            self.tel + self.atm
            self.coupled = True
        elif not science and self.coupled is not False:
            self.tel - self.atm
            self.coupled = False
        if science:
            self.atm.update()
        # pwfc's command is the wavefront the mirror takes away: OOPAO adds the
        # DM's OPD to the beam, so its coefficients (m of OPD) are the negative.
        self.dm.coefs = -np.asarray(command_nm, dtype=float) * 1e-9
        if science:
            # atm.update() has reset the beam to the atmosphere's phase.
            atmosphere = np.array(self.tel.OPD)
            self.ngs * self.tel * self.dm * self.wfs
        else:
            # Without the atmosphere nothing resets the beam: `**` does
            # (else each frame would add the DM's OPD once more).
            atmosphere = np.zeros_like(self.pupil, dtype=float)
            self.ngs ** self.tel * self.dm * self.wfs
        frame = np.array(self.wfs.cam.frame, dtype=float)
        if light == hw.DARK:
            frame[:] = 0.0
        pixels = np.clip(np.rint(frame * self.adu_scale + 100.0), 0, 65535).astype(np.uint16)
        truth = hw.TruthMetrics()
        if science:
            truth.residual_rms_nm, truth.residual_rms_no_tt_nm = self._rms(np.array(self.tel.OPD))
            truth.open_loop_rms_nm, truth.open_loop_rms_no_tt_nm = self._rms(atmosphere)
            truth.strehl_k = float(np.exp(-(2 * np.pi * truth.residual_rms_nm / 2190.0) ** 2))
        return pixels, truth


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--prefix", default="pwfc")
    ap.add_argument("--iceoryx2-root", default="/tmp/iceoryx2/")
    ap.add_argument("--camera-buffer-frames", type=int, default=128,
                    help="pwfcd's service.camera_buffer_frames")
    ap.add_argument("--rate-hz", type=float, default=1000.0,
                    help="OOPAO's sampling rate: the atmosphere moves 1/rate a frame (lock-step)")
    ap.add_argument("--r0-m", type=float, default=0.16, help="r0 at 500 nm, m")
    ap.add_argument("--magnitude", type=float, default=6.5, help="the star's V magnitude")
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--no-photon-noise", action="store_true")
    ap.add_argument("--threads", type=int, default=1,
                    help="CPU threads for OOPAO's FFTs (default 1: the loop and the filter worker keep a core)")
    ap.add_argument("--last", type=int, default=1000, help="frames the summary's medians cover")
    ap.add_argument("--truth-out", help="write every science frame's truth here (.npy, N × 4: "
                                        "frame, residual nm, residual without tip/tilt nm, open loop nm)")
    a = ap.parse_args()
    t0 = time.monotonic()
    # OOPAO reports what it builds on stdout: to stderr with it, so that
    # stdout holds the summary alone.
    with contextlib.redirect_stdout(sys.stderr):
        system = OopaoSystem(a.rate_hz, a.r0_m, a.magnitude, a.seed, not a.no_photon_noise, a.threads)
    description = hw.Description(
        width=system.n_sub * system.n_pix, height=system.n_sub * system.n_pix,
        pixels_per_subaperture=system.n_pix, origins=system.origins,
        actuator_positions_m=system.positions, stroke_nm=8000.0,
        bits_per_pixel=16, saturation_adu=65535, electrons_per_adu=1.0 / system.adu_scale,
        frame_rate_hz=0.0, tip_tilt_mirror=False, lock_step=True, settle_frames=1)
    h = hw.Hardware(description, prefix=a.prefix, iceoryx2_root=a.iceoryx2_root,
                    camera_buffer_frames=a.camera_buffer_frames)
    print(f"OOPAO bridge publishing: {description.width} × {description.height} frame, "
          f"{len(system.origins)} subapertures, {len(system.positions)} actuators, no tip/tilt mirror, "
          f"lock-step at {a.rate_hz:.0f} Hz of OOPAO time (built in {time.monotonic() - t0:.1f} s)",
          file=sys.stderr, flush=True)
    stop = []
    signal.signal(signal.SIGTERM, lambda *_: stop.append(1))
    signal.signal(signal.SIGINT, lambda *_: stop.append(1))
    command = np.zeros(len(system.positions))
    rows, started = [], time.monotonic()
    while not stop:
        pixels, truth = system.expose(h.light_source, command)
        last = h.last_command
        k = h.publish_frame(pixels, truth if h.light_source == hw.SCIENCE else None,
                            mirror_command_frame=hw.MIRROR_FLAT if last is None else last.frame_counter)
        if h.light_source == hw.SCIENCE:
            rows.append((k, truth.residual_rms_nm, truth.residual_rms_no_tt_nm, truth.open_loop_rms_nm))
            if os.environ.get("PWFC_BRIDGE_TRACE") and len(rows) <= 40:
                print(f"science frame {k}: true {truth.residual_rms_nm:.0f} nm, open {truth.open_loop_rms_nm:.0f} nm, "
                      f"command rms {np.sqrt(np.mean(np.square(command))):.0f} nm", file=sys.stderr, flush=True)
        # pwfc sends no command while it measures darks: do not wait long then.
        c = h.wait_command(k, timeout_s=0.2 if h.light_source != hw.DARK else 0.01)
        if c is not None:
            command = c.actuators_nm
    seconds = time.monotonic() - started
    tail = np.array(rows[-a.last:]) if rows else np.zeros((0, 4))
    if a.truth_out and rows:
        np.save(a.truth_out, np.array(rows))
    summary = {
        "frames": h.frame_counter, "science_frames": len(rows),
        "frames_per_second": h.frame_counter / seconds if seconds > 0 else None,
        "width": description.width, "height": description.height,
        "subapertures": len(system.origins), "actuators": len(system.positions),
        "true_residual_median_nm": float(np.median(tail[:, 1])) if len(tail) else None,
        "true_residual_no_tt_median_nm": float(np.median(tail[:, 2])) if len(tail) else None,
        "open_loop_median_nm": float(np.median(tail[:, 3])) if len(tail) else None,
    }
    print(json.dumps(summary), flush=True)


if __name__ == "__main__":
    main()
