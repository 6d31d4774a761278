"""Training and inference give the network the same input for the same frame: the frame-pair
dataset (``fourdrvo.data.pairs``) and the predictor on the evaluation frame source
(``fourdrvo.inference`` on ``fourdrvo.data.sources``) both go through ``fourdrvo.data.preprocess``."""
import numpy as np
import pytest
import torch

from fourdrvo.data.pairs import RadarPairDataset
from fourdrvo.data.preprocess import image_tensor, sample_points, scale_intrinsics
from fourdrvo.data.sources import open_vod_source
from fourdrvo.data.synthetic.generate import SynthConfig, generate_dataset
from fourdrvo.inference import Predictor
from fourdrvo.model import ModelConfig, build_model

SOURCE_WH = (320, 200)   # the clip's images; the network's input below is smaller, so both paths resize
NET_HW = (100, 160)
SEED = 3


@pytest.fixture(scope="module")
def clip(tmp_path_factory):
    root = tmp_path_factory.mktemp("pre")
    generate_dataset(str(root), SynthConfig(n_clips=1, n_frames=4, seed=5, image_size=SOURCE_WH, lidar_points=0),
                     progress=False)
    seq = next(open_vod_source(str(root), ["synth_000"]))
    return str(root), seq


def _predictor(num_points: int, seed) -> Predictor:
    model = build_model(ModelConfig(num_points=num_points, image_size=NET_HW), "reference")
    return Predictor(model, "cpu", seed=seed, fold_bn=False, cuda_graph=False)


# N below the points a synthetic frame keeps (sampling without replacement) and above (duplicates)
@pytest.mark.parametrize("num_points", [32, 2048])
def test_dataset_and_predictor_make_the_same_network_input(clip, num_points):
    root, seq = clip
    H, W = NET_HW
    ds = RadarPairDataset(root, sequences=["synth_000"], num_points=num_points, image=True, image_size=(W, H),
                          train=False, augment=False, seed=SEED)
    for index in range(len(ds)):
        sample = ds[index]
        # The dataset draws frame k's points first from default_rng([seed, index]); a predictor with
        # that seed draws the same choice.
        frame_k = _predictor(num_points, [SEED, index])._seq_frame(seq, index)
        frame_k1 = _predictor(num_points, [SEED, index])._seq_frame(seq, index + 1)
        assert sample["pc1"].dtype == frame_k["pc"].dtype == torch.float32
        assert torch.equal(sample["pc1"], frame_k["pc"])
        assert sample["img1"].shape == frame_k["img"].shape == (3, H, W)
        assert torch.equal(sample["img1"], frame_k["img"])
        assert torch.equal(sample["img2"], frame_k1["img"])
        assert torch.equal(sample["K"], frame_k["K"])
        assert torch.equal(sample["T_cam_radar"], frame_k["T_cam_radar"])
        # pc2 comes from the same filtered frame: the same rows, drawn in another order
        rows2 = {tuple(r) for r in sample["pc2"].numpy().tolist()}
        assert rows2 <= {tuple(r) for r in np.asarray(seq.frames[index + 1], np.float32).tolist()}


def test_dataset_uint8_images_are_the_float_ones_before_the_division(clip):
    root, _ = clip
    H, W = NET_HW
    kw = dict(sequences=["synth_000"], num_points=32, image=True, image_size=(W, H), train=False, seed=SEED)
    a, b = RadarPairDataset(root, **kw)[1], RadarPairDataset(root, image_uint8=True, **kw)[1]
    assert b["img1"].dtype == torch.uint8
    assert torch.equal(b["img1"].float().div_(255.0), a["img1"])


def test_image_layouts_and_dtypes_agree(clip):
    _, seq = clip
    img = seq.images[0]
    H, W = NET_HW
    ref = image_tensor(img, (W, H))
    chw_float = torch.from_numpy(img.transpose(2, 0, 1).astype(np.float32) / 255.0)
    # a float image is resized as float: the same picture up to the uint8 rounding of the resize
    torch.testing.assert_close(image_tensor(chw_float, (W, H)), ref, atol=1.0 / 255 + 1e-6, rtol=0)
    assert torch.equal(image_tensor(img, SOURCE_WH), torch.from_numpy(img.transpose(2, 0, 1)).float() / 255.0)
    with pytest.raises(ValueError, match="image: expected"):
        image_tensor(np.zeros((4, 5, 6), np.uint8), (W, H))


def test_sampling_keeps_the_scan_order_and_every_point_when_there_are_fewer_than_n():
    pts = np.arange(10, dtype=np.float32).reshape(5, 2)
    out = sample_points(pts, 12, np.random.default_rng(0))
    assert out.shape == (12, 2)
    np.testing.assert_array_equal(out[:5], pts)      # every point, in scan order, then duplicates
    assert {tuple(r) for r in out[5:].tolist()} <= {tuple(r) for r in pts.tolist()}
    many = np.arange(30, dtype=np.float32).reshape(15, 2)
    few = sample_points(many, 6, np.random.default_rng(0))
    rows = [int(r[0]) // 2 for r in few]
    assert len(set(rows)) == 6 and rows == sorted(rows)   # distinct points, in scan order
    with pytest.raises(ValueError, match="points: no point"):
        sample_points(np.zeros((0, 5), np.float32), 4, np.random.default_rng(0))


def test_intrinsics_scale_with_the_image():
    K = np.array([[100.0, 0, 50], [0, 80.0, 40], [0, 0, 1]])
    Ks = scale_intrinsics(K, (100, 80), (50, 20))
    np.testing.assert_allclose(Ks.numpy(), [[50, 0, 25], [0, 20, 10], [0, 0, 1]])
    assert Ks.dtype == torch.float32


def test_time_reversed_negates_v_r_only_and_copies():
    from fourdrvo.data.preprocess import FEATURE_NAMES, time_reversed

    pts = np.arange(30, dtype=np.float32).reshape(6, 5) - 10
    for x in (pts, torch.from_numpy(pts.copy()), pts[None]):
        r = time_reversed(x)
        assert type(r) is type(x) and r is not x
        r_np, x_np = np.asarray(r), np.asarray(x)
        v = FEATURE_NAMES.index("v_r")
        np.testing.assert_array_equal(r_np[..., v], -x_np[..., v])
        np.testing.assert_array_equal(np.delete(r_np, v, -1), np.delete(x_np, v, -1))
    np.testing.assert_array_equal(pts, np.arange(30, dtype=np.float32).reshape(6, 5) - 10)  # input untouched
