"""What checking a message costs on top of MessagePack: `swarm.codec` against msgpack alone.

For each hot message (one a robot, the world or the Q service handles every tick), times
`decode` (unpack, then check every field and build the message) against msgpack's bare
`unpackb` of the same bytes, and `encode` against a bare `packb` of the same array, in the same
run: the bare calls are the ceiling, and `decode_to_unpack` and `encode_to_pack` are the ratios
that stay comparable across runs of a machine whose speed drifts. Best of `--repeat` rounds of
`--calls` calls each. Prints JSON:

    python benchmarks/codec.py
"""

from __future__ import annotations

import argparse
import sys
import timeit
from collections.abc import Callable
from pathlib import Path

import msgpack
from common import emit, machine

from swarm.codec import decode, encode
from swarm.protocol import Cmd, Delta, Motion, Obs, Update

MESSAGES = {
    "obs": Obs(
        3, 1, 0, 1.0, 2.0, 0.5, 0.25, 3.0, 3.5, (0, 1, 2, 0, 0), (0.5, 0.1, 0.2, 0.5, 0.5), ()
    ),
    "cmd": Cmd(2, 3, 1, 0.25, -1.5),
    "motion": Motion(2, 3, 1.0, 2.0, 0.5, 0.25),
    "update": Update.of(2, 7, 3, 11, ((1, 2, -0.1, 3, False),)),
    "delta": Delta.of(-1, 10, 12, 3, ((1, 2, -0.04),), ((2, 7),)),
}
"""One of each hot message, at its smallest: one transition a batch, one changed entry and one
acknowledgement a delta (a lockstep tick of 16 robots changes a few entries)."""


def best_us(fn: Callable[[], object], calls: int, repeat: int) -> float:
    return round(min(timeit.repeat(fn, number=calls, repeat=repeat)) / calls * 1e6, 3)


def costs(msg: object, calls: int, repeat: int) -> dict[str, float]:
    """One message's codec costs and their bare msgpack ceilings."""
    payload, cls = encode(msg), type(msg)
    raw = msgpack.unpackb(payload)
    out = {
        "bytes": len(payload),
        "decode_us": best_us(lambda: decode(payload, cls), calls, repeat),
        "unpack_us": best_us(lambda: msgpack.unpackb(payload), calls, repeat),
        "encode_us": best_us(lambda: encode(msg), calls, repeat),
        "pack_us": best_us(lambda: msgpack.packb(raw), calls, repeat),
    }
    out["decode_to_unpack"] = round(out["decode_us"] / out["unpack_us"], 1)
    out["encode_to_pack"] = round(out["encode_us"] / out["pack_us"], 1)
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--calls", type=int, default=20000, help="calls per round (default: 20000)")
    ap.add_argument("--repeat", type=int, default=5, help="rounds, best kept (default: 5)")
    ap.add_argument("--output", type=Path, help="also write the JSON document here")
    ns = ap.parse_args(argv)
    if ns.calls < 1 or ns.repeat < 1:
        print("error: --calls and --repeat must be at least 1", file=sys.stderr)
        return 2
    measured = {name: costs(msg, ns.calls, ns.repeat) for name, msg in MESSAGES.items()}
    emit({"machine": machine(), "calls": ns.calls, "messages": measured}, ns.output)
    return 0


if __name__ == "__main__":
    sys.exit(main())
