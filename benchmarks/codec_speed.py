"""Timing benchmark: the codec generated from the DBC against the cantools path, in one run.

A script, not a test: the machines are shared and noisy, so figures are compared within one
run (best of ``--repeat`` rounds of ``--frames`` frames each). Prints one JSON object per line:

  {"name": "encode_status", "cantools_us": ..., "generated_us": ..., "ratio": ...}
  {"name": "receive_status", ...same keys...}   FrameReceiver.receive: length, CRC, decode, range, counter
  {"name": "check_status", ...same keys...}     the codec's part of it: CRC + decode + range checks
  {"name": "decode_status", ...same keys...}    payload → values alone
  {"name": "encode_command", ...} and the others for ETC_Command

``encode`` is ``FrameEncoder.encode`` (clip, encode, counter, CRC, the ``can.Message``);
``receive`` is ``FrameReceiver.receive`` on accepted frames. Both sides are the same classes,
built with ``codec=reference_codec`` (cantools) or the default generated codec.

    python benchmarks/codec_speed.py
"""

from __future__ import annotations

import argparse
import sys
import timeit
from collections.abc import Callable, Mapping
from functools import partial
from pathlib import Path

from results import Results, add_results_argument, options_of

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from cantools.database.can import Message  # noqa: E402

from dbc.codec import MessageCodec, message_codec, reference_codec  # noqa: E402
from dbc.contract import COMMAND, STATUS, FrameEncoder, FrameReceiver, load_contract  # noqa: E402
from dbc.messages import Status, command_signals, status_signals  # noqa: E402

STATUS_VALUES = status_signals(
    Status(angle_rad=0.4321, rate_rad_s=-12.5, applied_voltage_v=7.25, command_timeout=False,
           supply_saturated=True, end_stop_contact=False, command_rejected=False)
)  # fmt: skip
COMMAND_VALUES = command_signals(enable=True, voltage_v=3.3)


def best_us(run: Callable[[], object], frames: int, repeat: int) -> float:
    return min(timeit.repeat(run, number=frames, repeat=repeat)) / frames * 1e6


def line(name: str, cantools_us: float, generated_us: float) -> dict[str, object]:
    return {
        "name": name,
        "cantools_us": round(cantools_us, 2),
        "generated_us": round(generated_us, 2),
        "ratio": round(cantools_us / generated_us, 2),
    }


def measure(message_name: str, values: Mapping[str, float], frames: int, repeat: int) -> list[dict[str, object]]:
    contract = load_contract()
    message = contract.message(message_name)
    label = message_name.removeprefix("ETC_").lower()
    encoders = {
        kind: FrameEncoder(message, codec) for kind, codec in (("ref", reference_codec), ("gen", message_codec))
    }
    encode = {kind: best_us(partial(e.encode, values), frames, repeat) for kind, e in encoders.items()}
    # Consecutive counters, so every frame is accepted and the whole check runs.
    stream = [encoders["gen"].encode(values) for _ in range(frames)]

    def receive_us(codec: Callable[[Message], MessageCodec]) -> float:
        rounds = []
        for _ in range(repeat):
            receive = FrameReceiver(contract, [message_name], codec=codec).receive
            frame = iter(stream).__next__
            rounds.append(timeit.timeit(lambda: receive(frame()), number=frames))  # noqa: B023 (called in this round)
        return min(rounds) / frames * 1e6

    receive = {"ref": receive_us(reference_codec), "gen": receive_us(message_codec)}
    payload = bytes(stream[0].data)
    codecs = {"ref": reference_codec(message), "gen": message_codec(message)}
    decode = {kind: best_us(partial(c.decode, payload), frames, repeat) for kind, c in codecs.items()}
    check = {kind: best_us(partial(c.check, payload), frames, repeat) for kind, c in codecs.items()}
    return [
        line(f"encode_{label}", encode["ref"], encode["gen"]),
        line(f"receive_{label}", receive["ref"], receive["gen"]),
        line(f"check_{label}", check["ref"], check["gen"]),
        line(f"decode_{label}", decode["ref"], decode["gen"]),
    ]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--frames", type=int, default=20000, help="frames per round (default 20000)")
    parser.add_argument("--repeat", type=int, default=5, help="rounds; the best counts (default 5)")
    add_results_argument(parser, "codec_speed")
    args = parser.parse_args()
    results = Results("codec_speed", args.results, options_of(args))
    for name, values in ((STATUS, STATUS_VALUES), (COMMAND, COMMAND_VALUES)):
        for result in measure(name, values, args.frames, args.repeat):
            results.emit(result)
    results.write()


if __name__ == "__main__":
    main()
