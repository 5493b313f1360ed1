#!/usr/bin/env python3
"""The soak: the service for an hour at 1 kHz with the predictor toggled every
minute and recorders coming and going, then a check that nothing was lost.

    cargo build --release
    python3 scripts/soak.py --minutes 60 --out /tmp/soak      # one hour
    python3 scripts/soak.py --minutes 3 --out /tmp/soak-short # a rehearsal
    python3 scripts/soak.py --steady --minutes 10 --out /tmp/svc10  # issue 11's run
    python3 scripts/soak.py --haka --minutes 6 --out /tmp/haka      # at HAKA's order

With --haka it runs deploy/haka.toml (2 724 actuators, 4 300 slopes) at
--rate Hz (default 150: the simulator makes about 300 frames a second at that
size on two cores, and the loop, the telemetry and the filter build share
them), with the filter trained open loop in 800 modes and mixed in at the
paper's m = 0.4 (closed-loop training is for the actuators' space).

With --steady it is the plain service run instead (docs/performance.md, "The service for
10 minutes"): the same daemon, one recorder on pol + metrics, no toggles and no
short recordings, so the predictor runs from the first filter to the end.

What it runs (a daemon of its own, on its own prefix and socket):
- `pwfcd run` with the predictor at m = 1, trained in closed loop, rebuilt
  every 120 s (docs/performance.md, "The service for 10 minutes");
- a recorder on metrics for the whole run, rotating its FITS file every
  10 minutes;
- from the first filter on, every minute a mode toggle (integrator,
  predictor, integrator, ...) through pwfcctl, and a status snapshot
  (OUT/status.jsonl);
- every 5 minutes a recorder for 90 s on another set of services (pol +
  residual, slopes + commands, pol alone, residual + metrics), so
  subscribers connect and leave while the loop runs.

What it checks (OUT/soak.json, and the exit status):
- the daemon and every recorder exit 0, every toggle is acknowledged;
- the metrics recording misses no frame the loop stepped (the gaps in its
  frame counter are exactly the loop's own lost frames);
- every short recording holds every frame the metrics recording holds over
  its span: nothing a subscriber was sent is lost;
- the TRS dropped no telemetry.
It reports the camera rate, misses, lost and skipped frames, the residual
with each mode, the filters built and refused and the supervisor's reverts.
Needs numpy and astropy (scripts/test.sh installs them).
"""
import argparse
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
from astropy.io import fits

sys.path.insert(0, str(Path(__file__).resolve().parent))
from service_figures import figures  # noqa: E402  (the one place a metrics recording is summarised)

SERVICE_SETS = [
    "predictor.mix=1",
    "predictor.compensate_control_law=true",
    "predictor.alpha_relative=1e-4",
    "predictor.rebuild_interval_s=120",
]
# deploy/haka.toml's filter: open loop in modes (its [predictor]), m = 0.4.
HAKA_SETS = [
    "predictor.mix=0.4",
    "predictor.validation_frames=1000",
    "predictor.rebuild_interval_s=120",
]
SHORT_RECORDINGS = [["pol", "residual"], ["slopes", "commands"], ["pol"], ["residual", "metrics"]]
TABLES = {"pol": "POL", "residual": "RESIDUAL", "slopes": "SLOPES", "commands": "COMMANDS", "metrics": "METRICS"}


def log(msg):
    print(f"[{time.strftime('%H:%M:%S')}] {msg}", flush=True)


class Soak:
    def __init__(self, a):
        self.a = a
        self.out = Path(a.out)
        self.out.mkdir(parents=True, exist_ok=True)
        self.prefix = f"soak{os.getpid()}"
        self.socket = self.out / "pwfcd.sock"
        self.sets = (HAKA_SETS + [f"loop.frame_rate_hz={a.rate:g}"] if a.haka else SERVICE_SETS) + [
            f"service.prefix={self.prefix}",
            f"control.socket={self.socket}",
            "service.subscriber_buffer_frames=4000",
        ] + a.set
        self.problems = []
        self.toggles = []

    def pwfcd(self, *args):
        cmd = [self.a.pwfcd] + (["--config", "deploy/haka.toml"] if self.a.haka else [])
        for s in self.sets:
            cmd += ["--set", s]
        return cmd + list(args)

    def ctl(self, *args, timeout=15):
        r = subprocess.run([self.a.pwfcctl, "--socket", str(self.socket), "--json", *args],
                           capture_output=True, text=True, timeout=timeout)
        return r.returncode, r.stdout, r.stderr

    def status(self):
        code, out, _ = self.ctl("status")
        return json.loads(out) if code == 0 and out.strip() else None

    def start_recorder(self, name, services, seconds=None, rotate=None):
        d = self.out / name
        args = ["record", "--out", str(d)]
        for s in services:
            args += ["--service", s]
        if seconds is not None:
            args += ["--seconds", str(seconds)]
        if rotate is not None:
            args += ["--rotate-seconds", str(rotate)]
        logf = open(self.out / f"{name}.log", "w")
        p = subprocess.Popen(self.pwfcd(*args), stdout=logf, stderr=subprocess.STDOUT)
        log(f"recorder {name}: {', '.join(services)}" + (f" for {seconds} s" if seconds else ""))
        return {"name": name, "services": services, "dir": d, "proc": p, "log": logf}

    def run(self):
        a = self.a
        daemon_log = open(self.out / "pwfcd.log", "w")
        daemon = subprocess.Popen(self.pwfcd("run"), stdout=daemon_log, stderr=subprocess.STDOUT)
        log(f"pwfcd started (pid {daemon.pid}, prefix {self.prefix}); waiting for the loop")
        t0 = time.time()
        while True:
            if daemon.poll() is not None:
                sys.exit(f"pwfcd exited with {daemon.returncode} before the loop closed: see {self.out}/pwfcd.log")
            s = self.status() if self.socket.exists() else None
            if s and s.get("loop_closed") and s["frame"] > 0:
                break
            if time.time() - t0 > (600 if a.haka else 180):
                daemon.terminate()
                sys.exit("the loop did not close in time (calibration): see pwfcd.log")
            time.sleep(1)
        # The toggles need a filter to toggle to: the clock starts with the first.
        log("loop closed; waiting for the first filter (its POL frames and a build)")
        while True:
            s = self.status()
            if s and s.get("filter"):
                break
            if daemon.poll() is not None or time.time() - t0 > (1500 if a.haka else 900):
                daemon.terminate()
                sys.exit(f"no filter in time: see {self.out}/pwfcd.log")
            time.sleep(2)
        log(f"filter {s['filter']['id']} in service: the soak's {a.minutes:g} minutes start")
        start = time.time()
        self.cpu_at_start = cpu_times()
        end = start + a.minutes * 60
        whole = self.start_recorder("metrics", ["pol", "metrics"] if a.steady else ["metrics"], rotate=600)
        short = []
        statuses = open(self.out / "status.jsonl", "w")
        minute = 0
        while time.time() < end:
            next_minute = start + (minute + 1) * 60
            time.sleep(max(0.0, min(next_minute, end) - time.time()))
            if time.time() >= end - 1:
                break
            minute += 1
            # --steady: no toggle, no short recording; the status every minute alike.
            mode = None if a.steady else ("integrator" if minute % 2 == 1 else "predictor")
            if mode is not None:
                code, out, err = self.ctl("mode", mode)
            s = self.status()
            if mode is not None:
                ok = code == 0 and s is not None and s.get("mode_requested") == mode
                self.toggles.append({"minute": minute, "mode": mode, "ok": ok, "t": time.time() - start})
                if not ok:
                    self.problems.append(f"minute {minute}: mode {mode} not acknowledged ({code}: {err.strip()})")
            if s is not None:
                statuses.write(json.dumps({"minute": minute, "t": time.time() - start, "status": s}) + "\n")
                statuses.flush()
                toggled = f"mode {mode} | " if mode else ""
                log(f"minute {minute}: {toggled}running {s.get('mode_running')} | {s['frame_rate_hz']:.0f} Hz | "
                    f"residual {s['residual_median_nm']:.1f} nm | lost {s['frames_lost']} | filter "
                    f"{(s.get('filter') or {}).get('id', 'none')} | builds {s['worker']['builds']}")
            if mode is not None and minute % 5 == 1 and time.time() + 100 < end:
                services = SHORT_RECORDINGS[(minute // 5) % len(SHORT_RECORDINGS)]
                short.append(self.start_recorder(f"short{minute:03d}", services, seconds=90))
        final = self.status()
        for r in short:
            try:
                r["proc"].wait(timeout=120)
            except subprocess.TimeoutExpired:
                r["proc"].kill()
                self.problems.append(f"recorder {r['name']} did not stop after its 90 s")
        whole["proc"].send_signal(signal.SIGTERM)
        try:
            whole["proc"].wait(timeout=60)
        except subprocess.TimeoutExpired:
            whole["proc"].kill()
            self.problems.append("the metrics recorder did not stop on SIGTERM")
        daemon.send_signal(signal.SIGTERM)
        try:
            daemon.wait(timeout=60)
        except subprocess.TimeoutExpired:
            daemon.kill()
            self.problems.append("pwfcd did not stop on SIGTERM within 60 s")
        for r in short + [whole]:
            if r["proc"].returncode != 0:
                self.problems.append(f"recorder {r['name']} exited with {r['proc'].returncode} (see {r['name']}.log)")
        if daemon.returncode != 0:
            self.problems.append(f"pwfcd exited with {daemon.returncode} (see pwfcd.log)")
        return self.check(whole, short, final, time.time() - start)

    def check(self, whole, short, final, seconds):
        metric_files = service_files(whole["dir"], "metrics")
        fig = figures([str(f) for f in metric_files])
        # The recorder's gaps are exactly the loop's own lost frames, or it lost some.
        if fig["frames_missing_from_recording"] != fig["frames_lost_by_loop"]:
            self.problems.append(
                f"metrics recording: {fig['frames_missing_from_recording']} frames missing, "
                f"the loop lost {fig['frames_lost_by_loop']}")
        stepped = set(read_service(whole["dir"], "metrics")["frame_counter"].astype(np.int64).tolist())
        shorts = []
        for r in short + ([whole] if self.a.steady else []):
            for svc in r["services"]:
                if r is whole and svc == "metrics":
                    continue
                got = read_service(r["dir"], svc)["frame_counter"].astype(np.int64)
                lo, hi = int(got.min()), int(got.max())
                want = {k for k in stepped if lo <= k <= hi}
                lost = len(want - set(got.tolist()))
                shorts.append({"recording": r["name"], "service": svc, "frames": int(len(got)), "lost": lost})
                if lost:
                    self.problems.append(f"{r['name']}/{svc}: {lost} of {len(want)} frames the loop stepped are missing")
        if (final or {}).get("telemetry_dropped"):
            self.problems.append(f"the TRS dropped {final['telemetry_dropped']} telemetry records")
        w = (final or {}).get("worker", {})
        sup = (final or {}).get("supervisor") or {}
        report = {
            "date": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()),
            "minutes": self.a.minutes,
            "steady": self.a.steady,
            "profile": "deploy/haka.toml" if self.a.haka else "default",
            "settings": self.sets,
            "wall_seconds": seconds,
            **{k: v for k, v in fig.items() if k != "file"},
            # The hypervisor's share of the CPU time over the run (/proc/stat
            # steal): the VM waiting for the host, which nothing in pwfcd can change.
            "cpu_stolen_fraction": stolen_fraction(self.cpu_at_start, cpu_times()),
            "frames_skipped_after_stalls": (final or {}).get("frames_skipped"),
            "late_commands": (final or {}).get("late_commands"),
            "telemetry_dropped": (final or {}).get("telemetry_dropped"),
            "filters_built": w.get("builds"),
            "filters_rejected": w.get("rejected"),
            "pol_gaps": w.get("pol_gaps"),
            "supervisor_reverts": sup.get("reverts"),
            "toggles": len(self.toggles),
            "toggles_acknowledged": sum(t["ok"] for t in self.toggles),
            "short_recordings": shorts,
            "problems": self.problems,
        }
        (self.out / "soak.json").write_text(json.dumps(report, indent=2) + "\n")
        return report


def cpu_times():
    """The machine's CPU times (jiffies) from /proc/stat's first line, or None."""
    try:
        with open("/proc/stat") as f:
            return [int(v) for v in f.readline().split()[1:]]
    except (OSError, ValueError):
        return None


def stolen_fraction(before, after):
    """Steal (the 8th field) over all CPU time between two cpu_times()."""
    if not before or not after or len(before) < 8 or len(after) < 8:
        return None
    d = [a - b for a, b in zip(after, before)]
    total = sum(d[:8])
    return d[7] / total if total > 0 else None


def service_files(d, service):
    """A service's FITS files in d: NAME.fits, or its rotated NAME.NNNN.fits in order."""
    return sorted(Path(d).glob(f"{service}.*fits")) or [Path(d) / f"{service}.fits"]


def read_service(d, service):
    """A service's rows from its FITS files in d, in order."""
    parts = []
    for f in service_files(d, service):
        with fits.open(f) as h:
            parts.append(np.array(h[TABLES[service]].data))
    return np.concatenate(parts)


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--minutes", type=float, default=60.0)
    ap.add_argument("--out", required=True, help="directory for the logs, recordings and soak.json")
    ap.add_argument("--pwfcd", default="target/release/pwfcd")
    ap.add_argument("--pwfcctl", default="target/release/pwfcctl")
    ap.add_argument("--set", action="append", default=[], help="another KEY=VALUE for the daemon and recorders")
    ap.add_argument("--haka", action="store_true",
                    help="deploy/haka.toml (HAKA's order), trained open loop in modes, m = 0.4, at --rate Hz")
    ap.add_argument("--rate", type=float, default=150.0, help="with --haka: the frame rate, Hz")
    ap.add_argument("--steady", action="store_true",
                    help="the plain service run: a recorder on pol + metrics, no toggles, no short recordings")
    a = ap.parse_args()
    for exe in (a.pwfcd, a.pwfcctl):
        if not os.access(exe, os.X_OK):
            sys.exit(f"{exe} not found: run `cargo build --release` first")
    if a.minutes < 2 and not a.steady:
        sys.exit("--minutes: at least 2 (a toggle a minute)")
    if a.minutes <= 0:
        sys.exit("--minutes: more than 0")
    report = Soak(a).run()
    brief = {k: v for k, v in report.items() if k != "short_recordings"}
    print(json.dumps(brief, indent=2))
    print(f"{len(report['short_recordings'])} recordings checked against the metrics; report in {a.out}/soak.json")
    if report["problems"]:
        print("PROBLEMS:\n  " + "\n  ".join(report["problems"]))
        sys.exit(1)


if __name__ == "__main__":
    main()
