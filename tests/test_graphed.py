"""CUDA-graph replay in the ``Predictor`` (``fourdrvo.inference.graphed.GraphedForward``): on CUDA the
predictor replays a captured forward whose results equal the eager forward pair after pair (new
inputs are copied in each time, outputs are not overwritten by the next pair), refuses batches the
graph was not captured for, and falls back to eager with a warning when capture fails. On the CPU
it is off, and asking for it is an error."""
import numpy as np
import pytest
import torch

from fourdrvo.inference import Predictor, load_predictor
from fourdrvo.model import get_backend
from fourdrvo.inference import predictor as predictor_mod
from fourdrvo.inference.graphed import GraphedForward
from helpers import skip_without_cuda
from test_fold import WEIGHTS, _frames, batch_for, make_model

pytestmark = pytest.mark.usefixtures("one_thread")


def test_cpu_predictor_has_no_graph_and_refuses_one():
    model = make_model(seed=1)
    assert Predictor(model).cuda_graph is False
    with pytest.raises(ValueError, match="cuda_graph=True needs a CUDA device"):
        Predictor(model, cuda_graph=True)


def test_graphed_forward_refuses_cpu_and_training_models():
    model = make_model(seed=2)
    with pytest.raises(ValueError, match="one CUDA device"):
        GraphedForward(model, batch_for(model.cfg))
    with pytest.raises(ValueError, match="eval mode"):
        GraphedForward(model.train(), batch_for(model.cfg))


def test_capture_failure_falls_back_to_eager_with_a_warning(monkeypatch):
    """The predictor's fallback logic (the capture itself needs a GPU: the failure is simulated)."""
    model = make_model(seed=3)
    frames = _frames(model.cfg, 2)
    T_eager, _ = Predictor(model).predict_pair(*frames)

    def broken(*args, **kwargs):
        raise RuntimeError("operation not permitted when stream is capturing")

    monkeypatch.setattr(predictor_mod, "GraphedForward", broken)
    pred = Predictor(model)
    pred.cuda_graph = True  # as on CUDA with the default cuda_graph=None
    with pytest.warns(RuntimeWarning, match="CUDA-graph capture failed.*eager"):
        T, _ = pred.predict_pair(*frames)
    assert pred.cuda_graph is False and np.array_equal(T, T_eager)
    pred._graph_required = True  # cuda_graph=True: the failure is the caller's error
    pred.cuda_graph = True
    with pytest.raises(RuntimeError, match="stream is capturing"):
        pred.predict_pair(*frames)


# ------------------------------------------------------------------------------------------------
# CUDA (run on the GPU machine; skipped where no GPU is visible)
# ------------------------------------------------------------------------------------------------
@pytest.mark.cuda
@pytest.mark.parametrize("fold_bn", [True, False])
def test_cuda_predictor_graph_equals_eager_pair_after_pair(fold_bn, full_fp32):
    skip_without_cuda()
    model = make_model(backend=get_backend("custom", fallback="reference"), seed=4)
    graphed = Predictor(model, "cuda", fold_bn=fold_bn)
    eager = Predictor(model, "cuda", fold_bn=fold_bn, cuda_graph=False)
    assert graphed.cuda_graph and not eager.cuda_graph
    frames = _frames(model.cfg, 4, seed=11)
    results = []
    for a in range(3):  # a new pair each time: the inputs must be copied into the graph
        T_g, c_g = graphed.predict_pair(frames[a], frames[a + 1])
        T_e, c_e = eager.predict_pair(frames[a], frames[a + 1])
        assert np.abs(T_g - T_e).max() <= 1e-5 and np.abs(c_g - c_e).max() <= 1e-5 * max(1.0, np.abs(c_e).max())
        results.append(T_g)
    assert graphed._graphed is not None
    assert not np.allclose(results[0], results[1])  # different pairs, different poses
    np.testing.assert_allclose(graphed.run_sequence(frames), eager.run_sequence(frames), rtol=0, atol=1e-5)


@pytest.mark.cuda
def test_cuda_graphed_outputs_are_not_overwritten_and_bad_batches_refused(full_fp32):
    skip_without_cuda()
    model = make_model(backend=get_backend("custom", fallback="reference"), seed=5).cuda()
    b1, b2 = batch_for(model.cfg, B=1, seed=1, device="cuda"), batch_for(model.cfg, B=1, seed=2, device="cuda")
    g = GraphedForward(model, b1)
    out1 = g(b1)
    first = out1["T"].clone()
    out2 = g(b2)
    assert torch.equal(out1["T"], first) and not torch.equal(out2["T"], first)
    with torch.inference_mode():
        ref2 = model(b2)
    torch.testing.assert_close(out2["T"], ref2["T"], rtol=1e-4, atol=1e-5)
    with pytest.raises(ValueError, match=r"batch\['pc1'\] is \(2, "):
        g({**b1, "pc1": batch_for(model.cfg, B=2, device="cuda")["pc1"]})
    with pytest.raises(ValueError, match=r"batch\['img1'\].*torch.float64"):
        g({**b1, "img1": b1["img1"].double()})
    with pytest.raises(ValueError, match="batch keys"):
        g({k: v for k, v in b1.items() if k != "K"})


@pytest.mark.cuda
def test_cuda_bundled_predictor_graph_equals_eager(full_fp32):
    skip_without_cuda()
    graphed, eager = load_predictor(WEIGHTS, "cuda"), load_predictor(WEIGHTS, "cuda", cuda_graph=False)
    frames = _frames(eager.cfg, 3, seed=13)
    np.testing.assert_allclose(graphed.run_sequence(frames), eager.run_sequence(frames), rtol=0, atol=1e-5)
    assert graphed._graphed is not None
