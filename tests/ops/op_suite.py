"""The checks every op of the library passes, written once (torchvision's ``RoIOpTester`` pattern).

Each op's test file subclasses ``OpSuite`` (or ``DifferentiableOpSuite`` for ops with a backward)
with the op's inputs; its own edge cases sit beside the subclass. The suite runs, for every op:

* reference parity: the op on every device and dtype against ``fourdrvo_ops.reference`` (CPU);
* ``torch.library.opcheck`` (schema, fake kernel, autograd registration), with and without
  inputs that require grad;
* ``torch.compile(fullgraph=True)`` equals eager (aot_eager on the CPU, inductor on CUDA);
* ``torch.export`` records the op in its graph;
* CPU == CUDA (CUDA-marked, skipped without a GPU);
* bad inputs: each entry of ``BAD_INPUTS`` raises its error naming the argument;

and for differentiable ops also gradients against the reference's autograd, ``gradcheck`` in
float64, double backward refused with an error, and a bitwise reproducible backward under
``torch.use_deterministic_algorithms(True)`` on every device.

A subclass sets ``op`` (the ``torch.ops.fourdrvo`` overload), ``fn`` (the public function, called
with the op's positional arguments), ``ref`` (the reference function) and implements the input hooks
named in each check. ``CASES`` maps a check's name to the case labels it runs (each label a test
id; default one unnamed case), so an op can keep, e.g., scalar and per-channel weights as separate
tests of one check.
"""
from __future__ import annotations

import sys
from typing import Any, Dict, List, Sequence, Tuple

import pytest
import torch

from conftest import CUDA, DEVICES, FLOAT_DTYPES

needs_cuda = pytest.mark.skipif(not CUDA, reason="needs a CUDA device")


def neighbour_inputs(B: int, N: int, M: int, K: int, device, dtype, seed: int, pad: bool,
                     **tensors: Tuple[Tuple[int, ...], float]) -> Dict[str, torch.Tensor]:
    """Inputs of the cost-volume ops: neighbour indices ``idx [B, N, K]`` into ``M`` points (with
    ``pad``: a quarter of them -1, and point 1 of cloud 0 without any neighbour), then one tensor per
    ``name=(shape, scale)`` in keyword order, drawn as float64 normals times ``scale`` and cast to
    ``dtype`` (one generator seeded with ``seed``: the same inputs on every device and dtype)."""
    g = torch.Generator().manual_seed(seed)
    idx = torch.randint(0, M, (B, N, K), generator=g)
    if pad:
        idx[torch.rand(B, N, K, generator=g) < 0.25] = -1
        idx[0, 1] = -1
    out = {name: (torch.randn(*shape, generator=g, dtype=torch.float64) * scale).to(dtype).to(device)
           for name, (shape, scale) in tensors.items()}
    out["idx"] = idx.to(device)
    return out


def python_calls(fn):
    """``fn()`` and the names of the Python functions it called (``sys.setprofile``)."""
    names: List[str] = []

    def profile(frame, event, arg):
        if event == "call":
            names.append(frame.f_code.co_name)

    sys.setprofile(profile)
    try:
        out = fn()
    finally:
        sys.setprofile(None)
    return out, names


# The Python kernel torch.library.register_autograd installs (torch/_library/autograd.py).
AUTOGRAD_KERNEL = "autograd_impl"


class _PassThroughMode(torch.overrides.TorchFunctionMode):
    """A torch-function mode that changes nothing (``fourdrvo_ops._call`` then leaves every op to
    the dispatcher)."""

    def __torch_function__(self, func, types, args=(), kwargs=None):
        return func(*args, **(kwargs or {}))


def grads_wrt(call, inputs: Dict[str, torch.Tensor], keys: Sequence[str], w: torch.Tensor):
    """``call(inputs)`` with the tensors named by ``keys`` as fresh leaves: the output (detached) and
    the gradients of ``sum(out * w)`` with respect to each of them, as a dict."""
    leaves = {k: inputs[k].detach().clone().requires_grad_() for k in keys}
    out = call({**inputs, **leaves})
    gs = torch.autograd.grad((out.float() * w).sum(), [leaves[k] for k in keys])
    return out.detach(), dict(zip(keys, gs))


def to_device(args: Sequence[Any], device) -> Tuple[Any, ...]:
    """``args`` with every tensor moved to ``device`` (others unchanged)."""
    return tuple(a.to(device) if isinstance(a, torch.Tensor) else a for a in args)


def detached(args: Sequence[Any]) -> Tuple[Any, ...]:
    return tuple(a.detach() if isinstance(a, torch.Tensor) else a for a in args)


def as_tuple(out) -> Tuple[Any, ...]:
    return tuple(out) if isinstance(out, (tuple, list)) else (out,)


def assert_same(a, b, tol: Dict[str, float] | None = None, what: str = "output") -> None:
    """Tensors (or tuples of them) agree: bitwise for integer tensors or when ``tol`` is None,
    else within ``tol`` (``torch.testing.assert_close`` keywords); shapes and dtypes always."""
    for k, (x, y) in enumerate(zip(as_tuple(a), as_tuple(b), strict=True)):
        if x is None or y is None:
            assert x is None and y is None, f"{what} {k}: one side is None"
            continue
        assert x.shape == y.shape and x.dtype == y.dtype, f"{what} {k}: {x.shape}/{x.dtype} vs {y.shape}/{y.dtype}"
        x, y = x.detach().cpu(), y.detach().cpu()
        if tol is None or not x.is_floating_point():
            assert torch.equal(x, y), f"{what} {k}: not bitwise equal"
        else:
            torch.testing.assert_close(x, y, **tol, msg=lambda m, k=k: f"{what} {k}: {m}")


def compile_backend(device: str) -> str:
    return "aot_eager" if device == "cpu" else "inductor"


class OpSuite:
    """The checks of every op. Hooks a subclass implements (all build fresh tensors):

    ``reference_inputs(device, dtype, case)`` -> positional args of the op for the parity check;
    ``check_output(out, args, case)`` -> extra assertions on the op's output there (optional);
    ``opcheck_inputs(device, requires_grad, case)`` -> list of arg tuples for ``opcheck``;
    ``compile_case(device, case)`` -> ``(f, args)``: a function calling the op (and maybe more),
        compiled and compared with eager (outputs, and gradients of the inputs that require grad);
    ``export_case()`` -> ``(f, tensors)``: a function of CPU tensors only (other arguments bound)
        that calls the op, for ``torch.export``;
    ``cuda_inputs(dtype, case)`` -> CPU args for CPU == CUDA (every dtype of ``CUDA_DTYPES``);
        ``check_cuda(args, dtype, case)`` -> extra assertions there (optional).

    Tolerances: ``tol(dtype)`` for reference parity (None: bitwise), ``cuda_tol(dtype)`` for CPU ==
    CUDA (None: bitwise), applied by ``assert_matches`` (an op may compare its own way).
    ``BAD_INPUTS``: ``{label: (make_args, error, match)}`` where ``make_args()`` returns CPU args of
    ``fn`` that must raise ``error`` with ``match`` in its message.

    A check that does not apply to an op (opcheck of a Python composite) is switched off by setting
    its name to None in the subclass.
    """

    op: Any = None
    fn: Any = None
    ref: Any = None
    CASES: Dict[str, List[str]] = {}
    GRAD_DTYPES: List[torch.dtype] = FLOAT_DTYPES
    CUDA_DTYPES: List[torch.dtype] = FLOAT_DTYPES
    BAD_INPUTS: Dict[str, Tuple[Any, type, str]] = {}

    # Every check that takes ``case`` runs once per label of CASES[check] ([""] unless given).
    def pytest_generate_tests(self, metafunc):
        if "case" in metafunc.fixturenames:
            labels = self.CASES.get(metafunc.function.__name__, [""])
            metafunc.parametrize("case", labels, ids=[label or "default" for label in labels])
        if "bad" in metafunc.fixturenames:
            metafunc.parametrize("bad", sorted(self.BAD_INPUTS))
        if "cuda_dtype" in metafunc.fixturenames:
            metafunc.parametrize("cuda_dtype", self.CUDA_DTYPES, ids=[str(d).split(".")[-1] for d in self.CUDA_DTYPES])
        if "grad_dtype" in metafunc.fixturenames:
            metafunc.parametrize("grad_dtype", self.GRAD_DTYPES, ids=[str(d).split(".")[-1] for d in self.GRAD_DTYPES])

    # ---- hooks with defaults ---------------------------------------------------------------------

    def tol(self, dtype):
        return None

    def cuda_tol(self, dtype):
        return None

    def check_output(self, out, args, case):
        pass

    def assert_matches(self, ours, theirs, tol, dtype, what):
        """How outputs of ours and the oracle (reference, CPU kernel) are compared; ``tol`` is the
        check's tolerance hook for ``dtype`` (None: bitwise)."""
        assert_same(ours, theirs, tol, what)

    def check_cuda(self, args, dtype, case):
        """Extra CPU == CUDA assertions (e.g. the backward ops on both devices); ``args`` on the CPU."""

    def call(self, args):
        return self.fn(*args)

    # ---- checks ----------------------------------------------------------------------------------

    @pytest.mark.parametrize("device", DEVICES)
    @pytest.mark.parametrize("dtype", FLOAT_DTYPES)
    def test_matches_reference(self, device, dtype, case):
        args = self.reference_inputs(device, dtype, case)
        out = self.call(args)
        for t in as_tuple(out):
            assert t is None or t.device.type == device
        self.assert_matches(out, self.ref(*to_device(detached(args), "cpu")), self.tol(dtype), dtype, "output")
        self.check_output(out, args, case)

    @pytest.mark.parametrize("device", DEVICES)
    @pytest.mark.parametrize("requires_grad", [False, True])
    def test_opcheck(self, device, requires_grad, case):
        for args in self.opcheck_inputs(device, requires_grad, case):
            torch.library.opcheck(self.op, args)

    @pytest.mark.parametrize("device", DEVICES)
    def test_compile_fullgraph_equals_eager(self, device, case):
        f, args = self.compile_case(device, case)
        cf = torch.compile(f, fullgraph=True, backend=compile_backend(device))
        compiled, eager = cf(*args), f(*args)
        assert_same(compiled, eager, dict(rtol=1.3e-6, atol=1e-5), "compiled output")
        leaves = [a for a in args if isinstance(a, torch.Tensor) and a.requires_grad]
        floats = [o for o in as_tuple(compiled) if o.is_floating_point() and o.requires_grad]
        if leaves and floats:
            eager_floats = [o for o in as_tuple(eager) if o.is_floating_point() and o.requires_grad]
            g1 = torch.autograd.grad(sum(o.sum() for o in floats), leaves)
            g2 = torch.autograd.grad(sum(o.sum() for o in eager_floats), leaves)
            assert_same(g1, g2, dict(rtol=1.3e-6, atol=1e-5), "compiled gradient")

    def test_export(self):
        f, tensors = self.export_case()

        class M(torch.nn.Module):
            def forward(self, *ts):
                return f(*ts)

        ep = torch.export.export(M(), tensors)
        assert f"fourdrvo.{self.op._schema.name.split('::')[1]}" in str(ep.graph)
        assert_same(ep.module()(*tensors), f(*tensors), None, "exported output")

    @needs_cuda
    def test_cuda_equals_cpu(self, cuda_dtype, case):
        dtype = cuda_dtype
        args = self.cuda_inputs(dtype, case)
        self.assert_matches(self.call(to_device(args, "cuda")), self.call(args), self.cuda_tol(dtype), dtype,
                            "CUDA output")
        self.check_cuda(args, dtype, case)

    def test_bad_input(self, bad):
        make_args, error, match = self.BAD_INPUTS[bad]
        with pytest.raises(error, match=match):
            self.call(make_args())


class DifferentiableOpSuite(OpSuite):
    """``OpSuite`` plus the backward checks. Further hooks:

    ``grad_inputs(device, dtype, case)`` -> ``(args, positions)``: args of the op and the positions
        of the inputs to differentiate (they are made leaves here); the loss is
        ``sum(loss_output(out) * w)`` for a fixed random ``w``, compared with the reference's
        autograd on the CPU in float64 (cast back), within ``grad_tol(dtype)``;
    ``loss_output(out)`` -> the differentiable output tensor (default: the first output);
    ``gradcheck_case(device, case)`` -> ``(f, inputs)`` or ``(f, inputs, gradcheck_kwargs)`` for
        ``torch.autograd.gradcheck`` (float64, tolerances ``GRADCHECK_TOL`` updated by the kwargs);
        the first input also serves the double-backward check;
    ``backward_case(device)`` -> ``(args, positions)`` for the determinism check (large enough that
        the CUDA atomics really contend).
    """

    GRADCHECK_TOL = dict(eps=1e-6, atol=1e-5)
    # default (atomic on CUDA) backward against the deterministic one: another summation order
    ATOMIC_TOL = dict(rtol=1e-4, atol=1e-3)

    def grad_tol(self, dtype):
        return {torch.float16: dict(rtol=4e-3, atol=4e-3), torch.bfloat16: dict(rtol=2e-2, atol=2e-2),
                torch.float32: dict(rtol=1e-5, atol=1e-5), torch.float64: dict(rtol=1e-10, atol=1e-10)}[dtype]

    def loss_output(self, out):
        return as_tuple(out)[0]

    def _grads(self, fn, args, positions, w):
        leaves = [args[p].detach().clone().requires_grad_() for p in positions]
        full = list(args)
        for p, leaf in zip(positions, leaves):
            full[p] = leaf
        y = self.loss_output(fn(*full))
        return torch.autograd.grad((y * w.to(y.dtype)).sum(), leaves)

    @pytest.mark.parametrize("device", DEVICES)
    def test_gradients_match_reference(self, device, grad_dtype, case):
        dtype = grad_dtype
        args, positions = self.grad_inputs(device, dtype, case)
        shape = self.loss_output(self.call(detached(args))).shape
        w = torch.randn(shape, generator=torch.Generator().manual_seed(1234), dtype=torch.float64)
        ours = self._grads(self.fn, args, positions, w.to(device))
        ref_args = tuple(a.double() if isinstance(a, torch.Tensor) and a.is_floating_point() else a
                         for a in to_device(detached(args), "cpu"))
        theirs = self._grads(self.ref, ref_args, positions, w)
        for p, g, r in zip(positions, ours, theirs):
            assert g.dtype == args[p].dtype and g.shape == args[p].shape
            assert g.abs().sum() > 0, f"gradient of argument {p} is all zero: the check would not see a wrong formula"
            self.assert_matches(g, r.to(g.dtype), self.grad_tol(dtype), dtype, f"gradient of argument {p}")

    @pytest.mark.parametrize("device", DEVICES)
    def test_autograd_kernel_runs_only_where_a_gradient_can_flow(self, device):
        # fourdrvo_ops._call runs the op below autograd when no gradient can flow, as the autograd
        # kernel itself would, without its Python round trip: same values, no graph node. Where a
        # gradient flows it applies the op's eager autograd.Function: a graph node, and torch's
        # generated Python kernel does not run either.
        case = self.CASES.get("test_gradients_match_reference", [""])[0]
        args, positions = self.grad_inputs(device, torch.float32, case)
        full = list(detached(args))
        for p in positions:
            full[p] = full[p].clone().requires_grad_()
        out, names = python_calls(lambda: self.fn(*full))
        y = self.loss_output(out)
        assert y.grad_fn is not None, "inputs that require grad: a graph node"
        assert AUTOGRAD_KERNEL not in names, "inputs that require grad: the generated autograd kernel ran"
        with torch.no_grad():
            no_grad_out, no_grad_names = python_calls(lambda: self.fn(*full))
        plain_out, plain_names = python_calls(lambda: self.fn(*detached(args)))
        for label, o, n in (("under no_grad", no_grad_out, no_grad_names),
                            ("inputs without grad", plain_out, plain_names)):
            assert AUTOGRAD_KERNEL not in n, f"{label}: the Python autograd kernel ran"
            assert all(t is None or not t.requires_grad for t in as_tuple(o)), label
            assert_same(o, detached(as_tuple(out)) if isinstance(out, tuple) else out.detach(), None, label)

    @pytest.mark.parametrize("device", DEVICES)
    def test_eager_autograd_equals_the_registered_autograd(self, device):
        # The eager autograd.Function (fourdrvo_ops._call.register_autograd) and the formula
        # registered with torch.library.register_autograd, which the dispatcher runs (here forced by
        # an active torch-function mode, under which call() leaves the op to the dispatcher), are
        # built from the same setup_context and backward: the same outputs and gradients, bit for bit.
        case = self.CASES.get("test_gradients_match_reference", [""])[0]
        args, positions = self.grad_inputs(device, torch.float32, case)
        shape = self.loss_output(self.call(detached(args))).shape
        w = torch.randn(shape, generator=torch.Generator().manual_seed(4321), dtype=torch.float64).to(device)
        torch.use_deterministic_algorithms(True)  # one summation order on both paths (CUDA atomics)
        try:
            eager, eager_names = python_calls(lambda: self._grads(self.fn, args, positions, w))
            with _PassThroughMode():
                registered, names = python_calls(lambda: self._grads(self.fn, args, positions, w))
        finally:
            torch.use_deterministic_algorithms(False)
        assert AUTOGRAD_KERNEL not in eager_names, "eager: the generated autograd kernel ran"
        assert AUTOGRAD_KERNEL in names, "under a torch-function mode the op must go through the dispatcher"
        assert all(g.abs().sum() > 0 for g in eager), "an all-zero gradient would not show a difference"
        assert_same(eager, registered, None, "eager against registered autograd")

    def test_plain_backward_runs_the_backward_op_below_autograd(self):
        # A plain backward runs with grad mode off, so the backward op goes below autograd directly,
        # not through its own Python autograd kernel (registered only to refuse double backward).
        # CPU: the autograd engine runs a CPU backward on the calling thread, which sys.setprofile sees.
        case = self.CASES.get("test_gradients_match_reference", [""])[0]
        args, positions = self.grad_inputs("cpu", torch.float32, case)
        full = list(detached(args))
        for p in positions:
            full[p] = full[p].clone().requires_grad_()
        y = self.loss_output(self.fn(*full))
        grads, names = python_calls(lambda: torch.autograd.grad(y.sum(), [full[p] for p in positions]))
        assert AUTOGRAD_KERNEL not in names, "the backward op went through its Python autograd kernel"
        assert all(g is not None for g in grads)

    @pytest.mark.parametrize("device", DEVICES)
    def test_gradcheck_float64(self, device, case):
        f, inputs, *kwargs = self.gradcheck_case(device, case)
        assert torch.autograd.gradcheck(f, inputs, **{**self.GRADCHECK_TOL, **(kwargs[0] if kwargs else {})})

    def test_double_backward_raises(self):
        f, inputs, *_ = self.gradcheck_case("cpu", self.CASES.get("test_gradcheck_float64", [""])[0])
        out = f(*inputs)
        (g,) = torch.autograd.grad((out.double() ** 2).sum(), inputs[0], create_graph=True)
        with pytest.raises(RuntimeError, match="double backward"):
            g.sum().backward()

    @pytest.mark.parametrize("device", DEVICES)
    def test_deterministic_backward_is_bitwise_reproducible(self, device):
        args, positions = self.backward_case(device)
        y = self.loss_output(self.call(detached(args)))
        w = torch.randn(y.shape, generator=torch.Generator().manual_seed(99), dtype=torch.float64).to(device)
        grads = []
        torch.use_deterministic_algorithms(True)
        try:
            for _ in range(2):
                grads.append(self._grads(self.fn, args, positions, w))
        finally:
            torch.use_deterministic_algorithms(False)
        assert_same(grads[0], grads[1], None, "deterministic gradient")
        # The default (atomic on CUDA) path sums in another order: equal up to float32 rounding.
        fast = self._grads(self.fn, args, positions, w)
        for p, g, d in zip(positions, fast, grads[0]):
            self.assert_matches(g, d, self.ATOMIC_TOL, args[p].dtype, f"default-path gradient of argument {p}")
