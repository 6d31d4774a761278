"""The demo cache's manifest: every kind of corruption is detected (regenerated, or an error
naming a file the cache did not write); files it did not write are never touched."""
import dataclasses
import json
import os
import shutil

import pytest

import fourdrvo.data.synthetic.generate as G
from fourdrvo.cli import demo

REAL = G.generate_dataset


@pytest.fixture
def small_gen(monkeypatch):
    """The demo's generator at a tiny image size (the manifest logic is size-independent); counts calls."""
    calls = []

    def gen(out, cfg, **kw):
        calls.append(out)
        kw["workers"] = 0
        return REAL(out, dataclasses.replace(cfg, image_size=(64, 40)), **kw)

    monkeypatch.setattr(G, "generate_dataset", gen)
    return calls


@pytest.fixture(scope="module")
def pristine(tmp_path_factory):
    mp = pytest.MonkeyPatch()
    calls = []

    def gen(out, cfg, **kw):
        calls.append(out)
        kw["workers"] = 0
        return REAL(out, dataclasses.replace(cfg, image_size=(64, 40)), **kw)

    mp.setattr(G, "generate_dataset", gen)
    root = str(tmp_path_factory.mktemp("demo") / "clip")
    demo.ensure_clip(root, 20, 7, False)
    mp.undo()
    return root


def _find(root, part, ext, index=0):
    hits = sorted(os.path.join(d, n) for d, _, ns in os.walk(root) for n in ns
                  if d.replace(os.sep, "/").endswith(part) and n.endswith(ext))
    return hits[index]


def overwrite_scan(root):
    a, b = _find(root, "radar/training/velodyne", ".bin", 0), _find(root, "radar/training/velodyne", ".bin", 3)
    shutil.copyfile(b, a)


def delete_pose(root):
    os.remove(_find(root, "radar/training/pose", ".json", 5))


def shift_pose(root):
    p = _find(root, "radar/training/pose", ".json", 5)
    text = open(p).read()
    open(p, "w").write(text.replace("1", "2", 1))


def truncate_image(root):
    p = _find(root, "radar/training/image_2", ".jpg", 4)
    data = open(p, "rb").read()
    open(p, "wb").write(data[: len(data) // 2])


def shorten_clip(root):
    p = _find(root, "clips", ".txt")
    lines = open(p).read().splitlines()
    open(p, "w").write("\n".join(lines[:-3]) + "\n")


def empty_calib(root):
    open(_find(root, "radar/training/calib", ".txt", 2), "w").close()


def swap_images(root):
    a, b = _find(root, "radar/training/image_2", ".jpg", 1), _find(root, "radar/training/image_2", ".jpg", 2)
    tmp = a + ".x"
    os.rename(a, tmp)
    os.rename(b, a)
    os.rename(tmp, b)


def symlink_scan(root):
    a, b = _find(root, "radar/training/velodyne", ".bin", 0), _find(root, "radar/training/velodyne", ".bin", 1)
    os.remove(a)
    os.symlink(b, a)


def delete_split(root):
    os.remove(_find(root, "clips", ".json"))


def append_to_scan(root):
    with open(_find(root, "radar/training/velodyne", ".bin", 2), "ab") as f:
        f.write(b"\0" * 16)


REGENERATED = [overwrite_scan, delete_pose, shift_pose, truncate_image, shorten_clip, empty_calib, swap_images,
               symlink_scan, delete_split, append_to_scan]


def _snapshot(root):
    return {rel: open(os.path.join(root, rel), "rb").read() for rel in demo._files(root)}


@pytest.mark.parametrize("corrupt", REGENERATED, ids=lambda f: f.__name__)
def test_a_corrupt_cache_is_regenerated(pristine, tmp_path, small_gen, corrupt):
    root = str(tmp_path / "clip")
    shutil.copytree(pristine, root, symlinks=True)
    want = _snapshot(root)
    corrupt(root)
    assert demo.ensure_clip(root, 20, 7, False) == root
    assert len(small_gen) == 1  # detected: generated anew
    assert _snapshot(root) == want  # the generator is deterministic: the clip it made is back
    demo.ensure_clip(root, 20, 7, False)
    assert len(small_gen) == 1  # an intact cache is reused


def test_an_intact_cache_is_reused(pristine, tmp_path, small_gen):
    root = str(tmp_path / "clip")
    shutil.copytree(pristine, root, symlinks=True)
    demo.ensure_clip(root, 20, 7, False)
    assert small_gen == []


def test_a_file_the_cache_did_not_write_is_an_error_and_kept(pristine, tmp_path, small_gen):
    root = str(tmp_path / "clip")
    shutil.copytree(pristine, root, symlinks=True)
    extra = os.path.join(root, "clips", "mine.txt")
    open(extra, "w").write("keep me\n")
    with pytest.raises(ValueError, match=r"mine\.txt was not written by the demo cache"):
        demo.ensure_clip(root, 20, 7, False)
    assert open(extra).read() == "keep me\n" and small_gen == []


def test_a_folder_without_manifest_is_refused_and_kept(pristine, tmp_path, small_gen):
    root = str(tmp_path / "clip")
    shutil.copytree(pristine, root, symlinks=True)
    os.remove(os.path.join(root, demo.MANIFEST))
    before = _snapshot(root)
    with pytest.raises(ValueError, match="is not a demo clip cache"):
        demo.ensure_clip(root, 20, 7, False)
    assert _snapshot(root) == before and small_gen == []


def test_a_malformed_manifest_names_the_file(pristine, tmp_path, small_gen):
    root = str(tmp_path / "clip")
    shutil.copytree(pristine, root, symlinks=True)
    open(os.path.join(root, demo.MANIFEST), "w").write("{not json")
    with pytest.raises(ValueError, match=r"demo\.json: demo cache manifest is not valid JSON"):
        demo.ensure_clip(root, 20, 7, False)


def test_manifest_lists_every_file_with_size_and_hash(pristine):
    m = json.load(open(os.path.join(pristine, demo.MANIFEST)))
    assert sorted(m["files"]) == demo._files(pristine) and m["files"]
    for rel, v in m["files"].items():
        assert v["size"] == os.path.getsize(os.path.join(pristine, rel)) and len(v["sha256"]) == 64


def test_a_cache_of_the_version_before_manifests_is_regenerated(pristine, tmp_path, small_gen):
    root = str(tmp_path / "clip")
    shutil.copytree(pristine, root, symlinks=True)
    want = _snapshot(root)
    old = {"frames": 20, "seed": 7, "image_size": [640, 400], "clips": 1, "format": 1}
    open(os.path.join(root, demo.MANIFEST), "w").write(json.dumps(old))
    demo.ensure_clip(root, 20, 7, False)
    assert len(small_gen) == 1 and _snapshot(root) == want
    assert "files" in json.load(open(os.path.join(root, demo.MANIFEST)))
