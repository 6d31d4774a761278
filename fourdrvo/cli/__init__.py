"""The ``fourdrvo`` command line: one module of this package per subcommand, loaded only when used.

Each entry of ``SUBCOMMANDS`` names a module that defines ``add_arguments(parser)`` and
``run(args) -> int``; importing lazily keeps ``fourdrvo --help`` fast. The subcommands raise on
bad input; :func:`main` is the one place that turns those errors into one line naming the
problem and exit status 2 (:data:`USER_ERRORS`: OSErrors with their file, DataLoader worker
errors unwrapped to the worker's line), any other exception into one line and exit status 1;
``FOURDRVO_DEBUG=1`` shows the traceback.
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

# Bad input (a missing or unreadable file, a wrong field, an unknown clip, a full or read-only
# disk) is reported as one line naming the file or argument, exit status 2.
USER_ERRORS = (OSError, ValueError, KeyError, IndexError)


def _unwrap_worker_error(text: str) -> str:
    """A DataLoader worker re-raises its error as ``Caught X in DataLoader worker process N.`` +
    the worker's traceback; the original one line is the traceback's last line, after ``X: ``."""
    if not (text.startswith("Caught ") and "Original Traceback" in text):
        return text
    last = [line for line in text.strip().splitlines() if line.strip()][-1].strip()
    name, sep, msg = last.partition(": ")
    return msg if sep and name.replace(".", "").replace("_", "").isalnum() else last


def error_message(exc: BaseException) -> str:
    """The one line shown for a bad-input error: a KeyError's message without its quotes, an
    OSError as ``<file>: <reason>``, a DataLoader worker's error as the worker's own line."""
    if isinstance(exc, OSError) and exc.filename is not None and exc.strerror:
        text = f"{exc.filename}: {exc.strerror}"
    elif isinstance(exc, KeyError) and exc.args:
        text = str(exc.args[0])
    else:
        text = str(exc)
    text = _unwrap_worker_error(text)
    return " ".join(text.split()) if "\n" in text else text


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
    except Exception as e:  # noqa: BLE001 - anything else: still one line, the traceback on request
        if os.environ.get("FOURDRVO_DEBUG"):
            raise
        print(f"fourdrvo {args.command}: error: {type(e).__name__}: {error_message(e)} "
              "(FOURDRVO_DEBUG=1 shows the traceback)", file=sys.stderr)
        return 1


if __name__ == "__main__":
    sys.exit(main())
