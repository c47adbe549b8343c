"""`s2m`: the runtime's command line.

Each subcommand lives in its own module, which provides `add_arguments(parser)` and
`run(args) -> int`; this file only routes. Errors a user can fix (our packages' error types,
bad files) print one line and exit 2; `--debug` shows the traceback.
"""
from __future__ import annotations

import argparse
import importlib
import sys
import warnings
from typing import Optional, Sequence

# subcommand -> (module, one-line help). Modules are imported only when their command runs,
# so `s2m tail` on a board does not pay for the model code.
COMMANDS = {
    "info": ("s2m_embedded.cmd_info", "describe a converted model bundle"),
    "bench": ("s2m_embedded.cmd_bench", "measure sampler speed at the authors' config"),
    "replay": ("s2m_embedded.cmd_replay", "reconstruct a recorded session into BVH/NPZ/JSONL"),
    "batch": ("s2m_embedded.cmd_batch", "replay a whole corpus, locally or on a Dask cluster, with a summary"),
    "run": ("s2m_embedded.cmd_run", "live reconstruction from serial insoles"),
    "tail": ("s2m_embedded.cmd_tail", "print poses from a shared-memory ring as JSON lines"),
    "view": ("s2m_embedded.cmd_view", "play a pose file (.npz, .jsonl) in a web browser"),
    "gait": ("s2m_embedded.cmd_gait", "gait report from the insoles: events, strides, speed, distance"),
    "demo": ("s2m_embedded.cmd_demo", "reconstruct a synthetic walk with the bundled demo model"),
    "verify": ("weights_tools.verify", "compare a bundle against its PyTorch checkpoints"),
    "simulate": ("firmware_bridge.simulator", "replay a recording as a serial insole device on a pty"),
}


def _user_errors() -> tuple:
    from firmware_bridge.errors import BridgeError
    from weights_tools.errors import WeightsError

    from .errors import S2MError

    return (S2MError, WeightsError, BridgeError, OSError, ValueError)


def main(argv: Optional[Sequence[str]] = None) -> int:
    parser = argparse.ArgumentParser(prog="s2m", description=__doc__.splitlines()[0])
    parser.add_argument("--debug", action="store_true", help="show tracebacks")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    argv = list(sys.argv[1:] if argv is None else argv)
    debug = "--debug" in argv
    # Only the chosen subcommand's module is imported (others may need optional parts).
    chosen = next((a for a in argv if a in COMMANDS), None)
    for name, (module, help_) in COMMANDS.items():
        p = sub.add_parser(name, help=help_)
        p.add_argument("--debug", action="store_true", help="show tracebacks")
        if name == chosen:
            try:
                importlib.import_module(module).add_arguments(p)
            except ImportError as e:
                print(f"s2m {name}: not available in this install ({e})", file=sys.stderr)
                return 2
    args = parser.parse_args(argv)
    if not debug:
        # Outputs are checked for finiteness where they are made (a non-finite window stops the
        # session with one line), so numpy's overflow warnings on the way would only be noise.
        warnings.filterwarnings("ignore", r"(overflow|invalid value|divide by zero|underflow) encountered",
                                RuntimeWarning)
    if args.command is None:
        parser.print_help()
        return 2
    try:
        return int(importlib.import_module(COMMANDS[args.command][0]).run(args) or 0)
    except KeyboardInterrupt:
        return 130
    except _user_errors() as e:
        if debug:
            raise
        print(f"s2m {args.command}: error: {e}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
