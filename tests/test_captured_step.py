"""The training step replayed from a CUDA graph (``fourdrvo.train.captured_step``).

CPU: the eager step and the fallback of a failed capture give bit for bit the losses, parameters,
optimizer state and RNG of the plain training loop; a capture that fails after its warm-up leaves
the training state untouched; the snapshot/restore, learning-rate tensor, static-buffer, staleness
and mode pieces do what the captured step relies on; ``fourdrvo train`` parses the switch.
CUDA (run on the GPU machine): each replayed step equals the eager step from the same state and RNG
(loss terms, gradients, BatchNorm statistics, the Adam update, the generator's advance), with and
without dropout; a captured run follows an eager run through an LR schedule; learning-rate changes
reach the graph; a batch of another shape runs eagerly; a resumed ``fourdrvo train`` run with the
captured step continues the uninterrupted one; a host sync in the step makes capture fail with a
warning and the eager fallback trains on from the untouched state.
"""
import copy
import os
import subprocess
import sys
import warnings

import numpy as np
import pytest
import torch

from fourdrvo.train import captured_step as CS
from fourdrvo.train.captured_step import (LOSS_TERMS, CapturedTrainStep, EagerTrainStep, GraphLearningRates,
                                    StateSnapshot, StaticBatch, capture_problem, make_train_step, parse_mode,
                                    training_step)
from fourdrvo.model import get_backend
from helpers import skip_without_cuda
from test_fold import batch_for, make_model
from test_train import _cfg, _log, data_dir  # noqa: F401  (data_dir: the fixture)

pytestmark = pytest.mark.usefixtures("one_thread")

N_STEPS = 3
TESTS = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(TESTS)


def _setup(device, dropout=0.0, lr=1e-3, seed=4):
    """A small camera + radar model in training mode and Adam as ``make_optimizer`` builds it (fused
    on CUDA). The same seed gives the same initial state."""
    model = make_model({"dropout": dropout}, backend=get_backend("custom", fallback="reference"), seed=seed)
    model = model.to(device).train()
    return model, torch.optim.Adam(model.parameters(), lr=lr, fused=device == "cuda" or None)


def _batches(cfg, device, n, B=2):
    return [batch_for(cfg, B=B, seed=20 + i, device=device) for i in range(n)]


def _identity(batch):
    return batch


def _plain_loop(model, opt, batches):
    """The training loop's step as ``fourdrvo train`` wrote it inline before the captured step."""
    losses = []
    for b in batches:
        out = model(b)
        terms = model.loss({k: v.float() if torch.is_floating_point(v) else v for k, v in out.items()}, b)
        opt.zero_grad(set_to_none=True)
        terms["loss"].backward()
        opt.step()
        losses.append(torch.stack([terms[n].detach().float() for n in LOSS_TERMS]))
    return losses


def _state(model, opt):
    return {k: v.detach().clone() for k, v in model.state_dict().items()}, copy.deepcopy(opt.state_dict())


def _load(model, opt, state):
    model.load_state_dict(state[0])
    opt.load_state_dict(copy.deepcopy(state[1]))


def _assert_same_state(a, b):
    """Bit for bit: model parameters and buffers, optimizer state and param groups."""
    assert a[0].keys() == b[0].keys()
    for k in a[0]:
        assert torch.equal(a[0][k], b[0][k]), k
    assert a[1]["param_groups"] == b[1]["param_groups"]
    assert a[1]["state"].keys() == b[1]["state"].keys()
    for i, st in a[1]["state"].items():
        assert st.keys() == b[1]["state"][i].keys()
        for k, v in st.items():
            assert torch.equal(v, b[1]["state"][i][k]), (i, k)


def _params(model):
    return {n: p.detach().clone() for n, p in model.named_parameters()}


def _relative_distance(a, b, origin):
    """``|a - b| / |b - origin|`` over all parameters: the disagreement of two training runs as a
    fraction of how far training moved them. Adam turns float-rounding noise in gradients that are
    ~0 (a bias in front of a softmax) into full-size steps of those few entries, so two runs that
    differ in the summation order of some backward kernels are compared this way, not elementwise."""
    num = sum(float((a[k].double() - b[k].double()).pow(2).sum()) for k in a)
    den = sum(float((b[k].double() - origin[k].double()).pow(2).sum()) for k in a)
    return (num / den) ** 0.5


# ------------------------------------------------------------------------------------------------
# CPU
# ------------------------------------------------------------------------------------------------
@pytest.mark.parametrize("dropout", [0.0, 0.5])
def test_eager_step_and_capture_fallback_equal_the_plain_loop_bit_for_bit(dropout):
    results = {}
    for kind in ("plain", "eager", "fallback"):
        model, opt = _setup("cpu", dropout)
        batches = _batches(model.cfg, "cpu", N_STEPS)
        torch.manual_seed(7)
        if kind == "plain":
            losses = _plain_loop(model, opt, batches)
        elif kind == "eager":
            with warnings.catch_warnings():
                warnings.simplefilter("error")  # auto on the CPU: eager, without a warning
                step = make_train_step("auto", model, model, opt, torch.device("cpu"), _identity)
            assert isinstance(step, EagerTrainStep)
            losses = [step(b) for b in batches]
            assert step.eager_steps == N_STEPS and step.graph_steps == 0
        else:
            step = CapturedTrainStep(model, model, opt, _identity)
            with pytest.warns(RuntimeWarning, match="capturing the training step failed.*CUDA device.*training eagerly"):
                losses = [step(b) for b in batches]
            assert step.failed and step.eager_steps == N_STEPS and step.graph_steps == 0
        results[kind] = (torch.stack(losses), _state(model, opt), torch.get_rng_state())
    ref_losses, ref_state, ref_rng = results["plain"]
    for kind in ("eager", "fallback"):
        losses, state, rng = results[kind]
        assert torch.equal(losses, ref_losses), kind
        _assert_same_state(state, ref_state)
        assert torch.equal(rng, ref_rng), kind
    assert not torch.equal(ref_losses[0], ref_losses[1])  # different batches, different losses


def test_a_capture_failing_after_its_warm_up_leaves_the_training_state_untouched(monkeypatch):
    """The capture itself needs a GPU: here warm-up steps really run (changing parameters,
    optimizer state and RNG) and then the 'capture' fails."""
    def failing_record(self, static, snapshot):
        for _ in range(CS.WARMUP_STEPS):
            training_step(self.net, self.model, self.optimizer, self.prepare(dict(static.buffers)))
        raise RuntimeError("CUDA error: operation not permitted when stream is capturing")

    monkeypatch.setattr(CS, "capture_problem", lambda *args, **kwargs: None)
    monkeypatch.setattr(CapturedTrainStep, "_record", failing_record)
    model, opt = _setup("cpu", dropout=0.5)
    batches = _batches(model.cfg, "cpu", N_STEPS + 1)
    torch.manual_seed(3)
    _plain_loop(model, opt, batches[:1])  # the optimizer has state to restore, as in a resumed run
    before, rng = _state(model, opt), torch.get_rng_state()

    strict = CapturedTrainStep(model, model, opt, _identity, required=True)
    with pytest.raises(RuntimeError, match="cuda_graph=on: capturing the training step failed.*not permitted"):
        strict(batches[1])
    _assert_same_state(_state(model, opt), before)
    assert torch.equal(torch.get_rng_state(), rng)
    assert all(p.grad is None for p in model.parameters())

    step = CapturedTrainStep(model, model, opt, _identity)
    with pytest.warns(RuntimeWarning, match="not permitted when stream is capturing"):
        got = [step(b) for b in batches[1:]]
    assert step.failed and step.eager_steps == N_STEPS

    ref, ref_opt = _setup("cpu", dropout=0.5)
    _load(ref, ref_opt, before)
    torch.set_rng_state(rng)
    want = _plain_loop(ref, ref_opt, batches[1:])
    assert torch.equal(torch.stack(got), torch.stack(want))
    _assert_same_state(_state(model, opt), _state(ref, ref_opt))


def test_snapshot_restores_exactly_and_zeroed_adam_state_trains_like_a_fresh_optimizer():
    model, opt = _setup("cpu", dropout=0.5)
    batches = _batches(model.cfg, "cpu", 2)
    init, rng = _state(model, opt), torch.get_rng_state()
    snap = StateSnapshot(model, opt, torch.device("cpu"))
    _plain_loop(model, opt, batches)
    snap.restore()
    assert torch.equal(torch.get_rng_state(), rng)
    m, o = _state(model, opt)
    assert all(torch.equal(m[k], init[0][k]) for k in m)
    assert o["state"] and all(int(torch.count_nonzero(v)) == 0 for st in o["state"].values() for v in st.values())
    # Zeroed Adam state is Adam's lazy initial state: training on from it equals a fresh optimizer.
    fresh, fresh_opt = _setup("cpu", dropout=0.5)
    torch.set_rng_state(rng)
    a = torch.stack(_plain_loop(model, opt, batches))
    torch.set_rng_state(rng)
    b = torch.stack(_plain_loop(fresh, fresh_opt, batches))
    assert torch.equal(a, b)
    _assert_same_state(_state(model, opt), _state(fresh, fresh_opt))
    # Existing state (a resumed optimizer) comes back as it was.
    mid = _state(model, opt)
    snap = StateSnapshot(model, opt, torch.device("cpu"))
    _plain_loop(model, opt, batches)
    snap.restore()
    _assert_same_state(_state(model, opt), mid)


def test_learning_rate_tensor_follows_the_scheduler_and_param_groups_keep_floats():
    model, opt = _setup("cpu")
    sched = torch.optim.lr_scheduler.StepLR(opt, step_size=1, gamma=0.1)
    lrs = GraphLearningRates(opt, torch.device("cpu"))
    t = lrs.tensors[0]
    assert t.dtype == torch.float32 and t.shape == () and float(t) == pytest.approx(1e-3)
    groups = copy.deepcopy(opt.state_dict()["param_groups"])
    with lrs.swapped_in():
        assert opt.param_groups[0]["lr"] is t and opt.param_groups[0]["capturable"] is True
    assert opt.state_dict()["param_groups"] == groups  # checkpoints see the eager optimizer
    opt.step()  # no gradients: nothing moves (the scheduler wants a step first)
    sched.step()
    assert opt.param_groups[0]["lr"] == pytest.approx(1e-4)
    lrs.sync()
    assert lrs.tensors[0] is t and float(t) == pytest.approx(1e-4, rel=1e-6)
    sched.step()
    with pytest.raises(KeyError):
        with lrs.swapped_in():  # syncs on entry, and puts the float back when the body fails
            assert float(opt.param_groups[0]["lr"]) == pytest.approx(1e-5, rel=1e-6)
            raise KeyError("capture failed")
    assert isinstance(opt.param_groups[0]["lr"], float) and opt.param_groups[0]["capturable"] is False


def test_static_batch_copies_tensor_fields_and_names_the_first_misfit():
    example = {"pc1": torch.randn(2, 8, 5), "img1": torch.randint(0, 255, (2, 3, 4, 6), dtype=torch.uint8),
               "sequence": ["a", "b"], "frame1": [0, 1]}
    static = StaticBatch(example, torch.device("cpu"))
    assert sorted(static.buffers) == ["img1", "pc1"]
    other = {"pc1": torch.randn(2, 8, 5), "img1": torch.randint(0, 255, (2, 3, 4, 6), dtype=torch.uint8),
             "sequence": ["c", "d"]}
    assert static.mismatch(other) is None
    static.copy_from(other)
    assert torch.equal(static.buffers["pc1"], other["pc1"]) and torch.equal(static.buffers["img1"], other["img1"])
    assert "batch['pc1'] is (3, 8, 5)" in static.mismatch({**other, "pc1": torch.randn(3, 8, 5)})
    assert "torch.float32" in static.mismatch({**other, "img1": other["img1"].float()})
    assert "differ from the captured" in static.mismatch({"pc1": other["pc1"]})
    assert "differ from the captured" in static.mismatch({**other, "K": torch.eye(3)})
    with pytest.raises(ValueError, match="no tensor fields"):
        StaticBatch({"sequence": ["a"]}, torch.device("cpu"))


def test_a_new_optimizer_state_or_hyper_parameter_asks_for_a_new_capture():
    model, opt = _setup("cpu")
    step = CapturedTrainStep(model, model, opt, _identity)
    step._state_obj, step._signature = opt.state, CS._group_signature(opt)  # as after a capture
    assert not step._stale()
    opt.param_groups[0]["lr"] = 5e-4  # the scheduler's: reaches the graph through the lr tensor
    assert not step._stale()
    opt.param_groups[0]["weight_decay"] = 1e-2  # baked into the captured kernel
    assert step._stale()
    opt.param_groups[0]["weight_decay"] = 0.0
    assert not step._stale()
    opt.load_state_dict(copy.deepcopy(opt.state_dict()))  # a resume: new state tensors
    assert step._stale()


def test_mode_parsing_and_where_capture_is_not_possible():
    assert [parse_mode(v) for v in ("auto", "ON", "off", True, False)] == ["auto", "on", "off", "on", "off"]
    with pytest.raises(ValueError, match="cuda_graph: expected one of auto, on, off, got 'sometimes'"):
        parse_mode("sometimes")
    model, adam = _setup("cpu")
    cpu, cuda = torch.device("cpu"), torch.device("cuda")
    assert "needs a CUDA device (training on cpu)" in capture_problem(model, adam, cpu)
    assert "DistributedDataParallel" in capture_problem(model, adam, cuda, distributed=True)
    sgd = torch.optim.SGD(model.parameters(), lr=0.01, momentum=0.9)
    assert "not SGD" in capture_problem(model, sgd, cuda)
    assert "fused=True" in capture_problem(model, adam, cuda)  # a plain (foreach) Adam
    fused = torch.optim.Adam(model.parameters(), lr=1e-3, fused=True)
    assert "every parameter must be on cuda" in capture_problem(model, fused, cuda)
    with pytest.raises(ValueError, match="cuda_graph=on: capturing the training step needs a CUDA device"):
        make_train_step("on", model, model, adam, cpu, _identity)
    assert isinstance(make_train_step("off", model, model, adam, cuda, _identity), EagerTrainStep)
    with pytest.warns(RuntimeWarning, match="not SGD.*training eagerly"):
        assert isinstance(make_train_step("auto", model, model, sgd, cuda, _identity), EagerTrainStep)


def test_train_switch_from_config_and_command_line(data_dir, tmp_path):  # noqa: F811
    import argparse

    from fourdrvo.cli.train import add_arguments, config_from_args
    from fourdrvo.train.config import TrainConfig
    from fourdrvo.train.loop import train

    assert TrainConfig().cuda_graph == "auto"
    parser = argparse.ArgumentParser()
    add_arguments(parser)
    assert config_from_args(parser.parse_args(["--cuda-graph", "off"])).cuda_graph == "off"
    assert config_from_args(parser.parse_args(["--set", "cuda_graph=on"])).cuda_graph == "on"  # typed --set: a string
    with pytest.raises(ValueError, match="cuda_graph=on: .*needs a CUDA device"):
        train(_cfg(data_dir, tmp_path / "on", device="cpu", cuda_graph="on"))
    with pytest.raises(ValueError, match="cuda_graph: expected"):
        train(_cfg(data_dir, tmp_path / "bad", device="cpu", cuda_graph="sometimes"))
    res = train(_cfg(data_dir, tmp_path / "cpu", device="cpu", epochs=1, max_steps_per_epoch=1, val_split=""))
    assert [r["graph_steps"] for r in _log(res["run_dir"])] == [0]


# ------------------------------------------------------------------------------------------------
# CUDA (run on the GPU machine; skipped where no GPU is visible)
# ------------------------------------------------------------------------------------------------
def _assert_grads_close(got, want, names):
    """Per parameter, |got - want| <= 1e-3 |want| + 1e-6 |all gradients| (some backward kernels
    accumulate with float atomics; gradients that are ~0, like a bias in front of a softmax, are
    pure rounding noise, hence the global term)."""
    total = sum(float(w.double().pow(2).sum()) for w in want if w is not None) ** 0.5
    for n, g, w in zip(names, got, want):
        assert (g is None) == (w is None), n
        if w is not None:
            err = float((g.double() - w.double()).norm())
            assert err <= 1e-3 * float(w.double().norm()) + 1e-6 * total, (n, err, float(w.norm()))


@pytest.mark.cuda
@pytest.mark.parametrize("dropout", [0.0, 0.5])
def test_cuda_captured_step_equals_the_eager_step(dropout, full_fp32):
    """Step by step from the same state and RNG (the eager twin is set to the captured model's state
    before each step): loss terms, gradients, BatchNorm statistics and the generator's advance of
    the replay equal the eager step's, and the graph's Adam update equals eager Adam applied to the
    graph's gradients."""
    skip_without_cuda()
    model, opt = _setup("cuda", dropout)
    twin, twin_opt = _setup("cuda", dropout)
    names = [n for n, _ in model.named_parameters()]
    step = CapturedTrainStep(model, model, opt, _identity, required=True)
    for i, b in enumerate(_batches(model.cfg, "cuda", N_STEPS)):
        before = _state(model, opt)
        _load(twin, twin_opt, before)
        rng = torch.cuda.get_rng_state()
        want = training_step(twin, twin, twin_opt, b)
        want_grads = [None if p.grad is None else p.grad.clone() for p in twin.parameters()]
        want_buffers = {k: v.clone() for k, v in twin.named_buffers()}
        rng_after = torch.cuda.get_rng_state()
        torch.cuda.set_rng_state(rng)
        got = step(b)  # i == 0: warm-up, capture and the first replay
        assert torch.equal(torch.cuda.get_rng_state(), rng_after), f"step {i}: the generator advanced differently"
        torch.testing.assert_close(got, want, rtol=1e-4, atol=1e-5, msg=lambda m: f"step {i} loss terms: {m}")
        got_grads = [p.grad for p in model.parameters()]
        _assert_grads_close(got_grads, want_grads, names)
        for k, v in model.named_buffers():
            torch.testing.assert_close(v, want_buffers[k], rtol=1e-4, atol=1e-5, msg=lambda m, k=k: f"{k}: {m}")
        # The optimizer part: eager Adam on the graph's gradients, from the state before the step.
        _load(twin, twin_opt, before)
        for p, g in zip(twin.parameters(), got_grads):
            p.grad = None if g is None else g.clone()
        twin_opt.step()
        for (n, p), q in zip(model.named_parameters(), twin.parameters()):
            torch.testing.assert_close(p, q, rtol=1e-5, atol=1e-7, msg=lambda m, n=n: f"step {i} {n}: {m}")
    assert step.graph_steps == N_STEPS and step.eager_steps == 0 and not step.failed
    assert all(isinstance(g["lr"], float) and not g["capturable"] for g in opt.param_groups)


@pytest.mark.cuda
def test_cuda_captured_run_follows_the_eager_run_through_an_lr_schedule(full_fp32):
    skip_without_cuda()
    runs = {}
    for kind in ("eager", "graph"):
        model, opt = _setup("cuda", dropout=0.5)
        sched = torch.optim.lr_scheduler.StepLR(opt, step_size=2, gamma=0.1)
        step = (CapturedTrainStep(model, model, opt, _identity, required=True) if kind == "graph"
                else EagerTrainStep(model, model, opt, _identity))
        origin = _params(model)
        torch.manual_seed(11)
        losses = []
        for b in _batches(model.cfg, "cuda", 4):
            losses.append(step(b))
            sched.step()  # lr 1e-3, 1e-3, then 1e-4, 1e-4
        runs[kind] = (torch.stack(losses), _params(model), origin, step)
    (le, pe, origin, _), (lg, pg, _, gstep) = runs["eager"], runs["graph"]
    assert gstep.graph_steps == 4
    torch.testing.assert_close(lg, le, rtol=1e-3, atol=1e-4)
    assert _relative_distance(pg, pe, origin) < 1e-2


@pytest.mark.cuda
def test_cuda_learning_rate_changes_reach_the_graph_and_other_shapes_run_eagerly(full_fp32):
    skip_without_cuda()
    model, opt = _setup("cuda")
    batches = _batches(model.cfg, "cuda", 4)
    step = CapturedTrainStep(model, model, opt, _identity, required=True)
    step(batches[0])  # captured at lr 1e-3
    for g in opt.param_groups:
        g["lr"] = 0.0  # what a scheduler does between steps
    before = _params(model)
    step(batches[1])
    assert all(torch.equal(p, before[n]) for n, p in model.named_parameters())  # lr 0: Adam moves nothing
    for g in opt.param_groups:
        g["lr"] = 1e-3
    step(batches[2])
    assert any(not torch.equal(p, before[n]) for n, p in model.named_parameters())
    assert step.graph_steps == 3 and step.eager_steps == 0
    step(batch_for(model.cfg, B=3, seed=40, device="cuda"))  # another batch size: the eager step
    assert step.eager_steps == 1 and step.graph_steps == 3
    step(batches[3])
    assert step.graph_steps == 4
    assert all(p.grad is g for p, g in zip(model.parameters(), step._graph_grads))  # .grad: this step's


@pytest.mark.cuda
def test_cuda_resume_with_the_captured_step_continues_the_run(data_dir, tmp_path, full_fp32):  # noqa: F811
    """``fourdrvo train`` with the captured step: 3 epochs in one go vs 1 epoch + resume. The
    optimizer state (fused Adam's device ``step`` tensors), scheduler and RNG round-trip through the
    checkpoint and the resumed run captures its step anew."""
    skip_without_cuda()
    from fourdrvo.train.loop import train
    from fourdrvo.train.state import find_checkpoint

    kw = dict(device="cuda", cuda_graph="on")
    full = train(_cfg(data_dir, tmp_path / "full", **kw))
    part = train(_cfg(data_dir, tmp_path / "part", epochs=1, **kw))
    after_one = _params(part["model"])
    resumed = train(_cfg(data_dir, tmp_path / "part", **kw), resume=str(tmp_path / "part"))
    a, b = _log(full["run_dir"]), _log(resumed["run_dir"])
    assert [r["epoch"] for r in b] == [1, 2, 3]
    assert all(r["graph_steps"] == r["steps"] for r in a + b)  # every step replayed, also after the resume
    np.testing.assert_allclose([r["train_loss"] for r in b], [r["train_loss"] for r in a], rtol=1e-3)
    assert b[-1]["lr"] == pytest.approx(1e-4)  # decayed after 2 epochs
    assert _relative_distance(_params(resumed["model"]), _params(full["model"]), after_one) < 1e-2
    for run in (full, resumed):
        st = torch.load(find_checkpoint(run["run_dir"]) + ".state.pt", map_location="cpu", weights_only=True)
        steps = {float(s["step"]) for s in st["optimizer"]["state"].values()}
        assert steps == {3.0 * 2}, steps  # 3 epochs x max_steps_per_epoch
        assert all(isinstance(g["lr"], float) for g in st["optimizer"]["param_groups"])


FAILURE_SCRIPT = r"""
import sys, warnings
sys.path[:0] = [{root!r}, {tests!r}]
import torch
from test_captured_step import _setup, _batches, _identity, _plain_loop, _state, _load, _assert_same_state
from fourdrvo.train.captured_step import CapturedTrainStep
from fourdrvo.model.net import FourDRVONet

torch.backends.cuda.matmul.fp32_precision = torch.backends.cudnn.conv.fp32_precision = "ieee"
loss = FourDRVONet.loss
def syncing_loss(self, out, batch):
    terms = loss(self, out, batch)
    float(terms["loss"])  # a host sync inside the step: not capturable
    return terms
FourDRVONet.loss = syncing_loss

model, opt = _setup("cuda")
batches = _batches(model.cfg, "cuda", 4)
_plain_loop(model, opt, batches[:1])  # optimizer state to restore, as in a resumed run
before = _state(model, opt)
strict = CapturedTrainStep(model, model, opt, _identity, required=True)
try:
    strict(batches[1])
    raise SystemExit("cuda_graph=on: capture with a host sync did not fail")
except RuntimeError as exc:
    assert "cuda_graph=on: capturing the training step failed" in str(exc), exc
_assert_same_state(_state(model, opt), before)
step = CapturedTrainStep(model, model, opt, _identity)
with warnings.catch_warnings(record=True) as caught:
    warnings.simplefilter("always")
    got = torch.stack([step(b) for b in batches[1:]])
msgs = [str(w.message) for w in caught if issubclass(w.category, RuntimeWarning)]
assert any("capturing the training step failed" in m and "training eagerly" in m for m in msgs), msgs
assert step.failed and step.eager_steps == 3 and step.graph_steps == 0
ref, ref_opt = _setup("cuda")
_load(ref, ref_opt, before)
want = torch.stack(_plain_loop(ref, ref_opt, batches[1:]))
torch.testing.assert_close(got[0], want[0], rtol=1e-5, atol=1e-6)  # the first eager step: from the untouched state
torch.testing.assert_close(got, want, rtol=1e-3, atol=1e-4)
print("fallback ok")
"""


@pytest.mark.cuda
def test_cuda_capture_failure_warns_and_trains_on_eagerly(tmp_path):
    """In a child process: a failed capture must not leave this test process's CUDA state behind."""
    skip_without_cuda()
    script = tmp_path / "failure.py"
    script.write_text(FAILURE_SCRIPT.format(root=ROOT, tests=TESTS))
    r = subprocess.run([sys.executable, str(script)], capture_output=True, text=True, timeout=600, cwd=ROOT,
                       env=dict(os.environ, OMP_NUM_THREADS="1"))
    assert r.returncode == 0 and "fallback ok" in r.stdout, (r.stdout[-2000:] + r.stderr[-4000:])
