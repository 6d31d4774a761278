"""``call(op, *args)``: run a compiled op, re-raising its type errors as ``TypeError``.

The op library is built on the LibTorch stable ABI, which has no typed torch errors: its argument
checks throw standard C++ exceptions, which reach Python as ``ValueError`` (std::invalid_argument)
and ``IndexError`` (std::out_of_range) directly. No standard exception becomes ``TypeError``, so a
dtype check throws a RuntimeError whose message starts with ``TYPE_ERROR_TAG`` (FDR_TYPE_ERROR_TAG in
csrc/common/stable.h), and this turns it back into the ``TypeError`` the fake kernels and the
reference raise for the same input.
"""
from __future__ import annotations

TYPE_ERROR_TAG = "TypeError: "


def call(op, *args):
    """``op(*args)``; a RuntimeError tagged as a type error is raised as ``TypeError`` (tag removed)."""
    try:
        return op(*args)
    except RuntimeError as exc:
        msg = str(exc)
        if msg.startswith(TYPE_ERROR_TAG):
            raise TypeError(msg[len(TYPE_ERROR_TAG):]) from None
        raise
