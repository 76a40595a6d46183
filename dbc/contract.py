"""Encode and check frames of the contract, with alive counters and CRC-8.

Every byte layout, scale and range comes from ``etcs.dbc`` through cantools' signal objects,
compiled per message into a codec at load time (:mod:`dbc.codec`, byte for byte what cantools
encodes and decodes); this module adds the end-to-end protection the DBC comment specifies
(counter + CRC) and the receiver-side bookkeeping (what was rejected, and why). It names the
messages and signals the code uses (:data:`SIGNALS`) and refuses a DBC that lacks one.
"""

from __future__ import annotations

import math
import re
from collections import deque
from collections.abc import Callable, Hashable, Iterable, Mapping
from dataclasses import dataclass, field
from functools import cache
from importlib import resources
from pathlib import Path
from typing import Any, NamedTuple

import can
import cantools
from can.typechecking import CanFilter
from cantools.database.can import Database, Message, Signal

from dbc.codec import MessageCodec, frame_crc, message_codec
from dbc.names import (  # the names, here too: every layer above imports them from this module
    COMMAND,
    COMMAND_ENABLE,
    COMMAND_VOLTAGE,
    CONTROLLER_DIAG,
    COUNTER_SIGNAL,
    CRC_SIGNAL,
    DIAG_ETA_HAT,
    DIAG_FAIL_SAFE,
    DIAG_LAW,
    DIAG_TRACKING_ERROR,
    DIAG_VIRTUAL_ERROR,
    FAULT_STATUS,
    FAULT_STATUS_ACTIVE,
    FAULT_STATUS_COUNT,
    FAULT_STATUS_LAST_COMMAND,
    FAULT_STATUS_RIG_CONTROL,
    LIMITS,
    LIMITS_SIGNALS,
    RIG_ACTIVATE,
    RIG_DURATION,
    RIG_FAULT_COMMAND,
    RIG_KIND,
    RIG_TARGET,
    RIG_VALUE,
    RIG_VALUE_GIVEN,
    SENSORS,
    SENSORS_CURRENT,
    SENSORS_TPS1,
    SENSORS_TPS2,
    STATUS,
    STATUS_ANGLE,
    STATUS_APPLIED_VOLTAGE,
    STATUS_END_STOP,
    STATUS_RATE,
    STATUS_REJECTED,
    STATUS_SATURATED,
    STATUS_TIMEOUT,
    TARGET,
    TARGET_ACCEL,
    TARGET_ANGLE,
    TARGET_RATE,
)
from etcs_common.errors import ContractError

#: Every message, its builder's signal names: checked against the DBC when the contract loads.
SIGNALS: dict[str, tuple[str, ...]] = {
    STATUS: (STATUS_TIMEOUT, STATUS_SATURATED, STATUS_END_STOP, STATUS_REJECTED, STATUS_ANGLE, STATUS_RATE,
             STATUS_APPLIED_VOLTAGE),
    COMMAND: (COMMAND_ENABLE, COMMAND_VOLTAGE),
    SENSORS: (SENSORS_TPS1, SENSORS_TPS2, SENSORS_CURRENT),
    TARGET: (TARGET_ANGLE, TARGET_RATE, TARGET_ACCEL),
    LIMITS: LIMITS_SIGNALS,
    CONTROLLER_DIAG: (DIAG_LAW, DIAG_FAIL_SAFE, DIAG_ETA_HAT, DIAG_TRACKING_ERROR, DIAG_VIRTUAL_ERROR),
    FAULT_STATUS: (FAULT_STATUS_RIG_CONTROL, FAULT_STATUS_LAST_COMMAND, FAULT_STATUS_ACTIVE, FAULT_STATUS_COUNT),
    RIG_FAULT_COMMAND: (RIG_ACTIVATE, RIG_VALUE_GIVEN, RIG_KIND, RIG_TARGET, RIG_VALUE, RIG_DURATION),
}  # fmt: skip

COUNTER_MODULO = 16
#: Foreign frames of one own ID that continue each other's alive counter before a node stops
#: (4 frames in sequence): a second rig makes them within 4 ms; random frames need ~10^6.
SECOND_SENDER_RUN = 3
#: Frames per own ID remembered to recognise their echo. Behind a flood the echo comes back
#: late (measured: more than 8 periods late at 1 kHz under 29 k frames/s on udp_multicast,
#: and the emulator took its own frames for a second rig's). Echoes come back in order, so
#: the one looked for is at the front and the search stays short.
_ECHO_WINDOW = 1024


def dbc_path() -> Path:
    """Where the installed ``etcs.dbc`` is (package data, whatever the working directory)."""
    return Path(str(resources.files("dbc").joinpath("etcs.dbc")))


#: What a DBC file is called: anything else (``/dev/null``, a text file, a secrets file) is refused unparsed.
DBC_SUFFIX = ".dbc"
#: Bytes of a DBC file: real ones are kilobytes to a megabyte or two (VW's PQ catalogue, the largest
#: of the real DBCs this project is tested on, is 100 kB); cantools parses 4 MiB in about 10 s.
MAX_DBC_BYTES = 4 << 20
#: A frame's data length in bytes (CAN FD's largest): cantools' own check of a DBC's DLC of 10^6
#: walks the bits and takes minutes.
MAX_DLC = 64
#: Messages and signals in a DBC: real ones have tens to a few hundred messages and hundreds to a
#: few thousand signals (VW's PQ catalogue: 86 and 1331); cantools and the checks after it take
#: seconds per ten thousand of either.
MAX_DBC_MESSAGES = 10_000
MAX_DBC_SIGNALS = 20_000
#: A DBC message ID: 32 bits, the extended flag (bit 31) included; cantools keeps the low 31 bits
#: of a larger one without a word.
MAX_DBC_FRAME_ID = 0xFFFFFFFF

# cantools' DBC tokens, in its order (formats/dbc: SKIP, NUMBER, WORD, STRING, then one character):
# scanned before cantools parses, so that the limits above are checked before its slow parts run.
_DBC_TOKEN = re.compile(
    r'(?P<skip>[ \r\n\t]+|//.*?\n)|(?P<number>[-+]?\d+\.?\d*(?:[eE][+-]?\d+)?)|(?P<word>[A-Za-z0-9_]+)'
    r'|(?P<string>"(?:\\"|[^"])*?")|(?P<char>.)',
    re.DOTALL,
)


def load_dbc(path: str | Path, *, overlaps_allowed: bool = False) -> tuple[Database, str | None]:
    """A DBC file, through the bounded reader of every input file and within the limits above.

    Any failure is one ContractError line naming the file and quoting nothing of it: a file
    not named ``*.dbc`` is refused unparsed, and a syntax error is its line and column only
    (cantools quotes the line, which may be a secret). ``overlaps_allowed``: a file that
    cantools' strict check refuses only for overlapping signals (real catalogues have some)
    is loaded leniently, and the reason returned.
    """
    from etcs_common.config import read_bounded, shorten, shorten_path
    from etcs_common.errors import ConfigError

    path = Path(path)
    shown = shorten_path(path)
    try:
        raw = read_bounded(path, max_bytes=MAX_DBC_BYTES)
    except ConfigError as exc:
        raise ContractError(str(exc)) from None
    if path.suffix.lower() != DBC_SUFFIX:
        raise ContractError(f"{shown}: expected a DBC file (a name ending in {DBC_SUFFIX}), but got another name")
    text = raw.decode("cp1252", errors="replace")  # cantools' own reading of a .dbc
    _check_dbc_limits(text, shown)
    note = None
    try:
        try:
            db = cantools.database.load_string(text, database_format="dbc", strict=True)
        except cantools.database.UnsupportedDatabaseFormatError as exc:
            if not overlaps_allowed or "overlapping" not in str(exc):
                raise
            note = shorten(" ".join(str(exc).split()), 160)
            db = cantools.database.load_string(text, database_format="dbc", strict=False)
    except cantools.database.UnsupportedDatabaseFormatError as exc:
        raise ContractError(f"{shown}: cannot load as a DBC: {_dbc_problem(exc, text)}") from exc
    except (ValueError, TypeError, OverflowError, RecursionError) as exc:  # a cantools check of its own
        raise ContractError(f"{shown}: cannot load as a DBC: {type(exc).__name__}") from exc
    if not isinstance(db, Database):
        raise ContractError(f"{shown}: not a CAN database")
    for message in db.messages:
        for signal in message.signals:
            if not _finite_range(signal):  # scale 1e308: every range check after this would overflow
                raise ContractError(f"{shown}: signal {shorten(message.name)}.{shorten(signal.name)}: expected a "
                                    "scale, offset and range whose physical values are finite floats, but got more")
    return db, note


def _finite_range(signal: Signal) -> bool:
    """Whether the physical values of a signal's raw range (and its DBC minimum and maximum) are finite floats."""
    try:
        scale, offset = float(signal.scale), float(signal.offset)
        ends = [float(end) for end in (signal.minimum, signal.maximum) if end is not None]
        if not signal.is_float:  # a float signal's raw range is the float's own
            raw_low = -(1 << (signal.length - 1)) if signal.is_signed else 0
            raw_high = (1 << (signal.length - 1)) - 1 if signal.is_signed else (1 << signal.length) - 1
            ends += [float(raw_low) * scale + offset, float(raw_high) * scale + offset]
    except OverflowError:  # cantools keeps an integral scale as an int: 1e308 is 309 digits
        return False
    return all(math.isfinite(x) for x in (scale, offset, *ends))


def _check_dbc_limits(text: str, shown: str) -> None:
    """Refuse a DLC above MAX_DLC, more than MAX_DBC_MESSAGES or MAX_DBC_SIGNALS, from cantools' tokens, unparsed."""
    recent: deque[tuple[str, str]] = deque(maxlen=5)  # the last tokens (kind, text), whitespace left out
    messages = signals = 0
    for match in _DBC_TOKEN.finditer(text):
        kind = match.lastgroup or "char"
        if kind == "skip":
            continue
        recent.append((kind, match.group()))
        if len(recent) == 5 and recent[0] == ("word", "BO_") and [k for k, _ in recent] == [
            "word", "number", "word", "char", "number"
        ] and recent[3][1] == ":":  # BO_ <id> <name> : <dlc>
            messages += 1
            if _number(recent[1][1]) > MAX_DBC_FRAME_ID:  # cantools keeps the low 31 bits: 2**32 + 1 read as 0x001
                raise ContractError(f"{shown}: expected a message ID of at most 32 bits (an extended ID with its "
                                    f"flag bit 31), but got more at line {_line_at(text, match.start())}")  # fmt: skip
            if messages > MAX_DBC_MESSAGES:
                raise ContractError(f"{shown}: expected at most {MAX_DBC_MESSAGES} messages, but got more")
            if _number(recent[4][1]) > MAX_DLC:
                raise ContractError(f"{shown}: expected a message length (DLC) of at most {MAX_DLC} bytes, "
                                    f"but got more at line {_line_at(text, match.start())}")  # fmt: skip
        elif kind == "char" and match.group() == ":" and len(recent) >= 3:  # SG_ <name> [<multiplexing>] :
            before = list(recent)[-4:-1]
            starts = [i for i, token in enumerate(before) if token == ("word", "SG_")]
            if starts and all(k == "word" for k, _ in before[starts[-1] + 1 :]) and len(before) - starts[-1] in (2, 3):
                signals += 1
                if signals > MAX_DBC_SIGNALS:
                    raise ContractError(f"{shown}: expected at most {MAX_DBC_SIGNALS} signals, but got more")


def _line_at(text: str, offset: int) -> int:
    return text.count("\n", 0, offset) + 1


def _number(text: str) -> float:
    """A DBC number as cantools reads a DLC (int(x, 0)); what it cannot read, cantools refuses itself."""
    try:
        return int(text, 0)
    except ValueError:
        return 0


def _dbc_problem(exc: Exception, text: str) -> str:
    """cantools' reason, without the file's text: a syntax error's line and column, a check's own words."""
    import textparser

    cause = getattr(exc, "e_dbc", None) or exc.__cause__ or exc
    if isinstance(cause, (textparser.ParseError, textparser.TokenizeError)):
        offset = min(max(cause.offset, 0), len(text))
        column = offset - (text.rfind("\n", 0, offset) + 1) + 1
        return f"invalid syntax at line {_line_at(text, offset)}, column {column}"
    from etcs_common.config import shorten

    if isinstance(cause, cantools.database.errors.Error):  # its checks name messages and signals, as a key is named
        return shorten(" ".join(str(exc).split()), 160)
    return f"cantools refuses it ({type(cause).__name__})"  # its words quote the file's lines


@cache
def _load_database(path: str) -> Database:
    return load_dbc(path)[0]


class FrameEncoder:
    """Encodes one message of the contract, keeping its alive counter.

    Physical values outside a signal's DBC range are clipped to it (a sensor or DAC
    saturates at its full scale); a non-finite value raises :class:`FrameError` and is
    never put on the bus.
    """

    def __init__(self, message: Message, codec: Callable[[Message], MessageCodec] = message_codec) -> None:
        self.message = message
        self.name = message.name
        self.counter = 0
        self._frame_id = message.frame_id
        self._encode = codec(message).encode

    def encode(self, values: Mapping[str, float], *, timestamp: float = 0.0) -> can.Message:
        payload = self._encode(values, self.counter)
        self.counter = (self.counter + 1) % COUNTER_MODULO
        return data_frame(self._frame_id, payload, timestamp)


_new_message = can.Message.__new__


def data_frame(frame_id: int, payload: bytearray, timestamp: float = 0.0) -> can.Message:
    """``can.Message(arbitration_id=frame_id, is_extended_id=False, data=payload, timestamp=timestamp)``, by field.

    Every field as ``can.Message.__init__`` sets it (``payload`` kept, not copied, as there), at
    half its cost: two nodes make one per frame. A test checks every slot against the constructor's.
    """
    msg = _new_message(can.Message)
    msg.timestamp = timestamp
    msg.arbitration_id = frame_id
    msg.is_extended_id = False
    msg.is_remote_frame = False
    msg.is_error_frame = False
    msg.channel = None
    msg.is_fd = False
    msg.is_rx = True
    msg.bitrate_switch = False
    msg.error_state_indicator = False
    msg.data = payload
    msg.dlc = len(payload)
    return msg


ACCEPTED = "accepted"
NOT_FOR_ME = "not_for_me"
REJECTED = "rejected"


class Received(NamedTuple):
    """What a receiver made of one frame (a named tuple: one per frame, at a third of a frozen dataclass's cost).

    ``outcome``: ``"accepted"`` (a good frame of a consumed message: ``values`` holds its
    decoded signals), ``"not_for_me"`` (someone else's frame, or outside the contract:
    ``reason`` says which: ``unknown_id``, ``extended``, ``error``, ``remote``, ``other``,
    ``own_echo``, ``own_foreign``) or ``"rejected"`` (a frame of a consumed message that
    failed a check: ``reason`` is the check, as counted in ``ReceiveStats.rejected``).
    """

    outcome: str
    message: str | None = None  # the contract's message name, when the ID is one
    reason: str | None = None
    values: dict[str, float] | None = None

    @property
    def accepted(self) -> bool:
        return self.outcome == ACCEPTED


_new_tuple = tuple.__new__
_UNKNOWN = Received(NOT_FOR_ME, reason="unknown_id")
_EXTENDED = Received(NOT_FOR_ME, reason="extended")
_ERROR = Received(NOT_FOR_ME, reason="error")


@dataclass
class ReceiveStats:
    """What a receiver saw: accepted frames per message and rejections per reason."""

    accepted: dict[str, int] = field(default_factory=dict)
    rejected: dict[str, int] = field(default_factory=dict)
    unknown_id: int = 0
    lost_frames: int = 0  # counter jumps > 1: frames the receiver never saw
    #: Valid frames (right length, right CRC) of messages this node sends itself: another
    #: node with the same role is on the bus (two rigs, or two ECUs, on one channel).
    foreign_own_frames: dict[str, int] = field(default_factory=dict)
    #: The longest run of such frames of one ID whose alive counters follow each other: a
    #: real second sender makes one at once, random frames that pass the CRC (1 in 256) almost
    #: never (each continues a run with probability 1/16).
    foreign_sequence: int = 0
    #: The longest run of accepted frames of one consumed message whose counters interleave
    #: two sequences (two senders: two ECUs answering one emulator), and that message.
    interleaved_sequence: int = 0
    interleaved_message: str = ""

    def reject(self, reason: str) -> None:
        self.rejected[reason] = self.rejected.get(reason, 0) + 1

    @property
    def rejected_total(self) -> int:
        return sum(self.rejected.values())

    def as_dict(self) -> dict[str, Any]:
        return {
            "accepted": dict(sorted(self.accepted.items())),
            "rejected": dict(sorted(self.rejected.items())),
            "unknown_id": self.unknown_id,
            "lost_frames": self.lost_frames,
            "foreign_own_frames": dict(sorted(self.foreign_own_frames.items())),
            "foreign_sequence": self.foreign_sequence,
            "interleaved_sequence": self.interleaved_sequence,
        }

    @property
    def second_sender(self) -> bool:
        """A second node in this node's role, or in its peer's, is on the bus (``SECOND_SENDER_RUN`` in sequence)."""
        return self.foreign_sequence >= SECOND_SENDER_RUN or self.interleaved_sequence >= SECOND_SENDER_RUN

    def second_sender_line(self, node: str) -> str:
        if self.foreign_sequence >= SECOND_SENDER_RUN:
            names = sorted(self.foreign_own_frames, key=lambda name: -self.foreign_own_frames[name])
            shown = ", ".join(names[:2]) + (f" and {len(names) - 2} more" if len(names) > 2 else "")
            evidence = (f"another node sends this {node}'s frames on the bus ({sum(self.foreign_own_frames.values())} "
                        f"valid frames it did not send, of {shown}; {self.foreign_sequence + 1} with consecutive "
                        "counters)")  # fmt: skip
        else:
            evidence = (f"two nodes send {self.interleaved_message} on the bus ({self.interleaved_sequence + 2} "
                        "frames whose alive counters interleave two sequences)")  # fmt: skip
        # The diagnosis first: a line cut to fit (a parent's error line quoting this one) keeps it.
        return f"two rigs on one channel? {evidence}; give each its own channel"


class SecondSenderWatch:
    """The alive-counter runs that tell a second sender, into ``stats`` (any receiver, any counter width).

    ``foreign``: valid frames of an ID this node sends itself that are not its echo; a run of
    them whose counters follow each other is a second node in this node's role. ``consumed``:
    two senders of one consumed message interleave, A, B, A, B: each frame continues the one
    *before* the last, and not the last (one sender that loses frames does that only when two
    gaps in a row add up to a whole counter cycle), so a run of those is a second sender.
    """

    def __init__(self, stats: ReceiveStats) -> None:
        self.stats = stats
        self._foreign_counter: dict[Hashable, int] = {}
        self._foreign_run: dict[Hashable, int] = {}
        self._before_last: dict[Hashable, int] = {}
        self._interleave_run: dict[Hashable, int] = {}

    def foreign(self, key: Hashable, counter: int, modulo: int) -> None:
        last = self._foreign_counter.get(key)
        follows = last is not None and (counter - last) % modulo == 1
        run = self._foreign_run.get(key, 0) + 1 if follows else 0
        self._foreign_counter[key], self._foreign_run[key] = counter, run
        self.stats.foreign_sequence = max(self.stats.foreign_sequence, run)

    def in_step(self, key: Hashable, last: int) -> None:
        """:meth:`consumed` of a frame that continues the last (``delta`` 1): it ends any interleaved run."""
        self._before_last[key] = last
        if self._interleave_run.get(key):
            self._interleave_run[key] = 0

    def consumed(self, key: Hashable, name: str, counter: int, last: int, delta: int, modulo: int) -> None:
        if delta == 1:
            self.in_step(key, last)
            return
        before_last = self._before_last.get(key)
        interleaved = before_last is not None and (counter - before_last) % modulo == 1
        run = self._interleave_run.get(key, 0) + 1 if interleaved else 0
        self._interleave_run[key] = run
        self._before_last[key] = last
        if run > self.stats.interleaved_sequence:
            self.stats.interleaved_sequence = run
            self.stats.interleaved_message = name


class FrameReceiver:
    """Checks incoming frames (length, CRC, counter, ranges) and decodes the good ones.

    ``accept`` names the messages this node consumes; other known frames are ignored
    silently (they are someone else's), frames with IDs outside the contract are counted
    as ``unknown_id``. A rejected frame never reaches the node's logic. ``own`` names the
    messages this node sends: a valid frame of those (right length and CRC) that is not the
    echo of one this node sent (:meth:`note_sent`; ``udp_multicast`` loops a node's frames
    back to it) comes from a second node in the same role, and is counted in
    ``foreign_own_frames``.
    """

    def __init__(
        self,
        contract: Contract,
        accept: Iterable[str],
        own: Iterable[str] = (),
        codec: Callable[[Message], MessageCodec] = message_codec,
    ) -> None:
        self._by_id: dict[int, MessageCodec] = {m.frame_id: codec(m) for m in map(contract.message, accept)}
        self._names = {m.frame_id: m.name for m in contract.database.messages}
        self._own = {m.frame_id: codec(m) for m in map(contract.message, own)}
        # The last frames sent per own ID (counter and CRC make each payload distinct for 16 frames).
        self._sent: dict[int, deque[bytes]] = {frame_id: deque(maxlen=_ECHO_WINDOW) for frame_id in self._own}
        self._last_counter: dict[int, int] = {}
        self.stats = ReceiveStats()
        self._watch = SecondSenderWatch(self.stats)

    def can_filters(self) -> list[CanFilter]:
        """python-can acceptance filters for the frames this receiver looks at (consumed and own IDs).

        On SocketCAN the kernel applies them, as an ECU's CAN controller applies its
        hardware acceptance filters: a flood of other IDs never reaches the node, so it
        keeps its period (measured in the VM: a ``cangen -g 0`` flood of extended frames
        otherwise kept the real-time loop draining its socket for whole periods).
        """
        ids = sorted({*self._by_id, *self._own})
        return [CanFilter(can_id=frame_id, can_mask=0x7FF, extended=False) for frame_id in ids]

    def _note_foreign(self, message: MessageCodec, payload: bytes) -> None:
        try:
            counter = int(message.decode_raw(payload)[COUNTER_SIGNAL])
        except Exception:  # cantools raises several types on malformed payloads
            return
        self._watch.foreign(message.frame_id, counter, COUNTER_MODULO)

    def note_sent(self, msg: can.Message) -> None:
        """Remember a frame this node sent, so its echo is not taken for a second sender's."""
        sent = self._sent.get(msg.arbitration_id)
        if sent is not None:
            sent.append(bytes(msg.data))

    def receive_all(self, msg: can.Message) -> list[Received]:
        """:meth:`receive` as a list, the interface of a mapped layout's receiver (:mod:`dbc.layout`)."""
        return [self.receive(msg)]

    def receive(self, msg: can.Message) -> Received:
        """Check one frame: accepted (with its decoded signals), not for this node, or rejected (and why)."""
        if msg.is_error_frame:
            if msg.is_extended_id or msg.arbitration_id not in self._names:
                self.stats.unknown_id += 1
            return _ERROR
        if msg.is_extended_id:
            self.stats.unknown_id += 1
            return _EXTENDED
        message = self._by_id.get(msg.arbitration_id)
        if message is None:
            return self._not_mine(msg)
        name = message.name
        if msg.is_remote_frame:
            # A remote frame where this node expects data: counted, like any other bad frame of its messages.
            return self._reject(name, "remote")
        data = msg.data
        if len(data) != message.length or msg.is_fd:
            return self._reject(name, "length")
        values = message.check(data)  # CRC, decode, then the ranges narrower than the bits
        if isinstance(values, str):
            return self._reject(name, values)
        frame_id = msg.arbitration_id
        counter = int(values[COUNTER_SIGNAL])
        last = self._last_counter.get(frame_id)
        if last is not None:
            delta = (counter - last) % COUNTER_MODULO
            if delta == 0:
                return self._reject(name, "stale_counter")
            if delta == 1:  # in step (nearly every frame): consumed() would call in_step() for it
                self._watch.in_step(frame_id, last)
            else:
                self.stats.lost_frames += delta - 1
                self._watch.consumed(frame_id, name, counter, last, delta, COUNTER_MODULO)
        self._last_counter[frame_id] = counter
        accepted = self.stats.accepted
        accepted[name] = accepted.get(name, 0) + 1
        return _new_tuple(Received, (ACCEPTED, name, None, values))  # Received(...) without its Python __new__

    def _reject(self, name: str, reason: str) -> Received:
        self.stats.reject(f"{name}:{reason}")
        return Received(REJECTED, name, reason)

    def _not_mine(self, msg: can.Message) -> Received:
        """A standard frame of an ID this node does not consume."""
        known = self._names.get(msg.arbitration_id)
        if known is None:
            self.stats.unknown_id += 1
            return _UNKNOWN
        mine = self._own.get(msg.arbitration_id)
        if mine is None or msg.is_remote_frame or not _intact(msg, mine.length):
            return Received(NOT_FOR_ME, known, "remote" if msg.is_remote_frame else "other")
        sent = self._sent[msg.arbitration_id]
        payload = bytes(msg.data)
        if payload in sent:
            sent.remove(payload)  # our own frame, looped back by the bus
            return Received(NOT_FOR_ME, known, "own_echo")
        self.stats.foreign_own_frames[known] = self.stats.foreign_own_frames.get(known, 0) + 1
        self._note_foreign(mine, payload)
        return Received(NOT_FOR_ME, known, "own_foreign")


def _intact(msg: can.Message, length: int) -> bool:
    """Right length and CRC: a frame of a message of ``length`` bytes that some node really sent."""
    data = msg.data
    return len(data) == length and not msg.is_fd and data[0] == frame_crc(msg.arbitration_id, data)


class Contract:
    """The loaded DBC, with every message and signal the code uses checked to exist.

    ``codec`` builds each message's codec once, when an encoder or receiver first needs it:
    the generated one, or :func:`dbc.codec.reference_codec` (cantools) to compare against.
    """

    def __init__(self, database: Database, codec: Callable[[Message], MessageCodec] = message_codec) -> None:
        self.database = database
        self._build_codec = codec
        self._codecs: dict[str, MessageCodec] = {}
        problems = []
        for name, signals in SIGNALS.items():
            try:
                message = database.get_message_by_name(name)
            except KeyError:
                problems.append(f"message {name} is missing")
                continue
            have = {s.name for s in message.signals}
            problems += [f"{name}.{s} is missing" for s in (*signals, CRC_SIGNAL, COUNTER_SIGNAL) if s not in have]
            if CRC_SIGNAL in have:
                crc = message.get_signal_by_name(CRC_SIGNAL)
                if (crc.start, crc.length, crc.byte_order) != (0, 8, "little_endian"):
                    problems.append(f"{name}.{CRC_SIGNAL} must be byte 0 (0|8@1+)")
            if message.is_extended_frame or message.length > 8:
                problems.append(f"{name} must be a classical frame with an 11-bit identifier")
        if problems:
            raise ContractError("the DBC does not fit the code: " + "; ".join(problems))

    def message(self, name: str) -> Message:
        return self.database.get_message_by_name(name)

    def codec(self, message: Message) -> MessageCodec:
        codec = self._codecs.get(message.name)
        if codec is None:
            codec = self._codecs[message.name] = self._build_codec(message)
        return codec

    def encoder(self, name: str) -> FrameEncoder:
        return FrameEncoder(self.message(name), self.codec)

    def receiver(self, accept: Iterable[str], own: Iterable[str] = ()) -> FrameReceiver:
        return FrameReceiver(self, accept, own, self.codec)

    def cycle_time_s(self, name: str) -> float:
        cycle = self.message(name).cycle_time
        return (cycle or 0) / 1000.0


def load_contract(
    path: str | Path | None = None, *, codec: Callable[[Message], MessageCodec] = message_codec
) -> Contract:
    """The contract from ``path``, or the packaged ``etcs.dbc`` (``codec``: see :class:`Contract`)."""
    return Contract(_load_database(str(path if path is not None else dbc_path())), codec)
