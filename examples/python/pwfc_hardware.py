"""pwfc's hardware interface from Python: be the camera and the mirrors of a
pwfcd that runs with service.hardware = "external".

    python3 -m pip install iceoryx2==0.10.0 numpy
    import pwfc_hardware as hw
    h = hw.Hardware(hw.Description(width=96, height=96, ...), prefix="pwfc")
    while True:
        h.publish_frame(pixels)           # uint16 (height, width), ADU
        c = h.wait_command(h.frame_counter - 1)   # lock-step, or h.poll()
        ...apply c.actuators_nm and c.tip_tilt_nm_per_m...

Everything here is docs/hardware.md in code: the services and their QoS, the
geometry announcement (re-sent every 0.5 s), the frame event, the
light-source handshake (every frame echoes the sequence of the last
HardwareControl applied), the clock (CLOCK_MONOTONIC), the mirror report.
The ctypes structures mirror protocol/src/services.rs and protocol/src/lib.rs
(#[repr(C)], the same iceoryx2 type names): `python3 pwfc_hardware.py
--check-layouts` compares them with `pwfcd hardware --describe --json`, and the
test suite runs that check (tests/tests/hardware_sdk.rs).

The one rule to keep in mind: every frame is answered with one command for
it. A real camera runs at its own rate (say so in `frame_rate_hz`); a
simulator slower than real time says `lock_step=True`, waits for the command
for each frame before exposing the next (`wait_command`), and pwfc then
counts no deadlines and skips no stale frames.
"""

import ctypes
import dataclasses
import json
import os
import subprocess
import sys
import time
from typing import Optional, Sequence, Tuple

import iceoryx2 as iox2
import numpy as np

INTERFACE_VERSION = 2
MAX_FRAME_PIXELS = 256 * 256
MAX_FRAME_SIDE = 1024
MAX_LENSLETS_ACROSS = 60
MAX_SUBAPERTURES = MAX_LENSLETS_ACROSS * MAX_LENSLETS_ACROSS
MAX_ACTUATORS = (MAX_LENSLETS_ACROSS + 1) ** 2
MAX_PIXELS_PER_SUBAPERTURE = 32
MAX_SETTLE_FRAMES = 1000
NO_MIRROR_REPORT = 2**64 - 1
MIRROR_FLAT = 2**64 - 2
FLAG_TIP_TILT_MIRROR = 1
FLAG_LOCK_STEP = 2
DARK, FLAT, SCIENCE = 0, 1, 2
LIGHT_SOURCES = {DARK: "dark", FLAT: "flat", SCIENCE: "science"}
SLICE_LEN = "pwfc.slice_len"
GEOMETRY_EVERY_S = 0.5


def _named(name):
    """A ctypes structure with pwfc's iceoryx2 type name."""
    def wrap(cls):
        cls.type_name = staticmethod(lambda: name)
        return cls
    return wrap


@_named("pwfc::TruthMetrics")
class TruthMetrics(ctypes.Structure):
    _fields_ = [
        ("residual_rms_nm", ctypes.c_float),
        ("residual_rms_no_tt_nm", ctypes.c_float),
        ("open_loop_rms_nm", ctypes.c_float),
        ("open_loop_rms_no_tt_nm", ctypes.c_float),
        ("strehl_k", ctypes.c_float),
    ]


@_named("pwfc::FrameInfo")
class FrameInfo(ctypes.Structure):
    _fields_ = [
        ("truth", TruthMetrics),
        ("has_truth", ctypes.c_uint32),
        ("light_source", ctypes.c_uint32),
        ("control_sequence", ctypes.c_uint64),
        ("mirror_command_frame", ctypes.c_uint64),
    ]


@_named("pwfc::CameraFrame")
class CameraFrame(ctypes.Structure):
    _fields_ = [
        ("frame_counter", ctypes.c_uint64),
        ("timestamp_ns", ctypes.c_uint64),
        ("width", ctypes.c_uint32),
        ("height", ctypes.c_uint32),
        ("pixels", ctypes.c_uint16 * MAX_FRAME_PIXELS),
    ]


@_named("pwfc::CommandHeader")
class CommandHeader(ctypes.Structure):
    _fields_ = [
        ("frame_counter", ctypes.c_uint64),
        ("timestamp_ns", ctypes.c_uint64),
        ("tip_tilt_nm_per_m", ctypes.c_float * 2),
    ]


@_named("pwfc::HardwareControl")
class HardwareControl(ctypes.Structure):
    _fields_ = [
        ("sequence", ctypes.c_uint64),
        ("light_source", ctypes.c_uint32),
        ("_reserved", ctypes.c_uint32),
    ]


@_named("pwfc::HardwareGeometry")
class HardwareGeometry(ctypes.Structure):
    _fields_ = [
        ("version", ctypes.c_uint32),
        ("flags", ctypes.c_uint32),
        ("frame_width", ctypes.c_uint32),
        ("frame_height", ctypes.c_uint32),
        ("bits_per_pixel", ctypes.c_uint32),
        ("saturation_adu", ctypes.c_uint32),
        ("frame_rate_hz", ctypes.c_double),
        ("electrons_per_adu", ctypes.c_float),
        ("_reserved_c", ctypes.c_uint32),
        ("pixels_per_subaperture", ctypes.c_uint32),
        ("subapertures", ctypes.c_uint32),
        ("origins", (ctypes.c_uint16 * 2) * MAX_SUBAPERTURES),
        ("actuators", ctypes.c_uint32),
        ("_reserved_a", ctypes.c_uint32),
        ("actuator_positions_m", (ctypes.c_double * 2) * MAX_ACTUATORS),
        ("stroke_nm", ctypes.c_float),
        ("tt_stroke_nm_per_m", ctypes.c_float),
        ("settle_frames", ctypes.c_uint32),
        ("_reserved", ctypes.c_uint32),
    ]


@_named("pwfc::HardwareGeometry")
class _HardwareGeometryV1(ctypes.Structure):
    """Version 1's announcement (no camera description): only for the
    "wrong-layout" fault, which plays an old peer."""
    _fields_ = [f for f in HardwareGeometry._fields_
                if f[0] not in ("version", "flags", "frame_width", "frame_height", "bits_per_pixel",
                                "saturation_adu", "frame_rate_hz", "electrons_per_adu", "_reserved_c")]


LAYOUTS = {
    "CameraFrame": CameraFrame,
    "FrameInfo": FrameInfo,
    "TruthMetrics": TruthMetrics,
    "CommandHeader": CommandHeader,
    "HardwareControl": HardwareControl,
    "HardwareGeometry": HardwareGeometry,
}


def check_layouts(interface: dict) -> list:
    """What differs between these structures and pwfc's (`pwfcd hardware
    --describe --json`): one sentence each; empty when they agree."""
    problems = []
    if interface["version"] != INTERFACE_VERSION:
        problems.append(f"pwfc speaks interface version {interface['version']}, this module {INTERFACE_VERSION}")
    constants = {
        "max_frame_pixels": MAX_FRAME_PIXELS, "max_frame_side": MAX_FRAME_SIDE,
        "max_subapertures": MAX_SUBAPERTURES, "max_actuators": MAX_ACTUATORS,
        "max_pixels_per_subaperture": MAX_PIXELS_PER_SUBAPERTURE,
        "max_settle_frames": MAX_SETTLE_FRAMES, "no_mirror_report": NO_MIRROR_REPORT,
        "mirror_flat": MIRROR_FLAT, "flag_tip_tilt_mirror": FLAG_TIP_TILT_MIRROR,
        "flag_lock_step": FLAG_LOCK_STEP, "slice_len_attribute": SLICE_LEN,
    }
    for k, v in constants.items():
        if interface.get(k) != v:
            problems.append(f"{k}: pwfc has {interface.get(k)!r}, this module {v!r}")
    seen = set()
    for layout in interface["layouts"]:
        name = layout["rust"]
        seen.add(name)
        cls = LAYOUTS.get(name)
        if cls is None:
            problems.append(f"{name}: no structure here")
            continue
        if cls.type_name() != layout["type_name"]:
            problems.append(f"{name}: type name {cls.type_name()!r}, pwfc's {layout['type_name']!r}")
        if ctypes.sizeof(cls) != layout["size"] or ctypes.alignment(cls) != layout["align"]:
            problems.append(f"{name}: {ctypes.sizeof(cls)} bytes aligned to {ctypes.alignment(cls)}, "
                            f"pwfc's {layout['size']} aligned to {layout['align']}")
        mine = [(f[0], getattr(cls, f[0]).offset, getattr(cls, f[0]).size) for f in cls._fields_]
        theirs = [(f["name"], f["offset"], f["size"]) for f in layout["fields"]]
        if mine != theirs:
            problems.append(f"{name}: fields (name, offset, bytes) {mine} here, {theirs} in pwfc")
    for name in LAYOUTS:
        if name not in seen:
            problems.append(f"{name}: pwfc does not describe it")
    return problems


@dataclasses.dataclass
class Description:
    """What the hardware announces (HardwareGeometry): the camera, the
    subapertures, the actuators, the settle frames."""
    width: int
    height: int
    pixels_per_subaperture: int
    origins: Sequence[Tuple[int, int]]
    actuator_positions_m: Sequence[Tuple[float, float]]
    stroke_nm: float
    bits_per_pixel: int = 16
    saturation_adu: int = 65535
    electrons_per_adu: float = 0.0
    frame_rate_hz: float = 0.0
    tip_tilt_mirror: bool = False
    tt_stroke_nm_per_m: float = 0.0
    lock_step: bool = True
    settle_frames: int = 1

    def validate(self) -> None:
        """The rules pwfc checks (HardwareGeometry::to_geometry), here first
        so that a mistake is named in this process."""
        def bad(why):
            raise ValueError(f"pwfc would refuse this hardware: {why}")
        w, h, p = self.width, self.height, self.pixels_per_subaperture
        if not (1 <= w <= MAX_FRAME_SIDE and 1 <= h <= MAX_FRAME_SIDE and w * h <= MAX_FRAME_PIXELS):
            bad(f"a {w} × {h} frame: 1 to {MAX_FRAME_SIDE} a side, at most {MAX_FRAME_PIXELS} pixels")
        if not 1 <= self.bits_per_pixel <= 16 or not 1 <= self.saturation_adu < 2**self.bits_per_pixel:
            bad(f"{self.bits_per_pixel} bits with saturation at {self.saturation_adu} ADU")
        if not (0 < self.frame_rate_hz <= 100_000 or self.frame_rate_hz == 0 and self.lock_step):
            bad(f"{self.frame_rate_hz} frames per second: give the rate, or 0 with lock_step")
        if not 1 <= p <= MAX_PIXELS_PER_SUBAPERTURE or not 1 <= len(self.origins) <= MAX_SUBAPERTURES:
            bad(f"{len(self.origins)} subapertures of {p} pixels")
        owner = np.full((h, w), -1)
        for s, (x, y) in enumerate(self.origins):
            if x < 0 or y < 0 or x + p > w or y + p > h:
                bad(f"subaperture {s} at ({x}, {y}) is outside the {w} × {h} frame")
            if (owner[y:y + p, x:x + p] >= 0).any():
                bad(f"subaperture {s} overlaps subaperture {owner[y:y + p, x:x + p].max()}")
            owner[y:y + p, x:x + p] = s
        if not 1 <= len(self.actuator_positions_m) <= MAX_ACTUATORS:
            bad(f"{len(self.actuator_positions_m)} actuators")
        if not self.stroke_nm > 0 or self.tip_tilt_mirror and not self.tt_stroke_nm_per_m > 0:
            bad("a stroke that is not positive")
        if not 1 <= self.settle_frames <= MAX_SETTLE_FRAMES:
            bad(f"{self.settle_frames} settle frames")

    def message(self) -> HardwareGeometry:
        g = HardwareGeometry()
        g.version = INTERFACE_VERSION
        g.flags = (FLAG_TIP_TILT_MIRROR if self.tip_tilt_mirror else 0) | (FLAG_LOCK_STEP if self.lock_step else 0)
        g.frame_width, g.frame_height = self.width, self.height
        g.bits_per_pixel, g.saturation_adu = self.bits_per_pixel, self.saturation_adu
        g.frame_rate_hz, g.electrons_per_adu = self.frame_rate_hz, self.electrons_per_adu
        g.pixels_per_subaperture, g.subapertures = self.pixels_per_subaperture, len(self.origins)
        for i, (x, y) in enumerate(self.origins):
            g.origins[i][0], g.origins[i][1] = x, y
        g.actuators = len(self.actuator_positions_m)
        for i, (x, y) in enumerate(self.actuator_positions_m):
            g.actuator_positions_m[i][0], g.actuator_positions_m[i][1] = x, y
        g.stroke_nm, g.tt_stroke_nm_per_m = self.stroke_nm, self.tt_stroke_nm_per_m
        g.settle_frames = self.settle_frames
        return g


@dataclasses.dataclass
class Command:
    """A DM command as it arrived: computed from `frame_counter`."""
    frame_counter: int
    timestamp_ns: int
    actuators_nm: np.ndarray
    tip_tilt_nm_per_m: Tuple[float, float]


def monotonic_ns() -> int:
    """The interface's clock: CLOCK_MONOTONIC, as pwfcd reads it."""
    return time.clock_gettime_ns(time.CLOCK_MONOTONIC)


class Hardware:
    """The camera and mirrors of one pwfc prefix.

    `camera_buffer_frames` must be pwfcd's service.camera_buffer_frames
    (the camera service is made with it; a smaller one on either side is
    refused by name). `faults` breaks one rule on purpose, for
    `pwfcd hardware-check`'s own tests: "no-event" (frames not notified),
    "wrong-clock" (timestamps 10 s ahead), "no-echo" (the handshake not
    answered), "wrong-layout" (version 1's HardwareGeometry: an old peer).
    """

    def __init__(self, description: Description, prefix: str = "pwfc",
                 iceoryx2_root: str = "/tmp/iceoryx2/", camera_buffer_frames: int = 128,
                 faults: Sequence[str] = ()):
        description.validate()
        self.description = description
        self.prefix = prefix
        self.faults = set(faults)
        self.frame_counter = 0
        self.light_source = DARK
        self.control_sequence = 0
        self.last_command: Optional[Command] = None
        self._last_geometry = 0.0
        m = len(description.actuator_positions_m)
        iox2.set_log_level_from_env_or(iox2.LogLevel.Error)
        config = iox2.config.default()
        config.global_cfg.root_path = iox2.Path.new(iceoryx2_root)
        self.node = iox2.NodeBuilder.new().name(iox2.NodeName.new(f"pwfc-hardware-py:{prefix}")) \
            .config(config).create(iox2.ServiceType.Ipc)

        def pubsub(tail, payload, header, buffer, history, attributes=None):
            b = (self.node.service_builder(iox2.ServiceName.new(f"{prefix}/{tail}"))
                 .publish_subscribe(payload))
            if header is not None:
                b = b.user_header(header)
            # pwfc's QoS (daemon/plumbing/src/iox.rs, with_qos): both sides the same.
            b = (b.enable_safe_overflow(True).subscriber_max_buffer_size(buffer)
                 .subscriber_max_borrowed_samples(2).history_size(history)
                 .max_subscribers(2).max_publishers(1).max_nodes(6))
            if attributes is None:
                return b.open_or_create()
            return b.open_or_create_with_attributes(attributes)

        geometry_type = _HardwareGeometryV1 if "wrong-layout" in self.faults else HardwareGeometry
        self._geometry_service = pubsub("hardware/geometry", geometry_type, None, 16, 1)
        self._geometry = self._geometry_service.publisher_builder().create()
        self._frames_service = pubsub("wfs/frames", CameraFrame, FrameInfo, camera_buffer_frames, 0)
        self._frames = self._frames_service.publisher_builder().create()
        self._event = (self.node.service_builder(iox2.ServiceName.new(f"{prefix}/wfs/frames"))
                       .event().max_listeners(4).max_notifiers(2).open_or_create())
        self._notifier = self._event.notifier_builder().create()
        verifier = iox2.AttributeVerifier.new().require(
            iox2.AttributeKey.new(SLICE_LEN), iox2.AttributeValue.new(str(m)))
        self._dm_service = pubsub("dm/commands", iox2.Slice[ctypes.c_float], CommandHeader, 16, 1,
                                  attributes=verifier)
        self._dm = self._dm_service.subscriber_builder().buffer_size(16).create()
        self._control_service = pubsub("hardware/control", HardwareControl, None, 16, 1)
        self._control = self._control_service.subscriber_builder().buffer_size(16).create()
        self._message = description.message()
        if "wrong-layout" in self.faults:
            old = _HardwareGeometryV1()
            for name, _ in old._fields_:
                setattr(old, name, getattr(self._message, name))
            self._message = old
        self.announce()

    @property
    def actuators(self) -> int:
        return len(self.description.actuator_positions_m)

    def announce(self) -> None:
        """Send the geometry (history 1: a daemon that starts later gets it);
        publish_frame re-sends it every 0.5 s."""
        self._geometry.send_copy(self._message)
        self._last_geometry = time.monotonic()

    def poll(self) -> Optional[Command]:
        """Take every light-source request and command waiting; return the
        newest command (None if none came). A request is obeyed at once:
        the frames published after it echo its sequence."""
        while True:
            s = self._control.receive()
            if s is None:
                break
            c = s.payload().contents
            if c.light_source in LIGHT_SOURCES:
                self.light_source = c.light_source
                if "no-echo" not in self.faults:
                    self.control_sequence = c.sequence
            del s
        newest = None
        while True:
            s = self._dm.receive()
            if s is None:
                break
            h = s.user_header().contents
            values = s.payload()
            n = values.len()
            # The 0.10 binding reports a received slice's length in bytes
            # (iceoryx2 issue #1533); either way it must hold the actuators.
            if n not in (self.actuators, self.actuators * 4):
                raise RuntimeError(f"a DM command of {n} (values or bytes): this DM has {self.actuators}")
            a = np.ctypeslib.as_array((ctypes.c_float * self.actuators).from_address(values.as_ptr())).copy()
            newest = Command(h.frame_counter, h.timestamp_ns, a,
                             (h.tip_tilt_nm_per_m[0], h.tip_tilt_nm_per_m[1]))
            del s
        if newest is not None:
            self.last_command = newest
        return newest

    def wait_command(self, frame_counter: int, timeout_s: float = 0.05) -> Optional[Command]:
        """Lock-step: wait until the command computed from `frame_counter`
        (or a later one) arrives, or `timeout_s` passes (pwfc sends none
        while it measures darks); then return the newest command seen."""
        deadline = time.monotonic() + timeout_s
        got = None
        while True:
            c = self.poll()
            got = c or got
            if got is not None and got.frame_counter >= frame_counter:
                return got
            if time.monotonic() > deadline:
                return got
            time.sleep(0.0001)

    def publish_frame(self, pixels: np.ndarray, truth: Optional[TruthMetrics] = None,
                      mirror_command_frame: int = NO_MIRROR_REPORT) -> int:
        """Publish one frame (uint16, (height, width), ADU) with the light
        source and handshake echo in force, notify the frame event, and
        re-send the geometry when due. Returns the frame's counter."""
        d = self.description
        if pixels.shape != (d.height, d.width):
            raise ValueError(f"a frame of {pixels.shape[::-1]} (width, height): this camera announced {d.width} × {d.height}")
        self.poll()
        sample = self._frames.loan_uninit()
        f = sample.payload().contents
        f.frame_counter = self.frame_counter
        f.width, f.height = d.width, d.height
        n = d.width * d.height
        ctypes.memmove(ctypes.addressof(f.pixels), np.ascontiguousarray(pixels, dtype=np.uint16).ctypes.data, 2 * n)
        info = sample.user_header().contents
        info.has_truth = 0 if truth is None else 1
        if truth is not None:
            info.truth = truth
        info.light_source = self.light_source
        info.control_sequence = self.control_sequence
        info.mirror_command_frame = mirror_command_frame
        now = monotonic_ns()
        f.timestamp_ns = now + (10_000_000_000 if "wrong-clock" in self.faults else 0)
        sample.assume_init().send()
        if "no-event" not in self.faults:
            self._notifier.notify()
        self.frame_counter += 1
        if time.monotonic() - self._last_geometry > GEOMETRY_EVERY_S:
            self.announce()
        return self.frame_counter - 1


def pwfcd_interface(pwfcd: str) -> dict:
    """`pwfcd hardware --describe --json`, parsed."""
    out = subprocess.run([pwfcd, "hardware", "--describe", "--json"], check=True,
                         capture_output=True, text=True).stdout
    return json.loads(out)


if __name__ == "__main__":
    if len(sys.argv) >= 2 and sys.argv[1] == "--check-layouts":
        pwfcd = sys.argv[2] if len(sys.argv) > 2 else os.environ.get("PWFCD", "pwfcd")
        problems = check_layouts(pwfcd_interface(pwfcd))
        for p in problems:
            print(f"layout mismatch: {p}", file=sys.stderr)
        print(f"{len(LAYOUTS)} layouts checked against {pwfcd}: "
              f"{'all agree' if not problems else f'{len(problems)} differ'}")
        sys.exit(1 if problems else 0)
    print(__doc__)
