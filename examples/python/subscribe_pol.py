#!/usr/bin/env python3
"""Subscribe to a running pwfcd's POL telemetry over iceoryx2 shared memory
and print each frame's counter, controller mode and POL RMS.

    python3 -m pip install iceoryx2==0.10.0 numpy
    python3 examples/python/subscribe_pol.py --prefix pwfc --frames 1000

Run it as the daemon's user (docs/operations.md, "Installing as a service").
Each sample is a TelemetryHeader (the user header) and a slice of float32, one
per actuator (349 on Keck-II, 2 724 at HAKA's order; the service's attribute
pwfc.slice_len says how many before the first sample). The header below
mirrors protocol/src/services.rs (#[repr(C)] with the same #[type_name]):
iceoryx2 refuses to connect when the name, size or alignment differ, so a
changed layout fails loudly rather than misreads.

Every TRS service, with its header, payload and width, is in the table of
docs/telemetry.md, generated from the one list in protocol/src/services.rs
(Trs::ALL): PREFIX/trs/residual and PREFIX/trs/slopes carry the same header
and a slice, as PREFIX/trs/pol does here.
"""

import argparse
import ctypes
import json
import sys
import time

import iceoryx2 as iox2
import numpy as np

MODES = {0: "integrator", 1: "predictor", 2: "open"}


class TelemetryHeader(ctypes.Structure):
    _fields_ = [
        ("frame_counter", ctypes.c_uint64),
        ("timestamp_ns", ctypes.c_uint64),
        ("filter_id", ctypes.c_uint64),
        ("mode", ctypes.c_uint32),
        ("mix", ctypes.c_float),
    ]

    @staticmethod
    def type_name() -> str:
        return "pwfc::TelemetryHeader"


def slice_len(service) -> int:
    """The actuators per frame the service announces (its attribute pwfc.slice_len)."""
    key = iox2.AttributeKey.new("pwfc.slice_len")
    values = service.attributes.key_values(key)
    if not values:
        raise SystemExit("the POL service does not say its width (pwfc.slice_len): another pwfc version?")
    return int(values[0].to_string())


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--prefix", default="pwfc", help="pwfcd's service.prefix")
    ap.add_argument("--frames", type=int, default=100, help="frames to receive, then exit")
    ap.add_argument("--timeout", type=float, default=30.0,
                    help="seconds to wait for the service and for each frame")
    ap.add_argument("--json", action="store_true", help="one JSON object per frame")
    ap.add_argument("--buffer", type=int, default=1000,
                    help="frames the subscriber may fall behind (at most pwfcd's service.subscriber_buffer_frames)")
    ap.add_argument("--iceoryx2-root", default="/tmp/iceoryx2/",
                    help="pwfcd's service.iceoryx2_root (pwfcctl status --json shows it)")
    a = ap.parse_args()
    if a.frames < 1 or a.buffer < 1 or not (a.timeout > 0 and a.timeout < 1e6):
        ap.error("--frames and --buffer must be at least 1, --timeout a positive number of seconds")

    iox2.set_log_level_from_env_or(iox2.LogLevel.Error)
    # pwfcd's root, not whatever iceoryx2 config file this directory holds.
    config = iox2.config.default()
    config.global_cfg.root_path = iox2.Path.new(a.iceoryx2_root)
    node = iox2.NodeBuilder.new().config(config).create(iox2.ServiceType.Ipc)
    name = iox2.ServiceName.new(f"{a.prefix}/trs/pol")
    deadline = time.monotonic() + a.timeout
    while True:
        try:
            service = (node.service_builder(name)
                       .publish_subscribe(iox2.Slice[ctypes.c_float])
                       .user_header(TelemetryHeader)
                       .open())
            break
        except iox2.PublishSubscribeOpenError as e:
            if time.monotonic() > deadline:
                print(f"no POL service {a.prefix}/trs/pol after {a.timeout:.0f} s ({e}): "
                      "is pwfcd running with this prefix, as this user?", file=sys.stderr)
                return 1
            time.sleep(0.1)
    # Room for a second of frames: Python printing each one can fall behind
    # for a while without losing any (pwfcd allows up to
    # service.subscriber_buffer_frames; a subscriber further behind loses its oldest).
    actuators = slice_len(service)
    subscriber = service.subscriber_builder().buffer_size(a.buffer).create()
    received, last = 0, None
    waited_since = time.monotonic()
    while received < a.frames:
        sample = subscriber.receive()
        if sample is None:
            if time.monotonic() - waited_since > a.timeout:
                print(f"no POL frame for {a.timeout:.0f} s", file=sys.stderr)
                return 1
            time.sleep(0.0005)
            continue
        waited_since = time.monotonic()
        h = sample.user_header().contents
        values = sample.payload()
        # The 0.10 binding reports a received slice's length in bytes
        # (iceoryx2 issue #1533); a fixed one reports elements. Either way the
        # frame must hold the service's width.
        n = values.len()
        if n not in (actuators, actuators * ctypes.sizeof(ctypes.c_float)):
            print(f"a POL frame of {n} (bytes or values) on a service of {actuators} actuators",
                  file=sys.stderr)
            return 1
        x = np.ctypeslib.as_array((ctypes.c_float * actuators).from_address(values.as_ptr()))
        rms = float(np.sqrt(np.mean(x.astype(np.float64) ** 2)))
        if a.json:
            print(json.dumps({"frame_counter": h.frame_counter, "mode": MODES.get(h.mode, h.mode),
                              "filter_id": h.filter_id, "mix": h.mix, "pol_rms_nm": rms}))
        else:
            gap = "" if last is None or h.frame_counter == last + 1 else f"  (gap: {h.frame_counter - last - 1} frames)"
            print(f"frame {h.frame_counter}  {MODES.get(h.mode, h.mode):10s}  POL rms {rms:8.1f} nm{gap}")
        last = h.frame_counter
        received += 1
        del sample
    return 0


if __name__ == "__main__":
    sys.exit(main())
