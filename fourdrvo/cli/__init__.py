"""The ``fourdrvo`` command line: one module of this package per subcommand, loaded only when used.

Each entry of ``SUBCOMMANDS`` names a module that defines ``add_arguments(parser)`` and
``run(args) -> int``; importing lazily keeps ``fourdrvo --help`` fast. The subcommands raise on
bad input; :func:`main` is the one place that turns those errors into one line naming the
problem and exit status 2 (:data:`USER_ERRORS`; ``FOURDRVO_DEBUG=1`` shows the traceback).
"""
from __future__ import annotations

import argparse
import importlib
import os
import sys
from typing import List, Optional

# name -> (module, one-line help)
SUBCOMMANDS = {
    "demo": ("fourdrvo.cli.demo", "the bundled 4DRVO-Net and GICP / KISS-ICP on a generated clip: table, plots, trajectories"),
    "doctor": ("fourdrvo.cli.doctor", "report the torch/CUDA build and whether the compiled ops load"),
    "eval": ("fourdrvo.cli.eval", "evaluate trajectories or a checkpoint: tables and plots"),
    "baselines": ("fourdrvo.cli.baselines", "run the classical baselines (ICP, GICP, KISS-ICP, Doppler)"),
    "train": ("fourdrvo.cli.train", "train 4DRVO-Net (config file + overrides, resume, DDP via torchrun)"),
    "synth": ("fourdrvo.cli.synth", "generate a synthetic View-of-Delft-format dataset"),
}

# Bad input (a missing or unreadable file, a wrong field, an unknown clip) is reported as one line.
USER_ERRORS = (OSError, ValueError, KeyError, IndexError)


def error_message(exc: BaseException) -> str:
    """The one line shown for a bad-input error (a KeyError's message without its quotes)."""
    return str(exc.args[0]) if isinstance(exc, KeyError) and exc.args else str(exc)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="fourdrvo", description="4DRVO-Net: 4D radar + camera odometry")
    from fourdrvo import __version__
    parser.add_argument("--version", action="version", version=f"fourdrvo {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name, (module, help_) in SUBCOMMANDS.items():
        p = sub.add_parser(name, help=help_, description=help_)
        p.set_defaults(_module=module)
        importlib.import_module(module).add_arguments(p)
    return parser


def main(argv: Optional[List[str]] = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if not getattr(args, "command", None):
        parser.print_help()
        return 2
    try:
        return int(importlib.import_module(args._module).run(args) or 0)
    except USER_ERRORS as e:
        if os.environ.get("FOURDRVO_DEBUG"):
            raise
        print(f"fourdrvo {args.command}: error: {error_message(e)}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
