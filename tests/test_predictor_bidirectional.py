"""``Predictor(bidirectional=True)``: each pair's pose is the midpoint of the forward estimate and the
inverted estimate of the time-reversed pair (frame k+1 first, v_r negated), on CPU and from the
CUDA graph; ``fourdrvo eval --bidirectional`` reports it as ``4drvo-net-bi``."""
import json

import numpy as np
import pytest

from fourdrvo.cli import main
from fourdrvo.geometry import invert_pose, make_pose, pose_from_euler_t, so3_exp
from fourdrvo.inference import Predictor
from fourdrvo.inference.predictor import pose_midpoint
from fourdrvo.model import get_backend
from helpers import skip_without_cuda
from test_fold import _frames, make_model

pytestmark = pytest.mark.usefixtures("one_thread")


def _time_reversed(frame):
    out = dict(frame)
    pts = np.array(frame["points"], copy=True)
    pts[:, 3] = -pts[:, 3]
    out["points"] = pts
    return out


def test_pose_midpoint_halves_the_rotation_and_averages_the_translation():
    a = make_pose(so3_exp(np.array([0.0, 0.0, np.deg2rad(2.0)])), np.array([1.0, 0.2, 0.0]))
    b = make_pose(so3_exp(np.array([0.0, 0.0, np.deg2rad(3.0)])), np.array([1.4, 0.0, 0.1]))
    m = pose_midpoint(a, b)
    np.testing.assert_allclose(m[:3, :3], so3_exp(np.array([0.0, 0.0, np.deg2rad(2.5)])), atol=1e-12)
    np.testing.assert_allclose(m[:3, 3], [1.2, 0.1, 0.05], atol=1e-12)
    T = pose_from_euler_t(np.deg2rad([1.0, -2.0, 30.0]), np.array([0.5, -0.3, 0.2]))
    np.testing.assert_allclose(pose_midpoint(T, T), T, atol=1e-12)
    np.testing.assert_allclose(pose_midpoint(a, b), pose_midpoint(b, a), atol=1e-12)


def _check_bidirectional(model, device):
    frames = _frames(model.cfg, 3, seed=21)
    plain = Predictor(model, device)
    bi = Predictor(model, device, bidirectional=True)
    assert (plain.name, bi.name) == ("4drvo-net", "4drvo-net-bi")
    for a in range(2):
        fwd, conf = plain.predict_pair(frames[a], frames[a + 1])
        back, _ = plain.predict_pair(_time_reversed(frames[a + 1]), _time_reversed(frames[a]))
        T, conf_bi = bi.predict_pair(frames[a], frames[a + 1])
        np.testing.assert_allclose(T, pose_midpoint(fwd, invert_pose(back)), atol=1e-5)
        np.testing.assert_allclose(conf_bi, conf, atol=1e-6)       # the forward pass's confidences
        assert not np.allclose(T, fwd, atol=1e-6)                    # the reversed pass did count


def test_bidirectional_predictor_is_the_midpoint_of_forward_and_reversed_pair():
    _check_bidirectional(make_model(seed=6), "cpu")


@pytest.mark.cuda
def test_cuda_bidirectional_predictor_from_the_graph_equals_the_eager_midpoint(full_fp32):
    """The graph's output buffers are reused by the reversed replay: the forward result must be
    copied out first."""
    skip_without_cuda()
    _check_bidirectional(make_model(backend=get_backend("custom", fallback="reference"), seed=7), "cuda")


def test_eval_cli_bidirectional_names_its_method_and_refuses_another_loader(tmp_path, capsys):
    from fourdrvo.data.synthetic.generate import SynthConfig, generate_dataset
    from fourdrvo.model.checkpoint import save_checkpoint
    from fourdrvo.model.config import ModelConfig
    from fourdrvo.model.net import build_model

    data = tmp_path / "syn"
    generate_dataset(str(data), SynthConfig(n_clips=1, n_frames=5, seed=3, image_size=(320, 200)), progress=False)
    cfg = ModelConfig.from_dict({**ModelConfig().to_dict(), "num_points": 64, "fusion": "none",
                                 "point_channels": [16, 16, 24, 32], "k_group": 8, "dropout": 0.0})
    ckpt = tmp_path / "m.safetensors"
    save_checkpoint(build_model(cfg), str(ckpt))
    out = tmp_path / "ev"
    assert main(["eval", "--data", str(data), "--checkpoint", str(ckpt), "--out", str(out), "--no-progress",
                 "--no-plots", "--device", "cpu", "--refine", "both", "--bidirectional"]) == 0
    table = json.loads((out / "latest" / "table.json").read_text())
    assert set(table["methods"]) == {"4drvo-net-bi", "4drvo-net-bi+map"}
    assert table["reference"]["bidirectional"] is True
    capsys.readouterr()
    assert main(["eval", "--data", str(data), "--checkpoint", str(ckpt), "--out", str(out), "--bidirectional",
                 "--loader", "fourdrvo.inference.predictor:load_predictor_x"]) == 2
    err = capsys.readouterr().err.strip()
    assert "--bidirectional: works with the default loader only" in err and "\n" not in err
