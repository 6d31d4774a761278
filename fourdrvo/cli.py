"""The ``fourdrvo`` command line: one subcommand per module, loaded only when used.

Each entry of ``SUBCOMMANDS`` names a module that defines ``add_arguments(parser)`` and
``run(args) -> int``; importing lazily keeps ``fourdrvo --help`` fast and lets each part of the
package own its own command.
"""
from __future__ import annotations

import argparse
import importlib
import os
import sys
from typing import List, Optional

# name -> (module, one-line help)
SUBCOMMANDS = {
    "demo": ("fourdrvo.demo", "the bundled 4DRVO-Net and GICP / KISS-ICP on a generated clip: table, plots, trajectories"),
    "doctor": ("fourdrvo.doctor", "report the torch/CUDA build and whether the compiled ops load"),
    "eval": ("fourdrvo.evaluate_cli", "evaluate trajectories or a checkpoint: tables and plots"),
    "baselines": ("fourdrvo.baselines_cli", "run the classical baselines (ICP, GICP, KISS-ICP, Doppler)"),
    "train": ("fourdrvo.train", "train 4DRVO-Net (config file + overrides, resume, DDP via torchrun)"),
    "synth": ("fourdrvo.data.synthetic.cli", "generate a synthetic View-of-Delft-format dataset"),
}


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
    except (FileNotFoundError, NotADirectoryError, ValueError, KeyError, IndexError) as e:
        # Bad input (a missing file, a wrong field, an unknown clip): one line naming the problem,
        # not a traceback. FOURDRVO_DEBUG=1 shows the traceback.
        if os.environ.get("FOURDRVO_DEBUG"):
            raise
        msg = e.args[0] if isinstance(e, KeyError) and e.args else e
        print(f"fourdrvo {args.command}: error: {msg}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
