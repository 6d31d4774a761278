"""The VoD layout as an evaluation frame source (fourdrvo eval / baselines --data vod:DIR)."""
import numpy as np
import pytest

from fourdrvo import geometry as G
from fourdrvo.data.synthetic.generate import SynthConfig, generate_dataset
from fourdrvo.data.sources import open_frame_source, open_vod_source


@pytest.fixture(scope="module")
def clip_dir(tmp_path_factory):
    out = tmp_path_factory.mktemp("syn")
    truth = generate_dataset(str(out), SynthConfig(n_clips=1, n_frames=6, seed=11, image_size=(320, 200)),
                             progress=False)
    return str(out), truth


def test_sequences_match_the_generator(clip_dir):
    root, truth = clip_dir
    seqs = list(open_frame_source(f"vod:{root}"))
    assert len(seqs) == 1
    seq = seqs[0].validate()
    assert len(seq.frames) == 6 and seq.gt_rel.shape == (5, 4, 4)
    T = truth[0].T_odom_radar
    expected = np.stack([G.invert_pose(T[k]) @ T[k + 1] for k in range(5)])
    np.testing.assert_allclose(seq.gt_rel, expected, atol=1e-6)
    for f in seq.frames:
        assert f.ndim == 2 and f.shape[1] == 5 and len(f) > 50
        assert np.all(np.abs(f[:, 2]) <= 3.0)
    img = seq.images[2]
    assert img.shape == (200, 320, 3) and img.dtype == np.uint8
    assert seq.K.shape[0] == 3 and seq.T_cam_radar.shape == (4, 4)


def test_unknown_sequence_is_an_error(clip_dir):
    root, _ = clip_dir
    with pytest.raises(Exception, match="delft_99|not"):
        list(open_vod_source(root, ["delft_99"]))


def test_baselines_run_end_to_end_on_a_generated_clip(tmp_path):
    from fourdrvo.cli import main

    data = tmp_path / "syn"
    generate_dataset(str(data), SynthConfig(n_clips=1, n_frames=12, seed=21, image_size=(320, 200)), progress=False)
    out = tmp_path / "bl"
    assert main(["baselines", "--data", f"vod:{data}", "--out", str(out), "--no-progress", "--no-plots"]) == 0
    table = (out / "latest" / "table.md").read_text()
    for method in ("icp-po2po", "icp-po2pl", "gicp", "kiss-icp", "doppler"):
        assert method in table
    for method in ("gicp", "kiss-icp"):
        P = np.loadtxt(out / "latest" / "trajectories" / "synth_000" / f"{method}.kitti").reshape(-1, 3, 4)
        assert len(P) == 12 and np.isfinite(P).all()


def test_synthetic_clips_are_selected_by_their_own_names(clip_dir):
    root, _ = clip_dir
    seqs = list(open_vod_source(root, ["synth_000"]))
    assert [s.name for s in seqs] == ["synth_000"]


def test_a_bare_vod_folder_is_detected_everywhere(clip_dir, tmp_path):
    from fourdrvo.cli.train import training_data_root
    from fourdrvo.data.sources import detect_format, parse_data_spec, write_npz_clip

    root, _ = clip_dir
    assert detect_format(root) == "vod" and parse_data_spec(root) == ("vod", root)
    bare, = open_frame_source(root)
    tagged, = open_frame_source(f"vod:{root}")
    np.testing.assert_array_equal(bare.gt_rel, tagged.gt_rel)
    assert training_data_root(root) == root and training_data_root(f"vod:{root}") == root
    write_npz_clip(tmp_path / "clips" / "s.npz", bare)
    assert parse_data_spec(str(tmp_path / "clips")) == ("npz", str(tmp_path / "clips"))
    with pytest.raises(ValueError, match="training reads the View-of-Delft layout"):
        training_data_root(str(tmp_path / "clips"))
