#!/usr/bin/env python3
"""An example throttle-position firmware written from ``dbc/etcs.dbc`` alone.

This is what an ECU engineer who has only the bus contract would write: it imports
python-can, cantools and the standard library, nothing of the etcs-hil repository. It
answers every valid, fresh ETC_Status with one ETC_Command (a PD law with feed-forward
and a small integral) and goes to a safe state (Enable = 0, 0 V) when the throttle's
position sensors disagree or the statuses stop coming.

Three layers, so that the logic can be tested without a bus:

* :class:`Codec`: cantools encodes and decodes every frame; it adds the DBC's CRC-8
  (SAE J1850) and checks it on reception. No byte layout is written by hand.
* :class:`ThrottleFirmware`: pure logic. Decoded frames in (:class:`Incoming`), frames to
  send out (:class:`Outgoing`); the time comes in as an argument.
* :func:`main`: the bus, the signals, the loop.

``--bug NAME`` seeds a realistic firmware mistake (see :data:`BUGS` and docs/firmware.md), so
that a test rig can show it catches it.

The plant. The rig's throttle comes in two profiles with the same mechanics (inertia,
spring, damping) but input gains 17 times apart: the paper's ``n^2 k_t / R_a`` (about
1430 rad/s^2 per volt) and the physical ``n k_t / R_a`` (about 84 rad/s^2 per volt, with a
12 V supply, end stops and stiction). One set of fixed volt gains cannot be both fast on
the weak one and stable at 1 ms on the strong one, so the law is designed in acceleration
units and the firmware identifies the input gain (rad/s^2 per volt) from the statuses it
sees, by least squares on the plate's measured acceleration against the applied voltage.
It starts from the strong (cautious) value; on the weak plant it has learned the truth
within a few milliseconds of the first move.
"""

from __future__ import annotations

import argparse
import math
import os
import signal
import sys
import time
from collections import deque
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import can
import cantools

DEFAULT_DBC = Path(__file__).resolve().parents[2] / "dbc/etcs.dbc"

COMMAND = "ETC_Command"
STATUS = "ETC_Status"
SENSORS = "ETC_Sensors"
TARGET = "ETC_Target"
LIMITS = "ETC_Limits"
RECEIVED = (STATUS, SENSORS, TARGET, LIMITS)

#: name -> what the seeded mistake does (docs/firmware.md's table says what a rig should catch).
BUGS: dict[str, str] = {
    "no_tps_check": "never checks the TPS tracks: keeps driving through a disagreement",
    "slow_safe": "goes to the safe state only after 30 consecutive implausible statuses",
    "no_recovery": "never leaves the safe state once entered",
    "repeat_counter": "repeats its alive counter on every 7th command",
    "bad_crc": "every 100th command has a wrong CRC",
    "late_answer": "answers each status 1.5 periods late",
    "enable_with_request": "in the safe state sends Enable = 0 but keeps the last law output in VoltageRequest",
    "talks_in_silence": "while no status comes for more than 3 periods, sends commands on its own timer",
    "double_answer": "every 50th status is answered with two commands",
    "sluggish": "gains divided by 6: stable and inside the bounds, but far too slow",
    "stale_reaction": "the law uses the status of 30 periods ago (a 30-period transport delay)",
    "wrong_dlc": "every 100th command is sent with DLC 8 (zero padding)",
    "sends_target": "once per 100 statuses also sends an ETC_Target frame (the rig's message)",
}

# --- CRC-8 SAE J1850, as the DBC's comment defines it -------------------------------------


def crc8_j1850(data: bytes | bytearray) -> int:
    """CRC-8 SAE J1850: poly 0x1D, init 0xFF, final XOR 0xFF, MSB first."""
    crc = 0xFF
    for byte in data:
        crc ^= byte
        for _ in range(8):
            crc = ((crc << 1) ^ 0x1D) & 0xFF if crc & 0x80 else (crc << 1) & 0xFF
    return crc ^ 0xFF


def frame_crc(frame_id: int, data: bytes | bytearray) -> int:
    """The contract's CRC of a frame: identifier low byte, high byte, then payload bytes 1..DLC-1."""
    return crc8_j1850(bytes((frame_id & 0xFF, (frame_id >> 8) & 0xFF)) + bytes(data[1:]))


# --- Frames as the logic sees them --------------------------------------------------------


@dataclass(frozen=True)
class Incoming:
    """A received frame, decoded. ``valid`` = right length and CRC (the counter is the logic's business)."""

    name: str
    signals: dict[str, float]
    valid: bool = True


@dataclass(frozen=True)
class Outgoing:
    """A frame to send. The codec adds the CRC; ``Counter`` is in ``signals``."""

    name: str
    signals: dict[str, float]
    dlc: int | None = None  # None = the DBC's length; more = zero padding
    corrupt_crc: bool = False  # send a wrong CRC (a seeded bug)
    delay_s: float = 0.0  # wait this long before sending (a seeded bug)


class Codec:
    """cantools for every encode and decode, plus the contract's CRC."""

    def __init__(self, db: Any) -> None:
        self.db = db
        self.by_id = {message.frame_id: message for message in db.messages}
        self.command_id = db.get_message_by_name(COMMAND).frame_id

    def decode(self, msg: can.Message) -> Incoming | None:
        """The frame as the logic takes it; None for a frame the firmware does not read."""
        message = self.by_id.get(msg.arbitration_id)
        if message is None or message.name not in RECEIVED or msg.is_remote_frame or msg.is_error_frame:
            return None
        data = bytes(msg.data)
        if len(data) != message.length:
            return Incoming(message.name, {}, valid=False)
        try:
            signals = message.decode(data, decode_choices=False, scaling=True)
        except Exception:  # a frame cantools cannot decode is as bad as a wrong CRC
            return Incoming(message.name, {}, valid=False)
        valid = signals["CRC"] == frame_crc(message.frame_id, data)
        return Incoming(message.name, {k: float(v) for k, v in signals.items()}, valid=valid)

    def encode(self, out: Outgoing) -> can.Message:
        message = self.db.get_message_by_name(out.name)
        signals = {name: 0 for name in message.signal_tree}
        signals.update(out.signals)
        signals["CRC"] = 0
        data = message.encode(signals, scaling=True, strict=True)
        crc = frame_crc(message.frame_id, data)
        signals["CRC"] = crc ^ 0x5A if out.corrupt_crc else crc
        data = bytearray(message.encode(signals, scaling=True, strict=True))
        if out.dlc is not None and out.dlc > len(data):
            data.extend(bytes(out.dlc - len(data)))
        return can.Message(arbitration_id=message.frame_id, is_extended_id=False, data=data)


# --- The law ------------------------------------------------------------------------------

# The throttle body's nominal mechanics (the same in both plant profiles), SI units.
INERTIA = 1.15e-3  # kg m^2 at the plate
SPRING = 0.0247  # N m/rad
LIMP_HOME = 0.0349  # rad
PRELOAD = 0.107  # N m, limp-home preload
AIRFLOW = 0.02  # N m, closing
DAMPING = 16.95**2 * (1.6e-6 + 0.016 * 0.016 / 2.8) + 4.0e-4  # N m s/rad: motor, bearings, back-EMF
COULOMB = 0.0048  # N m

OUTPUT_LIMIT = 12.0  # V: the supply

# The input gain b (rad/s^2 per volt at standstill) the identification may find, and where it starts.
GAIN_STRONG = 16.95**2 * 0.016 / 2.8 / INERTIA  # the paper's n^2 k_t / (R_a J), ~1430
GAIN_MIN, GAIN_MAX = 30.0, 3000.0
GAIN_PRIOR_WEIGHT = 0.5  # V^2: worth half a sample at 1 V
MOVING = 0.05  # rad/s: slower is standing still (the status quantum is 0.005)
STUCK_DECAY = 0.97  # per status of a plate stuck far from its target
FAR = 0.02  # rad: a plate this far from its target is on its way (no integrating, and it should move)

# Acceleration-domain gains: closed loop e'' + (KD + a) e' + KP e + KI int(e) = 0.
KP = 3600.0  # 1/s^2   (60 rad/s)
KD = 120.0 - DAMPING / INERTIA  # 1/s: the total damping 2 x 60 /s, the plant's own included
KI = 36000.0  # 1/s^3: a small integral (its zero near 10 /s), for what the feed-forward misses


def spring_torque(angle: float, target: float) -> float:
    """Return spring and air flow at the target, linear part at the angle [N m, closing]."""
    preload_sign = max(-1.0, min(1.0, (target - LIMP_HOME) / 0.002))
    return SPRING * (angle - LIMP_HOME) + PRELOAD * preload_sign + AIRFLOW


class GainEstimator:
    """Least squares on b in  omega' = b V - a omega - (spring + friction) / J,  one status at a time."""

    def __init__(self, period_s: float) -> None:
        self.period_s = period_s
        self.svv = GAIN_PRIOR_WEIGHT
        self.svy = GAIN_PRIOR_WEIGHT * GAIN_STRONG
        self.previous: tuple[float, float, bool] | None = None
        self.fitted = False  # a measured sample has gone into the fit

    @property
    def gain(self) -> float:
        return min(max(self.svy / self.svv, GAIN_MIN), GAIN_MAX)

    def update(self, angle: float, rate: float, applied_v: float, usable: bool, far: bool) -> None:
        """Take one status: ``applied_v`` is the voltage in force since the previous status.

        ``far``: the plate is well away from its target. If, before the first fit, it stands
        still there while driven and the supply has room, the gain is taken for smaller (the
        strong first guess makes the law push too softly to break the plate free): the search
        the least squares cannot do on a plate that does not move. Once fitted, a plate that
        stands still is a fault (stuck, or in the safe state), not a wrong gain.
        """
        previous, self.previous = self.previous, (angle, rate, usable)
        if previous is None or not (usable and previous[2]):
            return
        angle0, rate0, _ = previous
        still = max(abs(rate0), abs(rate)) < MOVING
        if not self.fitted and far and still and 0.05 <= abs(applied_v) < 0.95 * OUTPUT_LIMIT:
            self.svy *= STUCK_DECAY
            return
        # Sliding in one direction, clear of the limp-home kink and driven: the model holds.
        if abs(applied_v) < 0.3 or rate0 * rate <= 0 or min(abs(rate0), abs(rate)) < MOVING:
            return
        mid_angle, mid_rate = 0.5 * (angle0 + angle), 0.5 * (rate0 + rate)
        if abs(mid_angle - LIMP_HOME) < 0.005:
            return
        spring = SPRING * (mid_angle - LIMP_HOME) + PRELOAD * math.copysign(1.0, mid_angle - LIMP_HOME) + AIRFLOW
        load = (spring + COULOMB * math.copysign(1.0, mid_rate) + DAMPING * mid_rate) / INERTIA
        y = (rate - rate0) / self.period_s + load
        self.svv += applied_v * applied_v
        self.svy += applied_v * y
        self.fitted = True


@dataclass
class Law:
    """PD with feed-forward and a small integral, in volts through the identified input gain."""

    period_s: float
    gain_scale: float = 1.0  # the sluggish bug divides the gains
    integral: float = 0.0  # rad s
    last_output: float = 0.0

    def reset(self) -> None:
        self.integral = 0.0

    def step(self, angle: float, rate: float, target: tuple[float, float, float], gain: float) -> float:
        """The voltage for one status; ``gain`` is the input gain b [rad/s^2 per V]."""
        target_angle, target_rate, target_accel = target
        kp = KP / gain * self.gain_scale  # V/rad
        kd = KD / gain * self.gain_scale  # V s/rad
        ki = KI / gain * self.gain_scale  # V/(rad s)
        error = target_angle - angle
        # Feed-forward: the torque the target needs (inertia, damping, spring and air flow), in volts.
        torque = INERTIA * target_accel + DAMPING * target_rate + spring_torque(angle, target_angle)
        feed_forward = torque / (INERTIA * gain)
        unclipped = kp * error + kd * (target_rate - rate) + ki * self.integral + feed_forward
        output = min(max(unclipped, -OUTPUT_LIMIT), OUTPUT_LIMIT)
        # Anti-windup: no integrating into the limit, nor during a large move (the integral is for the last mrad).
        if abs(error) < FAR and (output == unclipped or (unclipped > 0) != (error > 0)):
            self.integral += error * self.period_s
        self.last_output = output
        return output


# --- The firmware's logic -----------------------------------------------------------------

TPS_LOW, TPS_HIGH = 0.25, 4.75  # V: outside = open circuit or short
TPS_SUM, TPS_SUM_TOLERANCE = 5.0, 0.127  # V: TPS1 + TPS2 = reference
MISSING_LIMIT = 10  # missing statuses in a row -> safe state
IMPLAUSIBLE_LIMIT = 1  # implausible statuses in a row -> safe state
RECOVERY_STATUSES = 10  # consecutive plausible statuses -> leave the safe state


@dataclass
class ThrottleFirmware:
    """Frames in, frames out; no bus, no clock of its own (``now`` is an argument)."""

    period_s: float = 0.001
    bugs: frozenset[str] = frozenset()
    target: tuple[float, float, float] | None = None
    limits: dict[str, float] | None = None
    tps: tuple[float, float] | None = None
    safe: bool = False
    entries: int = 0  # times the safe state was entered
    recoveries: int = 0
    law: Law = field(init=False)
    estimator: GainEstimator = field(init=False)

    def __post_init__(self) -> None:
        unknown = set(self.bugs) - set(BUGS)
        if unknown:
            raise ValueError(f"unknown bug(s): {', '.join(sorted(unknown))}")
        self.law = Law(self.period_s, gain_scale=1.0 / 6.0 if "sluggish" in self.bugs else 1.0)
        self.estimator = GainEstimator(self.period_s)
        self._last_counter: dict[str, int] = {}
        self._status_counter: int | None = None
        self._rejected_run = 0  # statuses rejected (CRC, length) since the last fresh one
        self._repeated_run = 0  # statuses repeating the last counter since the last fresh one
        self._targets_since_status = 0  # a target comes every period: one more than one = a status missed
        self._implausible_run = 0
        self._plausible_run = 0
        self._counter = 15  # own alive counter: the first command carries 0
        self._commands = 0  # commands built
        self._statuses = 0  # fresh statuses answered
        self._history: deque[tuple[float, float]] = deque(maxlen=31)  # (angle, rate), for stale_reaction
        self._last_status_at: float | None = None
        self._last_command_at: float | None = None
        self._last_enable = 0
        self._last_request = 0.0
        self._target_counter = 15

    # -- reception

    def handle(self, frame: Incoming, now: float = 0.0) -> list[Outgoing]:
        """Take one decoded frame; the frames to send in answer (only a status is answered)."""
        if frame.name == STATUS:
            return self._status(frame, now)
        if frame.name == TARGET and self._status_counter is not None:
            self._targets_since_status += 1  # a period has passed, whatever the frame's state
            self._check_missing()
        if not frame.valid or not self._fresh(frame):
            return []
        s = frame.signals
        if frame.name == TARGET:
            self.target = (s["TargetAngle"], s["TargetRate"], s["TargetAccel"])
        elif frame.name == LIMITS:
            self.limits = {k: v for k, v in s.items() if k not in ("CRC", "Counter")}
        elif frame.name == SENSORS:
            self.tps = (s["Tps1Voltage"], s["Tps2Voltage"])
        return []

    def tick(self, now: float) -> list[Outgoing]:
        """Called when no frame came for a while. Correct firmware sends nothing while the statuses are away."""
        if "talks_in_silence" not in self.bugs or self._last_status_at is None:
            return []
        silent = now - self._last_status_at > 3 * self.period_s
        due = self._last_command_at is None or now - self._last_command_at >= self.period_s
        if silent and due:
            return [self._command(self._last_enable, self._last_request, now)]
        return []

    def _fresh(self, frame: Incoming) -> bool:
        counter = int(frame.signals["Counter"])
        if self._last_counter.get(frame.name) == counter:
            return False
        self._last_counter[frame.name] = counter
        return True

    def _missing(self, lost_by_counter: int = 0) -> int:
        """Statuses missing since the last fresh one, by the best of three counts."""
        by_frames = self._repeated_run + max(self._rejected_run, lost_by_counter)
        return max(by_frames, self._targets_since_status - 1)

    def _check_missing(self) -> None:
        if self._missing() >= MISSING_LIMIT:
            self._enter_safe()

    def _status(self, frame: Incoming, now: float) -> list[Outgoing]:
        if not frame.valid:
            self._rejected_run += 1
            self._check_missing()
            return []
        counter = int(frame.signals["Counter"])
        if counter == self._status_counter:
            self._repeated_run += 1
            self._check_missing()
            return []
        lost = 0 if self._status_counter is None else (counter - self._status_counter - 1) % 16
        gap = self._missing(lost)
        self._status_counter = counter
        self._rejected_run = self._repeated_run = self._targets_since_status = 0
        self._last_status_at = now
        self._statuses += 1

        s = frame.signals
        angle, rate = s["ThrottleAngle"], s["AngularRate"]
        usable = not (s["EndStopContact"] or s["CommandTimeout"])
        far = self.target is not None and abs(self.target[0] - angle) > FAR
        self.estimator.update(angle, rate, s["AppliedVoltage"], usable, far)
        self._history.append((angle, rate))

        if gap >= MISSING_LIMIT:
            self._enter_safe()  # the status that ends a gap is itself faulty
            self._plausible_run = 0
        elif self._plausible():
            self._implausible_run = 0
            if self.safe:
                self._plausible_run += 1
                if self._plausible_run >= RECOVERY_STATUSES and "no_recovery" not in self.bugs:
                    self.safe = False
                    self.recoveries += 1
                    self.law.reset()
        else:
            self._implausible_run += 1
            self._plausible_run = 0
            limit = 30 if "slow_safe" in self.bugs else IMPLAUSIBLE_LIMIT
            if self._implausible_run >= limit:
                self._enter_safe()

        if self.safe or self.target is None:
            enable = 0
            request = self.law.last_output if "enable_with_request" in self.bugs and self.safe else 0.0
        else:
            law_angle, law_rate = self._history[0] if "stale_reaction" in self.bugs else (angle, rate)
            enable, request = 1, self.law.step(law_angle, law_rate, self.target, self.estimator.gain)

        delay = 1.5 * self.period_s if "late_answer" in self.bugs else 0.0
        out = [self._command(enable, request, now, delay)]
        if "double_answer" in self.bugs and self._statuses % 50 == 0:
            out.append(self._command(enable, request, now, delay))
        if "sends_target" in self.bugs and self._statuses % 100 == 0:
            out.append(self._foreign_target())
        return out

    def _plausible(self) -> bool:
        if self.tps is None:
            return False  # nothing to check the status against
        if "no_tps_check" in self.bugs:
            return True
        tps1, tps2 = self.tps
        in_range = TPS_LOW <= tps1 <= TPS_HIGH and TPS_LOW <= tps2 <= TPS_HIGH
        return in_range and abs(tps1 + tps2 - TPS_SUM) <= TPS_SUM_TOLERANCE

    def _enter_safe(self) -> None:
        if not self.safe:
            self.safe = True
            self.entries += 1
        self._plausible_run = 0

    # -- transmission

    def _command(self, enable: int, request: float, now: float, delay_s: float = 0.0) -> Outgoing:
        self._commands += 1
        n = self._commands
        if not ("repeat_counter" in self.bugs and n % 7 == 0):
            self._counter = (self._counter + 1) % 16
        self._last_command_at = now
        self._last_enable, self._last_request = enable, request
        signals = {"Counter": self._counter, "Enable": enable, "VoltageRequest": round(request, 3)}
        return Outgoing(
            COMMAND,
            signals,
            dlc=8 if "wrong_dlc" in self.bugs and n % 100 == 0 else None,
            corrupt_crc="bad_crc" in self.bugs and n % 100 == 0,
            delay_s=delay_s,
        )

    def _foreign_target(self) -> Outgoing:
        self._target_counter = (self._target_counter + 1) % 16
        angle, rate, accel = self.target or (LIMP_HOME, 0.0, 0.0)
        signals = {"Counter": self._target_counter, "TargetAngle": angle, "TargetRate": rate, "TargetAccel": accel}
        return Outgoing(TARGET, signals)


# --- The program --------------------------------------------------------------------------


class _Parser(argparse.ArgumentParser):
    def error(self, message: str) -> None:  # type: ignore[override]
        """One line on stderr, exit 2."""
        sys.stderr.write(f"{self.prog}: error: {message}\n")
        sys.exit(2)


def _bus_kwarg(item: str) -> tuple[str, Any]:
    key, sep, value = item.partition("=")
    if not sep or not key:
        raise argparse.ArgumentTypeError(f"expected KEY=VALUE, got {item!r}")
    for kind in (int, float):
        try:
            return key.replace("-", "_"), kind(value)
        except ValueError:
            pass
    return key.replace("-", "_"), {"true": True, "false": False}.get(value.lower(), value)


def _period(text: str) -> float:
    value = float(text)
    if not (1e-5 <= value <= 1.0) or not math.isfinite(value):
        raise argparse.ArgumentTypeError(f"expected a period in seconds between 1e-05 and 1, got {text}")
    return value


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    parser = _Parser(
        prog="etb_firmware.py", description="Example throttle-position firmware, written from the DBC alone."
    )
    parser.add_argument("-i", "--interface", default=os.environ.get("ETCS_INTERFACE"),
                        help="python-can interface (default: $ETCS_INTERFACE)")  # fmt: skip
    parser.add_argument("-c", "--channel", default=os.environ.get("ETCS_CHANNEL"),
                        help="python-can channel (default: $ETCS_CHANNEL)")  # fmt: skip
    parser.add_argument("-b", "--bitrate", type=int, help="bitrate in bit/s, where the interface needs it")
    parser.add_argument("--bus-kwargs", nargs="+", type=_bus_kwarg, default=[], metavar="KEY=VALUE",
                        help="more keyword arguments for can.Bus, e.g. port=43200 for udp_multicast")  # fmt: skip
    parser.add_argument("--dbc", type=Path, default=DEFAULT_DBC, help="the contract's DBC (default: %(default)s)")
    parser.add_argument("--bug", action="append", choices=sorted(BUGS), default=[], metavar="NAME",
                        help=f"seed a firmware mistake (repeatable): {', '.join(BUGS)}")  # fmt: skip
    parser.add_argument("--period", type=_period, default=0.001, help="the status period [s] (default 0.001)")
    args = parser.parse_args(argv)
    if not args.interface:
        parser.error("no bus interface: give -i/--interface or set ETCS_INTERFACE")
    if not args.channel:
        parser.error("no bus channel: give -c/--channel or set ETCS_CHANNEL")
    return args


class _Stopped(BaseException):
    """A signal asked the program to stop (a BaseException, like KeyboardInterrupt: no `except Exception` eats it)."""


def _raise_stop(signum: int, frame: Any) -> None:
    raise _Stopped


def run(bus: can.BusABC, codec: Codec, firmware: ThrottleFirmware) -> None:
    """Receive, decide, send, until a signal raises :class:`_Stopped`."""
    echoes: deque[tuple[int, bytes]] = deque(maxlen=16)  # frames we sent, that udp_multicast hands back
    poll_s = firmware.period_s if "talks_in_silence" in firmware.bugs else 0.1
    while True:
        msg = bus.recv(timeout=poll_s)
        now = time.monotonic()
        if msg is None:
            out = firmware.tick(now)
        elif msg.arbitration_id == codec.command_id or (msg.arbitration_id, bytes(msg.data)) in echoes:
            continue
        else:
            frame = codec.decode(msg)
            out = (firmware.handle(frame, now) if frame is not None else []) or firmware.tick(now)
        for item in out:
            if item.delay_s > 0:
                time.sleep(item.delay_s)
            message = codec.encode(item)
            if item.name != COMMAND:
                echoes.append((message.arbitration_id, bytes(message.data)))
            bus.send(message)


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    try:
        db = cantools.database.load_file(str(args.dbc))
        codec = Codec(db)
    except Exception as error:
        print(f"etb_firmware.py: error: cannot load the DBC {args.dbc}: {error}", file=sys.stderr)
        return 2
    firmware = ThrottleFirmware(period_s=args.period, bugs=frozenset(args.bug))
    kwargs: dict[str, Any] = dict(args.bus_kwargs)
    if args.bitrate is not None:
        kwargs["bitrate"] = args.bitrate
    signal.signal(signal.SIGTERM, _raise_stop)
    signal.signal(signal.SIGINT, _raise_stop)
    try:
        bus = can.Bus(interface=args.interface, channel=args.channel, receive_own_messages=False, **kwargs)
    except _Stopped:
        return 0
    except Exception as error:
        print(f"etb_firmware.py: error: cannot open the bus: {error}", file=sys.stderr)
        return 1
    try:
        print("READY", flush=True)
        run(bus, codec, firmware)
    except _Stopped:
        pass
    finally:
        signal.signal(signal.SIGTERM, signal.SIG_IGN)
        signal.signal(signal.SIGINT, signal.SIG_IGN)
        bus.shutdown()
    return 0


if __name__ == "__main__":
    sys.exit(main())
