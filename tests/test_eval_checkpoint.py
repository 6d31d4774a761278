"""fourdrvo eval in model mode: a checkpoint evaluated on a VoD-format (synthetic) clip."""
import json
import os

import numpy as np

from fourdrvo.cli import main
from fourdrvo.data.synthetic.generate import SynthConfig, generate_dataset
from fourdrvo.model.checkpoint import save_checkpoint
from fourdrvo.model.config import ModelConfig
from fourdrvo.model.net import build_model


def test_eval_checkpoint_end_to_end(tmp_path):
    data = tmp_path / "syn"
    generate_dataset(str(data), SynthConfig(n_clips=1, n_frames=6, seed=2, image_size=(320, 200)), progress=False)
    cfg = ModelConfig.from_dict({**ModelConfig().to_dict(), "num_points": 64, "image_size": [96, 160],
                                 "point_channels": [16, 16, 24, 32], "image_channels": [8, 16, 16, 24],
                                 "fusion_channels": 16, "k_group": 8, "dropout": 0.0})
    ckpt = tmp_path / "m.safetensors"
    save_checkpoint(build_model(cfg), str(ckpt))
    out = tmp_path / "ev"
    assert main(["eval", "--data", str(data), "--checkpoint", str(ckpt), "--out", str(out), "--no-progress",
                 "--device", "cpu", "--refine", "both"]) == 0
    run = out / "latest"
    table = json.loads((run / "table.json").read_text())
    assert set(table["methods"]) == {"4drvo-net", "4drvo-net+map"}
    assert table["reference"]["refine"] == "both"
    traj = [p for p in (run / "trajectories").rglob("*.kitti")]
    assert traj, "no KITTI trajectories written"
    P = np.loadtxt(traj[0]).reshape(-1, 3, 4)
    assert len(P) == 6 and np.isfinite(P).all()
    assert any(name.startswith("confidence_") for name in os.listdir(run / "plots"))
