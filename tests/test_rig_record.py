"""The per-clip rig record of a synthetic set reaches the baselines that need it."""
import json

import numpy as np
import pytest

from fourdrvo.baselines import make_baseline
from fourdrvo.data.sources import open_vod_source
from fourdrvo.data.synthetic import SynthConfig, generate_dataset
from fourdrvo.data.vod import VodFormatError, VodReader
from fourdrvo.eval.pipeline import BaselinePredictor


@pytest.fixture(scope="module")
def two_rigs(tmp_path_factory):
    root = tmp_path_factory.mktemp("rig") / "data"
    generate_dataset(str(root), SynthConfig(n_clips=2, n_frames=4, seed=3, image_size=(64, 40), lidar_points=0),
                     progress=False)
    return root


def test_reader_returns_each_clips_rig_and_the_source_passes_it_on(two_rigs):
    reader = VodReader(str(two_rigs))
    rigs = {c: reader.rig(c) for c in reader.sequences()}
    arms = [r["lever_arm"] for r in rigs.values()]
    assert len(set(arms)) == 2 and all(0.0 <= a <= 4.0 for a in arms)  # randomised per clip
    seqs = list(open_vod_source(str(two_rigs), sorted(rigs), images=False))
    assert [s.meta["rig"]["lever_arm"] for s in seqs] == [rigs[c]["lever_arm"] for c in sorted(rigs)]


def test_doppler_ackermann_takes_the_clips_lever_arm(two_rigs):
    (seq,) = list(open_vod_source(str(two_rigs), [sorted(VodReader(str(two_rigs)).sequences())[0]], images=False))
    pred = BaselinePredictor(make_baseline("doppler-ackermann"))
    pred.reset()
    pred.predict(seq, 0, np.eye(4))
    assert pred.baseline._lever_arm == pytest.approx(seq.meta["rig"]["lever_arm"])
    pred.reset()
    pred.predict(type(seq)(**{**seq.__dict__, "meta": {}}), 0, np.eye(4))  # no rig: the default again
    assert pred.baseline._lever_arm == pred.baseline.lever_arm


def test_a_broken_rig_record_names_its_file(two_rigs, tmp_path):
    reader = VodReader(str(two_rigs))
    clip = reader.sequences()[0]
    path = two_rigs / "clips" / f"{clip}.rig.json"
    saved = path.read_text()
    try:
        path.write_text("[1, 2]")
        with pytest.raises(VodFormatError, match=r"rig\.json: a rig record must be a JSON object"):
            reader.rig(clip)
        path.write_bytes(b"\xff\x00")
        with pytest.raises(VodFormatError, match=r"rig\.json: not a readable rig record"):
            reader.rig(clip)
    finally:
        path.write_text(saved)
    assert json.loads(saved)["lever_arm"] == reader.rig(clip)["lever_arm"]
