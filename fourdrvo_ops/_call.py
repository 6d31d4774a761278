"""``call(op, *args)``: how every public wrapper runs its compiled op.

Two things the op alone does not do:

* **No autograd kernel when no gradient can flow.** The ops' autograd is registered in Python
  (``torch.library.register_autograd``), and the dispatcher enters that Python kernel on every call,
  also under ``torch.no_grad()`` or with inputs that do not require grad, only for it to redispatch
  below autograd. At radar sizes that Python round trip is a large part of a call's host time. So
  when grad mode is off or no argument requires grad, ``call`` runs the op below autograd itself,
  which is exactly what the autograd kernel would do then (its ``forward_no_grad``). Under
  ``torch.compile`` tracing the op is called as it is: dynamo records the op, not this shortcut.
  The backward formulas call their backward ops through ``call`` too: a plain backward runs with
  grad mode off, so the backward op runs below autograd, without the round trip through its own
  Python autograd kernel (registered only to raise on double backward; under ``create_graph`` the
  op goes through it, which records the node that raises).
* **Type errors as ``TypeError``.** The op library is built on the LibTorch stable ABI, which has no
  typed torch errors: its argument checks throw standard C++ exceptions, which reach Python as
  ``ValueError`` (std::invalid_argument) and ``IndexError`` (std::out_of_range) directly. No standard
  exception becomes ``TypeError``, so a dtype check throws a RuntimeError whose message starts with
  ``TYPE_ERROR_TAG`` (FDR_TYPE_ERROR_TAG in csrc/common/stable.h), and ``call`` turns it back into the
  ``TypeError`` the fake kernels and the reference raise for the same input.
"""
from __future__ import annotations

import torch

TYPE_ERROR_TAG = "TypeError: "

_below_autograd = torch._C._AutoDispatchBelowAutograd
_any_requires_grad = torch._C._any_requires_grad


def call(op, *args):
    """``op(*args)``, below autograd when no gradient can flow; a RuntimeError tagged as a type
    error is raised as ``TypeError`` (tag removed)."""
    try:
        if torch.compiler.is_compiling() or (torch.is_grad_enabled() and _any_requires_grad(*args)):
            return op(*args)
        with _below_autograd():
            return op(*args)
    except RuntimeError as exc:
        msg = str(exc)
        if msg.startswith(TYPE_ERROR_TAG):
            raise TypeError(msg[len(TYPE_ERROR_TAG):]) from None
        raise
