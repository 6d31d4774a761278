"""``call(op, *args)``: how every public wrapper runs its compiled op.

Three things the op alone does not do:

* **No autograd kernel when no gradient can flow.** The ops' autograd is registered in Python
  (``torch.library.register_autograd``), and the dispatcher enters that Python kernel on every call,
  also under ``torch.no_grad()`` or with inputs that do not require grad, only for it to redispatch
  below autograd. At radar sizes that Python round trip is a large part of a call's host time. So
  when grad mode is off or no argument requires grad, ``call`` runs the op below autograd itself,
  which is exactly what the autograd kernel would do then (its ``forward_no_grad``). Under
  ``torch.compile`` tracing the op is called as it is: dynamo records the op, not this shortcut.
  The backward formulas call their backward ops through ``call`` too: a plain backward runs with
  grad mode off, so the backward op runs below autograd, without the round trip through its own
  autograd (registered only to raise on double backward; under ``create_graph`` the op records
  its node, whose backward raises).
* **No Python autograd kernel when a gradient flows.** Where the op's autograd kernel would run,
  torch's generated kernel re-enters Python from the dispatcher, fills the schema's defaults back in
  (``fill_defaults``, quadratic in the argument count) and redispatches, which made a forward with
  gradients several times slower than the C++ autograd node it replaced. ``register_autograd``
  below registers the op's formula with ``torch.library.register_autograd`` (what torch.compile,
  export and opcheck use) AND builds, from the same ``setup_context`` and ``backward``, a plain
  ``torch.autograd.Function`` whose forward runs the op below autograd; in eager mode ``call``
  applies that one. Same formula, same saved tensors, one node either way. It is not used under
  torch.compile tracing, functorch transforms (``torch.func``: they need the generated path) or an
  active torch-function or dispatch mode (the op then goes through the dispatcher as it is).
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
_functorch_active = torch._C._are_functorch_transforms_active
_function_modes = torch._C._len_torch_function_stack
_dispatch_modes = torch._C._len_torch_dispatch_stack
# autograd.Function.apply less its two steps that matter only under functorch transforms (which
# ``call`` leaves to the dispatcher): binding default arguments for setup_context-style Functions
# (an inspect.signature per call) and unwrapping dead functorch wrappers.
_apply = torch._C._FunctionBase.__dict__["apply"]

# OpOverload -> the bound ``apply`` of its eager autograd.Function (``register_autograd``).
_EAGER_AUTOGRAD: dict = {}


def register_autograd(qualname: str, backward, setup_context) -> None:
    """``torch.library.register_autograd(qualname, backward, setup_context=...)``, plus the eager
    ``autograd.Function`` built from the same two functions that ``call`` applies (module docstring)."""
    torch.library.register_autograd(qualname, backward, setup_context=setup_context)
    namespace, name = qualname.split("::")
    op = getattr(getattr(torch.ops, namespace), name).default

    def forward(ctx, *args):
        with _below_autograd():
            out = op(*args)
        setup_context(ctx, args, out)
        return out

    function = type(f"{namespace}_{name}", (torch.autograd.Function,),
                    {"forward": staticmethod(forward), "backward": staticmethod(backward)})
    _EAGER_AUTOGRAD[op] = _apply.__get__(None, function)


def call(op, *args):
    """``op(*args)``: below autograd when no gradient can flow, through the op's eager
    autograd.Function when one does (module docstring); a RuntimeError tagged as a type error is
    raised as ``TypeError`` (tag removed)."""
    try:
        if torch.compiler.is_compiling():
            return op(*args)
        if torch.is_grad_enabled() and _any_requires_grad(*args):
            apply = _EAGER_AUTOGRAD.get(op)
            if apply is None or _functorch_active() or _function_modes() or _dispatch_modes():
                return op(*args)
            return apply(*args)
        with _below_autograd():
            return op(*args)
    except RuntimeError as exc:
        msg = str(exc)
        if msg.startswith(TYPE_ERROR_TAG):
            raise TypeError(msg[len(TYPE_ERROR_TAG):]) from None
        raise
