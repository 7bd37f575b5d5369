"""``swarm-bench``: the product's benchmarks, one subcommand each.

``swarm-bench planner [--json FILE]`` times the planner core (onboard.planner.bench).
Further subcommands (e.g. ``tables``) register in ``_SUBCOMMANDS`` below.
"""

from __future__ import annotations

import sys
from collections.abc import Callable, Sequence

from onboard.planner import bench as planner_bench
from onboard.transport import receive_bench
from sim_bridge import faults, hostile, scale, tables


def _planner(argv: Sequence[str]) -> int:
    return planner_bench.main(list(argv))


def _tables(argv: Sequence[str]) -> int:
    return tables.main(list(argv))


def _faults(argv: Sequence[str]) -> int:
    return faults.main(list(argv))


def _hostile(argv: Sequence[str]) -> int:
    return hostile.main(list(argv))


def _scale(argv: Sequence[str]) -> int:
    return scale.main(list(argv))


def _receive(argv: Sequence[str]) -> int:
    return receive_bench.main(list(argv))


# subcommand -> (one-line help, entry taking the remaining arguments and returning an exit code)
_SUBCOMMANDS: dict[str, tuple[str, Callable[[Sequence[str]], int]]] = {
    "planner": ("time the planner core and its gap to the central optimum", _planner),
    "tables": ("the paper's Tables I and II (missions over m and rho, seeds 0..N-1 a cell)",
               _tables),
    "faults": ("missions under radio loss, latency, kills and a hostile peer", _faults),
    "hostile": ("a hostile peer on a running swarm's mesh (fault injection)", _hostile),
    "scale": ("the swarm mission at growing sizes: CPU, messages, memory per vehicle", _scale),
    "receive": ("one vehicle's receive path on a recorded flight, in process", _receive),
}


def _usage() -> str:
    lines = ["usage: swarm-bench <subcommand> [options]", "", "subcommands:"]
    lines += [f"  {name:10s} {text}" for name, (text, _) in _SUBCOMMANDS.items()]
    return "\n".join(lines) + "\n"


def main(argv: Sequence[str] | None = None) -> int:
    args = list(sys.argv[1:] if argv is None else argv)
    if not args or args[0] in ("-h", "--help"):
        sys.stdout.write(_usage())
        return 0 if args else 2
    name, rest = args[0], args[1:]
    entry = _SUBCOMMANDS.get(name)
    if entry is None:
        sys.stderr.write(f"swarm-bench: unknown subcommand {name!r}: expected one of "
                         f"{sorted(_SUBCOMMANDS)}\n")
        return 2
    return entry[1](rest)


def entry() -> None:
    sys.exit(main())
