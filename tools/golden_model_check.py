"""Golden check for refactors of the model that must not change its parameters or its math.

    python tools/golden_model_check.py save  /tmp/golden.pt   # on the code before the change
    python tools/golden_model_check.py check /tmp/golden.pt   # after it: strict load, same outputs

``save`` builds the default (paper) model, randomises every parameter and BatchNorm buffer (the
zero-initialised A-RCFM offsets/weights and identity BatchNorms would otherwise hide mistakes),
and stores its state_dict, a fixed-seed B=1 input (``bench_model.make_batch``: N=256, 640x400
image), the eval-mode outputs on both op backends, and, for a B=2 batch in train mode (batch
statistics; dropout set to 0 so no RNG is involved), the loss and every parameter gradient.
``check`` loads that state_dict with ``strict=True`` into a freshly built model of the current
code and compares everything (relative tolerance 1e-5 on eval outputs, 1e-4 on gradients, see ``main``).
"""
from __future__ import annotations

import os
import sys

import torch

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)
sys.path.insert(0, os.path.join(ROOT, "benchmarks"))

from bench_model import make_batch  # noqa: E402

from fourdrvo.model import ModelConfig, build_model  # noqa: E402

BACKENDS = ("custom", "reference")


def _randomise(model: torch.nn.Module, seed: int = 1) -> None:
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for p in model.parameters():
            p.add_(0.05 * torch.randn(p.shape, generator=g) * p.abs().mean().clamp_min(0.1))
        for m in model.modules():
            if isinstance(m, torch.nn.modules.batchnorm._BatchNorm):
                m.running_mean.copy_(0.1 * torch.randn(m.running_mean.shape, generator=g))
                m.running_var.copy_(0.5 + torch.rand(m.running_var.shape, generator=g))


def _eval_outputs(model, batch):
    out = {}
    model.eval()
    for name in BACKENDS:
        model.set_backend(name)
        with torch.inference_mode():
            out[name] = {k: v.clone() for k, v in model(batch).items()}
    return out


def _train_grads(model, batch):
    """Loss and gradients in train mode (BatchNorm batch statistics), dropout off, custom backend."""
    state = {k: v.clone() for k, v in model.state_dict().items()}
    model.train()
    drops = [m for m in model.modules() if isinstance(m, torch.nn.Dropout)]
    ps = [m.p for m in drops]
    for m in drops:
        m.p = 0.0
    model.set_backend("custom")
    model.zero_grad(set_to_none=True)
    out = model(batch)
    loss = model.loss(out, batch)["loss"] + out["confidence"].mean()
    loss.backward()
    grads = {n: p.grad.clone() for n, p in model.named_parameters() if p.grad is not None}
    for m, p in zip(drops, ps):
        m.p = p
    model.load_state_dict(state)  # undo the running-statistics update
    model.zero_grad(set_to_none=True)
    return loss.detach(), grads


def _rel(a: torch.Tensor, b: torch.Tensor) -> float:
    return ((a.double() - b.double()).abs().max() / b.double().abs().max().clamp_min(1e-12)).item()


def main(argv) -> int:
    mode, path = argv[1], argv[2]
    torch.set_num_threads(2)
    cfg = ModelConfig()
    batch = make_batch(1, cfg, "cpu", seed=0)
    batch2 = make_batch(2, cfg, "cpu", seed=1)
    if mode == "save":
        torch.manual_seed(0)
        model = build_model(cfg, "custom")
        _randomise(model)
        loss, grads = _train_grads(model, batch2)
        torch.save({"state_dict": model.state_dict(), "batch": batch, "batch2": batch2,
                    "outputs": _eval_outputs(model, batch), "loss": loss, "grads": grads}, path)
        print(f"saved {path}: {len(model.state_dict())} state_dict entries, {len(grads)} gradients")
        return 0
    # weights_only=True explicitly, never torch's default: TORCH_FORCE_NO_WEIGHTS_ONLY_LOAD=1 would
    # otherwise turn this into a full pickle load that can run code from the file.
    gold = torch.load(path, map_location="cpu", weights_only=True)
    model = build_model(cfg, "custom")
    model.load_state_dict(gold["state_dict"], strict=True)  # raises on any renamed / reshaped entry
    for k in ("batch", "batch2"):
        assert all(torch.equal(gold[k][n], v) for n, v in (batch if k == "batch" else batch2).items()), k
    worst = 0.0
    outs = _eval_outputs(model, gold["batch"])
    for name in BACKENDS:
        for k, ref in gold["outputs"][name].items():
            r = _rel(outs[name][k], ref)
            worst = max(worst, r)
            print(f"eval {name:9s} {k:15s} max rel err {r:.2e}")
    ok = worst <= 1e-5
    loss, grads = _train_grads(model, gold["batch2"])
    rl = _rel(loss, gold["loss"])
    assert set(grads) == set(gold["grads"]), set(grads) ^ set(gold["grads"])
    # Relative to each gradient's size, floored at 1e-3 of the largest one: a bias feeding a
    # BatchNorm has a gradient that is zero in exact arithmetic (rounding noise, ~1e-9).
    floor = 1e-3 * max(g.abs().max().item() for g in gold["grads"].values())
    rg, worst_name = max(((grads[n].double() - g.double()).abs().max().item() / max(g.abs().max().item(), floor), n)
                         for n, g in gold["grads"].items())
    print(f"train loss rel err {rl:.2e}; worst gradient rel err over {len(grads)} params {rg:.2e} ({worst_name})")
    ok = ok and rl <= 1e-5 and rg <= 1e-4
    print("GOLDEN OK: strict load, outputs and gradients match" if ok else "GOLDEN MISMATCH")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main(sys.argv))
