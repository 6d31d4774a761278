"""Print constants of setup.py (the one place they are defined) for the shell tools, one per line:
a tuple as its dotted form ((2, 11) -> 2.11), anything else as str().

    python tools/setup_constants.py STABLE_ABI_TARGET PY_LIMITED_API
"""
import importlib.util
import os
import sys

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def main(names):
    if not names:
        sys.exit("usage: python tools/setup_constants.py NAME [NAME...]")
    spec = importlib.util.spec_from_file_location("fourdrvo_setup", os.path.join(ROOT, "setup.py"))
    setup = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(setup)
    for name in names:
        if not hasattr(setup, name):
            sys.exit(f"setup.py defines no {name}")
        value = getattr(setup, name)
        print(".".join(map(str, value)) if isinstance(value, tuple) else value)


if __name__ == "__main__":
    main(sys.argv[1:])
