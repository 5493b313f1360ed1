#!/usr/bin/env python3
"""The loop's wake-up delay while filters are built, at HAKA's order
(deploy/haka.toml), with the worker training beside the loop against a
remote trainer (`pwfcd trainer` through `pwfcd link serve`): docs/link.md.

    python3 scripts/link_haka.py --out DIR [--rate 100] [--frames 10000] [--seconds 240]

Two phases, one after the other, on the same configuration:
  local   predictor.trainer = "local": the daemon's worker builds (SCHED_IDLE, one thread)
  remote  predictor.trainer = "remote": `pwfcd trainer --threads 1` builds, started
          under SCHED_IDLE as well (chrt -i 0) when it runs on this same machine,
          so that the two differ only in where the build's work is done; on a
          host of its own it takes nothing from the loop at all
Each second it reads `pwfcctl status --json`: the last second's wake-up p50
(camera published -> the loop has the frame) and whether a build is running
(the worker's `building`; in the remote phase the trainer's log between
"building a filter" and "filter built", and the daemon's validation of what
it offered). It also reads the daemon's CPU time (/proc/PID/stat).
Writes DIR/summary.json and DIR/summary.md.
"""
import argparse
import datetime
import json
import os
import shutil
import signal
import statistics
import subprocess
import sys
import threading
import time

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
PWFCD = os.path.join(ROOT, "target/release/pwfcd")
PWFCCTL = os.path.join(ROOT, "target/release/pwfcctl")


def start(args, log, idle=False):
    cmd = (["chrt", "-i", "0"] if idle else []) + [PWFCD] + args
    return subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=open(log, "w"))


def status(prefix):
    out = subprocess.run([PWFCCTL, "--prefix", prefix, "status", "--json"],
                         capture_output=True, text=True, timeout=10)
    return json.loads(out.stdout) if out.returncode == 0 else None


def cpu_seconds(pid):
    with open(f"/proc/{pid}/stat") as f:
        fields = f.read().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def trainer_building(log):
    """Whether the trainer's log says a build is running now."""
    try:
        text = open(log).read()
    except OSError:
        return False
    started = text.count("building a filter")
    ended = text.count("filter built") + text.count("the build was rejected")
    return started > ended


def phase(name, a, out):
    prefix = f"linkhaka{os.getpid()}{name}"
    sets = ["--config", os.path.join(ROOT, "deploy/haka.toml"),
            "--set", f"service.prefix={prefix}",
            "--set", f"loop.frame_rate_hz={a.rate}",
            "--set", f"predictor.training_frames={a.frames}",
            "--set", "predictor.validation_frames=1000",
            "--set", "predictor.rebuild_interval_s=30",
            "--set", "predictor.mix=0.4",
            "--set", "realtime.status_interval_s=1",
            "--set", f"link.listen=[\"tcp/127.0.0.1:{a.port}\"]",
            "--set", f"link.connect=[\"tcp/127.0.0.1:{a.port}\"]",
            "--set", f"predictor.trainer={'local' if name == 'local' else 'remote'}"]
    procs = []
    dlog = os.path.join(out, f"{name}-daemon.log")
    daemon = start(sets + ["run"], dlog)
    procs.append(daemon)
    tlog = os.path.join(out, f"{name}-trainer.log")
    try:
        t0 = time.time()
        while "loop closed" not in open(dlog).read():
            if daemon.poll() is not None or time.time() - t0 > 300:
                sys.exit(f"the daemon did not close the loop: {dlog}")
            time.sleep(1)
        if name == "remote":
            procs.append(start(sets + ["link", "serve"], os.path.join(out, "remote-serve.log")))
            procs.append(start(sets + ["trainer", "--threads", "1"], tlog, idle=True))
        samples = []
        cpu0 = cpu_seconds(daemon.pid)
        t_start = time.time()
        while time.time() - t_start < a.seconds:
            time.sleep(1)
            s = status(prefix)
            if s is None:
                continue
            building = bool(s["worker"]["building"]) or (name == "remote" and trainer_building(tlog))
            samples.append({
                "t_s": round(time.time() - t_start, 1),
                "building": building,
                "daemon_validating": bool(s["worker"]["building"]),
                "wake_up_p50_us": s["wake_up_us"]["p50"],
                "compute_p50_us": s["compute_us"]["p50"],
                "deadline_misses": s["deadline_misses"],
                "frame": s["frame"],
                "filter": (s.get("filter") or {}).get("id"),
                "builds": s["worker"]["builds"],
                "remote_accepted": s["worker"].get("remote_accepted", 0),
            })
        cpu = cpu_seconds(daemon.pid) - cpu0
        last = samples[-1] if samples else {}
    finally:
        for p in reversed(procs):
            if p.poll() is None:
                p.send_signal(signal.SIGINT)
        for p in reversed(procs):
            try:
                p.wait(timeout=60)
            except subprocess.TimeoutExpired:
                p.kill()
    # The first second's window may hold no frame yet (frame 0).
    counted = [x for x in samples if x["frame"] > 0]
    during = [x["wake_up_p50_us"] for x in samples if x["building"]]
    idle = [x["wake_up_p50_us"] for x in samples if not x["building"]]
    med = lambda v: round(statistics.median(v), 1) if v else None
    return {
        "phase": name,
        "seconds": a.seconds,
        "daemon_cpu_s": round(cpu, 1),
        "filters_in_service": last.get("builds"),
        "remote_accepted": last.get("remote_accepted"),
        "seconds_building": len(during),
        "wake_up_p50_us_during_builds": med(during),
        "wake_up_p50_us_otherwise": med(idle),
        "deadline_misses": (last.get("deadline_misses", 0) - counted[0]["deadline_misses"]) if counted else None,
        "frames": (last.get("frame", 0) - counted[0]["frame"]) if counted else None,
        "samples": samples,
    }


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", required=True)
    ap.add_argument("--rate", type=float, default=100.0)
    ap.add_argument("--frames", type=int, default=10000, help="predictor.training_frames")
    ap.add_argument("--seconds", type=int, default=240, help="seconds watched in each phase after the loop closed")
    ap.add_argument("--port", type=int, default=17447)
    ap.add_argument("--phases", default="local,remote", help="which phases, in order")
    a = ap.parse_args()
    for tool in (PWFCD, PWFCCTL):
        if not os.path.exists(tool):
            sys.exit(f"{tool} not found: cargo build --release first")
    if shutil.which("chrt") is None:
        sys.exit("chrt not found (util-linux)")
    os.makedirs(a.out, exist_ok=True)
    started = datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds")
    phases = [phase(p, a, a.out) for p in a.phases.split(",")]
    summary = {"started": started, "command": " ".join(sys.argv), "rate_hz": a.rate,
               "training_frames": a.frames, "phases": phases}
    with open(os.path.join(a.out, "summary.json"), "w") as f:
        json.dump(summary, f, indent=1)
    rows = ["| trainer | seconds with a build running | wake-up p50 during builds (median of 1 s windows) | otherwise | daemon CPU | filters in service | deadline misses / frames |",
            "|---|---|---|---|---|---|---|"]
    for p in phases:
        rows.append(f"| {p['phase']} | {p['seconds_building']} of {p['seconds']} | {p['wake_up_p50_us_during_builds']} µs | {p['wake_up_p50_us_otherwise']} µs | {p['daemon_cpu_s']} s | {p['filters_in_service']} | {p['deadline_misses']} / {p['frames']} |")
    text = f"HAKA ({a.rate} Hz, l = {a.frames}), started {started}: `{summary['command']}`\n\n" + "\n".join(rows) + "\n"
    with open(os.path.join(a.out, "summary.md"), "w") as f:
        f.write(text)
    print(text)


if __name__ == "__main__":
    main()
