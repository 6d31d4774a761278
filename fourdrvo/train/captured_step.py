"""The training step (forward, loss, backward, optimizer step), eager or replayed from one CUDA graph.

Why: at batch 8 the eager step on a GPU is bound by launching its kernels from Python (forward,
autograd backward and Adam: thousands of small kernels), not by running them. No op of the step
reads a value back to the host (the network has no ``.item()`` and no data-dependent shapes; the
loss terms stay on the device), so the whole step can be captured once in a CUDA graph and replayed
for every batch of the same shapes, as ``GraphedForward`` does for the inference forward.

``training_step(net, model, optimizer, batch)`` is the one definition of the step's math, used by
both paths. ``make_train_step(mode, ...)`` returns the callable the training loop runs once per
batch, ``step(batch) -> tensor [3]`` (this step's loss, L_e_final, L_t_final, on the device, not
read back: the loop reads them back in groups):

* ``EagerTrainStep``: ``prepare(batch)`` (host -> device) then ``training_step``;
* ``CapturedTrainStep``: on its first batch it warms up, captures the step into a CUDA graph whose
  inputs are static device copies of the batch's tensor fields, and checks the replay against the
  eager step; every later batch of the same field shapes and dtypes is copied into those buffers
  and the graph replayed. A batch of other shapes runs the eager step (same parameters, optimizer
  state and RNG, so the sequence of updates is what the eager loop computes; the training loader
  drops the last partial batch, so in ``fourdrvo train`` this does not happen).

Mode ``cuda_graph``: ``"on"`` captures or raises; ``"off"`` is eager; ``"auto"`` (default) captures
on CUDA and falls back to eager, with a ``RuntimeWarning``, where it cannot (capture failed, an
optimizer other than fused/capturable Adam, DistributedDataParallel); on the CPU it is eager
without a warning.

What the captured step keeps exact:
* Parameters, BatchNorm buffers, optimizer state, CPU and CUDA RNG: warm-up and capture change
  none of them (they are snapshotted first and copied back in place, so the graph's addresses stay
  valid); the first replay is the first real step. Adam state that warm-up created for a fresh
  optimizer is zeroed, which is exactly Adam's lazy initial state (step 0, zero moments).
* Dropout: the graph draws from the default CUDA generator's Philox stream with the offsets an eager
  step would use, and advances the generator by as much (torch's graph-safe RNG), so ``torch`` RNG
  state saved in a checkpoint resumes the same stream.
* The learning rate: a float ``lr`` would be baked into the captured Adam kernel, so capture runs
  with ``param_groups[i]["lr"]`` swapped for a one-element device tensor, and before each replay a
  changed float ``lr`` (set by the LR scheduler) is written into that tensor. Outside capture the
  param groups keep their float ``lr`` and ``capturable`` flag: ``optimizer.state_dict()`` and
  checkpoints are those of the eager loop.
* Replacing the optimizer state (``optimizer.load_state_dict``) or a param group's other
  hyper-parameters after capture is detected before the next replay and the step is captured again.
  Replacing parameter tensors of the model (not loading values into them) is not: build a new step.

The graph holds the model's parameters, gradients and optimizer state by address; after a replay
each parameter's ``.grad`` is that step's gradient (graph memory).
"""
from __future__ import annotations

import contextlib
import warnings
from typing import Any, Callable, Dict, List, Mapping, Optional

import torch
from torch import nn

MODES = ("auto", "on", "off")
LOSS_TERMS = ("loss", "L_e_final", "L_t_final")
# Warm-up steps before capture (torch.cuda.graphs' whole-network recipe): lazy initialisation
# (cuBLAS/cuDNN handles and workspaces, the optimizer state) must not happen inside the capture.
WARMUP_STEPS = 3
# The first replay must give the loss terms of the first (eager) warm-up step from the same state
# and RNG: the same kernels on the same inputs. The margin is for kernels whose float summation
# order is not fixed (atomics); a replay that reads stale inputs or a wrong dropout stream is off
# by far more.
REPLAY_RTOL, REPLAY_ATOL = 1e-3, 1e-5

Batch = Mapping[str, Any]


def parse_mode(value: Any) -> str:
    """``"auto" | "on" | "off"`` (also YAML's booleans: ``--set cuda_graph=on`` parses as True)."""
    if value is True:
        return "on"
    if value is False:
        return "off"
    if isinstance(value, str) and value.lower() in MODES:
        return value.lower()
    raise ValueError(f"cuda_graph: expected one of {', '.join(MODES)}, got {value!r}")


def training_step(net: nn.Module, model: nn.Module, optimizer: torch.optim.Optimizer, batch: Batch,
                  grad_clip: float = 0.0, bf16: bool = False) -> torch.Tensor:
    """One optimisation step on a device batch: forward (``net``: the model or its DDP wrapper; bf16
    autocast when ``bf16``), ``model.loss`` in float32, backward, gradient clipping when
    ``grad_clip > 0``, ``optimizer.step()``. Returns the detached ``[loss, L_e_final, L_t_final]``."""
    # The autocast weight cache is off: under capture its cached casts would outlive the region.
    with torch.autocast("cuda", dtype=torch.bfloat16, enabled=bf16, cache_enabled=False):
        out = net(batch)
    terms = model.loss({k: v.float() if torch.is_floating_point(v) else v for k, v in out.items()}, batch)
    optimizer.zero_grad(set_to_none=True)
    terms["loss"].backward()
    if grad_clip > 0:
        torch.nn.utils.clip_grad_norm_(model.parameters(), grad_clip)
    optimizer.step()
    return torch.stack([terms[n].detach().float() for n in LOSS_TERMS])


class EagerTrainStep:
    """``step(batch)``: ``prepare(batch)`` (to the device) and ``training_step``."""

    graph_steps = 0

    def __init__(self, net: nn.Module, model: nn.Module, optimizer: torch.optim.Optimizer,
                 prepare: Callable[[Batch], Batch], grad_clip: float = 0.0, bf16: bool = False) -> None:
        self.net, self.model, self.optimizer, self.prepare = net, model, optimizer, prepare
        self.grad_clip, self.bf16 = float(grad_clip), bool(bf16)
        self.eager_steps = 0

    def __call__(self, batch: Batch) -> torch.Tensor:
        self.eager_steps += 1
        return training_step(self.net, self.model, self.optimizer, self.prepare(batch), self.grad_clip, self.bf16)


# ---------------------------------------------------------------------------------------------
# Pieces of the captured step


class StaticBatch:
    """Buffers on ``device`` shaped like the tensor fields of ``example`` (other fields, e.g. the
    sequence names, are not inputs of the step and are ignored)."""

    def __init__(self, example: Batch, device: torch.device) -> None:
        self.buffers: Dict[str, torch.Tensor] = {
            k: torch.empty(v.shape, dtype=v.dtype, device=device) for k, v in example.items()
            if isinstance(v, torch.Tensor)}
        if not self.buffers:
            raise ValueError("batch: it has no tensor fields")

    def mismatch(self, batch: Batch) -> Optional[str]:
        """``None`` when ``batch`` fits the buffers, else why not (naming the first field)."""
        keys = sorted(k for k, v in batch.items() if isinstance(v, torch.Tensor))
        if keys != sorted(self.buffers):
            return f"batch tensor fields {keys} differ from the captured {sorted(self.buffers)}"
        for k in keys:
            v, s = batch[k], self.buffers[k]
            if v.shape != s.shape or v.dtype != s.dtype:
                return (f"batch[{k!r}] is {tuple(v.shape)} {v.dtype}; the step was captured for "
                        f"{tuple(s.shape)} {s.dtype}")
        return None

    def copy_from(self, batch: Batch) -> None:
        """Copy the tensor fields of ``batch`` (any device; asynchronous from pinned memory) in."""
        for k, s in self.buffers.items():
            s.copy_(batch[k], non_blocking=True)


def _optimizer_state_tensors(optimizer: torch.optim.Optimizer):
    for p, st in optimizer.state.items():
        for k, v in st.items():
            if isinstance(v, torch.Tensor):
                yield p, k, v


class StateSnapshot:
    """Parameters, buffers, optimizer state and the CPU / CUDA RNG of a training setup, taken now
    and written back in place by ``restore()`` (tensor addresses are kept: a captured graph that
    holds them stays valid). Optimizer state created after the snapshot is zeroed by ``restore``:
    for Adam that is its lazy initial state."""

    def __init__(self, model: nn.Module, optimizer: torch.optim.Optimizer, device: torch.device) -> None:
        self.model, self.optimizer, self.device = model, optimizer, device
        seen = set()
        self.tensors: List[tuple] = []
        for t in list(model.parameters()) + list(model.buffers()):
            if id(t) not in seen:
                seen.add(id(t))
                self.tensors.append((t, t.detach().clone()))
        self.opt_state = {(id(p), k): v.detach().clone() for p, k, v in _optimizer_state_tensors(optimizer)}
        self.cpu_rng = torch.get_rng_state()
        self.cuda_rng = torch.cuda.get_rng_state(device) if device.type == "cuda" else None

    @torch.no_grad()
    def restore(self) -> None:
        for t, saved in self.tensors:
            t.copy_(saved)
        for p, k, v in _optimizer_state_tensors(self.optimizer):
            saved = self.opt_state.get((id(p), k))
            if saved is None:
                v.zero_()
            else:
                v.copy_(saved)
        torch.set_rng_state(self.cpu_rng)
        if self.cuda_rng is not None:
            torch.cuda.set_rng_state(self.cuda_rng, self.device)


class GraphLearningRates:
    """One float32 device tensor per param group holding its ``lr``: captured Adam reads the rate
    from it, so the scheduler's later float changes reach the graph through ``sync()``."""

    def __init__(self, optimizer: torch.optim.Optimizer, device: torch.device) -> None:
        self.optimizer = optimizer
        self.values = [g["lr"] for g in optimizer.param_groups]
        self.tensors = [g["lr"] if isinstance(g["lr"], torch.Tensor) and g["lr"].device == device
                        else torch.tensor(float(g["lr"]), dtype=torch.float32, device=device)
                        for g in optimizer.param_groups]

    def sync(self) -> None:
        """Write each group's current float ``lr`` into its tensor where it changed (no host sync)."""
        for i, g in enumerate(self.optimizer.param_groups):
            lr = g["lr"]
            if lr is not self.tensors[i] and lr != self.values[i]:
                self.tensors[i].fill_(float(lr))
                self.values[i] = lr

    @contextlib.contextmanager
    def swapped_in(self):
        """During capture: ``lr`` is the device tensor and ``capturable`` is True (for fused Adam
        that flag only gates the optimizer's capture check; fused Adam keeps ``step`` on the device
        either way). Both are put back afterwards."""
        saved = [(g["lr"], g.get("capturable", False)) for g in self.optimizer.param_groups]
        self.sync()
        try:
            for g, t in zip(self.optimizer.param_groups, self.tensors):
                g["lr"], g["capturable"] = t, True
            yield
        finally:
            for g, (lr, cap) in zip(self.optimizer.param_groups, saved):
                g["lr"], g["capturable"] = lr, cap


def _group_signature(optimizer: torch.optim.Optimizer) -> tuple:
    """What a captured optimizer step depends on besides ``lr`` and the tensors: the param lists
    and every other hyper-parameter (baked into the graph as kernel arguments)."""
    def value(v):
        return ("tensor", id(v)) if isinstance(v, torch.Tensor) else v

    return tuple((id(g["params"]), len(g["params"]),
                  tuple(sorted((k, value(v)) for k, v in g.items() if k not in ("params", "lr", "capturable"))))
                 for g in optimizer.param_groups)


def capture_problem(model: nn.Module, optimizer: torch.optim.Optimizer, device: torch.device,
                    distributed: bool = False) -> Optional[str]:
    """Why this setup cannot be captured, or ``None``."""
    if device.type != "cuda":
        return f"capturing the training step needs a CUDA device (training on {device})"
    if distributed:
        return "the training step is not captured under DistributedDataParallel"
    if type(optimizer) not in (torch.optim.Adam, torch.optim.AdamW):
        return f"the captured step supports Adam/AdamW (fused or capturable), not {type(optimizer).__name__}"
    for g in optimizer.param_groups:
        if not (g.get("fused") or g.get("capturable")):
            return "Adam must be fused=True (as make_optimizer builds it on CUDA) or capturable=True"
    bad = [p for p in model.parameters()
           if p.device.type != "cuda" or (device.index is not None and p.device.index != device.index)]
    if bad:
        return f"every parameter must be on {device}, one is on {bad[0].device}"
    return None


class CapturedTrainStep:
    """The training step replayed from a CUDA graph (see the module docstring).

    ``required``: raise when capture fails instead of warning and continuing eagerly.
    ``graph_steps`` / ``eager_steps`` count the steps each path ran."""

    def __init__(self, net: nn.Module, model: nn.Module, optimizer: torch.optim.Optimizer,
                 prepare: Callable[[Batch], Batch], grad_clip: float = 0.0, bf16: bool = False,
                 required: bool = False, device: Optional[torch.device] = None) -> None:
        self.net, self.model, self.optimizer, self.prepare = net, model, optimizer, prepare
        self.grad_clip, self.bf16, self.required = float(grad_clip), bool(bf16), bool(required)
        self.device = device if device is not None else next(model.parameters()).device
        self.failed = False
        self.graph_steps = 0
        self.eager_steps = 0
        self._release()

    # ---- the two paths --------------------------------------------------------------------------
    def __call__(self, batch: Batch) -> torch.Tensor:
        if not self.model.training:
            raise RuntimeError("CapturedTrainStep: the model is in eval mode; the step trains it "
                               "(train-mode BatchNorm and dropout are what is captured)")
        if self.failed:
            return self._eager(batch)
        if self.graph is None or self._stale():
            return self._capture_or_fall_back(batch)
        if self.static.mismatch(batch) is not None:
            return self._eager(batch)
        self.static.copy_from(batch)
        self.lrs.sync()
        if not self._grads_bound:
            self._bind_grads()
        self.graph.replay()
        self.graph_steps += 1
        return self.static_out.clone()  # the next replay overwrites static_out

    def _eager(self, batch: Batch) -> torch.Tensor:
        self.eager_steps += 1
        self._grads_bound = False  # .grad now holds this eager step's gradients
        return training_step(self.net, self.model, self.optimizer, self.prepare(batch), self.grad_clip, self.bf16)

    def _bind_grads(self) -> None:
        for p, g in zip(self._params, self._graph_grads):
            p.grad = g
        self._grads_bound = True

    # ---- capture --------------------------------------------------------------------------------
    def _release(self) -> None:
        self.graph: Optional[torch.cuda.CUDAGraph] = None
        self.static: Optional[StaticBatch] = None
        self.static_out: Optional[torch.Tensor] = None
        self.lrs: Optional[GraphLearningRates] = None
        self._params: List[nn.Parameter] = []
        self._graph_grads: List[Optional[torch.Tensor]] = []
        self._grads_bound = True
        self._state_obj = None
        self._signature = None

    def _stale(self) -> bool:
        return (self.optimizer.state is not self._state_obj
                or _group_signature(self.optimizer) != self._signature)

    def _capture_or_fall_back(self, batch: Batch) -> torch.Tensor:
        self._release()
        try:
            return self._capture(batch)
        except Exception as exc:
            self._release()
            for p in self.model.parameters():
                p.grad = None  # graph memory, or a warm-up's gradients
            if self.required:
                raise RuntimeError(f"cuda_graph=on: capturing the training step failed: "
                                   f"{type(exc).__name__}: {exc}") from exc
            line = (str(exc).strip().splitlines() or [""])[0][:300]
            warnings.warn(f"cuda_graph: capturing the training step failed ({type(exc).__name__}: {line}); "
                          "training eagerly", RuntimeWarning, stacklevel=3)
            self.failed = True
            return self._eager(batch)

    def _capture(self, batch: Batch) -> torch.Tensor:
        """Warm up, capture and replay once on ``batch``; returns the first step's loss terms.
        On any error the training state is as it was before (parameters, optimizer, RNG)."""
        problem = capture_problem(self.model, self.optimizer, self.device)
        if problem:
            raise ValueError(problem)
        static = StaticBatch(batch, self.device)
        static.copy_from(batch)
        snapshot = StateSnapshot(self.model, self.optimizer, self.device)
        try:
            out = self._record(static, snapshot)
        except BaseException:
            with contextlib.suppress(Exception):  # the warm-up's kernels finish before the restore
                torch.cuda.synchronize(self.device)
            snapshot.restore()
            raise
        self.static = static
        self._state_obj = self.optimizer.state
        self._signature = _group_signature(self.optimizer)
        self.graph_steps += 1
        return out

    def _record(self, static: StaticBatch, snapshot: StateSnapshot) -> torch.Tensor:
        """Warm-up, ``snapshot.restore()``, capture, the first replay and its check; sets the graph."""
        with torch.cuda.device(self.device):
            return self._record_on_device(static, snapshot)

    def _record_on_device(self, static: StaticBatch, snapshot: StateSnapshot) -> torch.Tensor:
        def step() -> torch.Tensor:
            return training_step(self.net, self.model, self.optimizer, self.prepare(dict(static.buffers)),
                                 self.grad_clip, self.bf16)

        current = torch.cuda.current_stream()
        side = torch.cuda.Stream()
        side.wait_stream(current)
        with torch.cuda.stream(side):
            first = step()
            for _ in range(WARMUP_STEPS - 1):
                step()
        current.wait_stream(side)
        snapshot.restore()  # undo the warm-up: the replay below is the first real step
        lrs = GraphLearningRates(self.optimizer, self.device)
        graph = torch.cuda.CUDAGraph()
        # The outer stream context puts the current stream back even when capture fails (the graph
        # context would leave its capture stream current). thread_local: the DataLoader's
        # pin-memory thread may call CUDA while the step is being captured.
        with lrs.swapped_in(), torch.cuda.stream(current), \
                torch.cuda.graph(graph, capture_error_mode="thread_local"):
            static_out = step()
        graph.replay()
        if not torch.allclose(static_out, first, rtol=REPLAY_RTOL, atol=REPLAY_ATOL, equal_nan=True):
            raise RuntimeError(f"the replayed step gives loss terms {static_out.tolist()}, the eager step "
                               f"{first.tolist()}: the step is not capturable as is")
        self.graph, self.static_out, self.lrs = graph, static_out, lrs
        self._params = [p for p in self.model.parameters()]
        self._graph_grads = [p.grad for p in self._params]
        self._grads_bound = True
        return static_out.clone()


def make_train_step(mode: Any, net: nn.Module, model: nn.Module, optimizer: torch.optim.Optimizer,
                    device: torch.device, prepare: Callable[[Batch], Batch], grad_clip: float = 0.0,
                    bf16: bool = False, distributed: bool = False):
    """The training loop's step for ``cuda_graph`` = ``mode`` (see the module docstring): an
    ``EagerTrainStep`` or a ``CapturedTrainStep``. Raises ``ValueError`` for ``"on"`` where capture
    is impossible (CPU, DDP, another optimizer)."""
    mode = parse_mode(mode)
    if mode == "off":
        return EagerTrainStep(net, model, optimizer, prepare, grad_clip, bf16)
    problem = capture_problem(model, optimizer, device, distributed)
    if problem:
        if mode == "on":
            raise ValueError(f"cuda_graph=on: {problem}")
        if device.type == "cuda":
            warnings.warn(f"cuda_graph: {problem}; training eagerly", RuntimeWarning, stacklevel=2)
        return EagerTrainStep(net, model, optimizer, prepare, grad_clip, bf16)
    return CapturedTrainStep(net, model, optimizer, prepare, grad_clip, bf16, required=mode == "on", device=device)


__all__ = ["MODES", "LOSS_TERMS", "parse_mode", "training_step", "EagerTrainStep", "CapturedTrainStep",
           "StaticBatch", "StateSnapshot", "GraphLearningRates", "capture_problem", "make_train_step"]
