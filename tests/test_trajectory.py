"""Trajectory I/O (KITTI, TUM) round trips, accumulation, and bad input."""
from __future__ import annotations

import os

import numpy as np
import pytest

from fourdrvo import io as TR
from fourdrvo.geometry import absolute_to_relative, relative_to_absolute
from fourdrvo.geometry import euler_to_matrix, make_pose


def random_trajectory(n=50, seed=0):
    rng = np.random.default_rng(seed)
    rel = make_pose(euler_to_matrix(rng.normal(0, 0.05, (n - 1, 3))), rng.normal(0, 1.0, (n - 1, 3)) / 3)
    return relative_to_absolute(rel)


def test_kitti_round_trip_is_bit_exact(tmp_path):
    P = random_trajectory()
    p = TR.write_kitti(tmp_path / "sub" / "a.txt", P)
    Q = TR.read_kitti(p)
    assert Q.dtype == np.float64 and Q.shape == P.shape
    assert np.array_equal(Q, P)                      # %.17g round-trips float64 exactly
    lines = p.read_text().splitlines()
    assert len(lines) == len(P) and all(len(l.split()) == 12 for l in lines)


def test_tum_round_trip(tmp_path):
    P = random_trajectory(seed=3)
    ts = 1_700_000_000.0 + np.arange(len(P)) * 0.1   # absolute (Unix) stamps keep ns precision
    p = TR.write_tum(tmp_path / "a.tum", P, timestamps=ts)
    ts2, Q = TR.read_tum(p)
    assert np.array_equal(Q[:, :3, 3], P[:, :3, 3])
    assert np.abs(Q[:, :3, :3] - P[:, :3, :3]).max() < 1e-14
    assert np.abs(ts2 - ts).max() < 2e-9
    first = p.read_text().splitlines()[1].split()
    assert len(first) == 8
    # default stamps: k * dt
    ts3, _ = TR.read_tum(TR.write_tum(tmp_path / "b.tum", P, dt=0.1))
    assert ts3 == pytest.approx(np.arange(len(P)) * 0.1, abs=1e-12)


def test_read_trajectory_sniffs_format(tmp_path):
    P = random_trajectory(10)
    TR.write_kitti(tmp_path / "k.txt", P)
    TR.write_tum(tmp_path / "t.txt", P)
    assert TR.sniff_format(tmp_path / "k.txt") == "kitti"
    assert TR.sniff_format(tmp_path / "t.txt") == "tum"
    assert np.allclose(TR.read_trajectory(tmp_path / "t.txt"), P, atol=1e-13)
    assert np.array_equal(TR.read_trajectory(tmp_path / "k.txt"), P)


def test_relative_absolute_round_trip():
    P = random_trajectory(30, seed=5)
    rel = absolute_to_relative(P)
    assert rel.shape == (29, 4, 4)
    assert np.allclose(relative_to_absolute(rel), P, atol=1e-12)
    # P_{k+1} = P_k @ T_{k<-k+1}: a single forward step of 1 m after a 90 deg left turn goes to +y
    turn = make_pose(euler_to_matrix(np.array([0, 0, np.pi / 2])), np.zeros(3))
    fwd = make_pose(np.eye(3), np.array([1.0, 0, 0]))
    Q = relative_to_absolute(np.stack([turn, fwd]))
    assert Q[2, :3, 3] == pytest.approx([0, 1, 0], abs=1e-12)
    # one frame: empty relative list
    assert relative_to_absolute(np.zeros((0, 4, 4))).shape == (1, 4, 4)


def test_accumulation_orthonormalises_relative_rotations():
    rel = np.stack([make_pose(euler_to_matrix(np.array([0, 0, 0.01])) * 1.001, np.array([0.5, 0, 0]))] * 500)
    P = relative_to_absolute(rel)
    R = P[-1, :3, :3]
    assert np.abs(R.T @ R - np.eye(3)).max() < 1e-12


def test_atomic_write_leaves_no_temp_files(tmp_path):
    TR.write_kitti(tmp_path / "a.txt", random_trajectory(5))
    TR.write_kitti(tmp_path / "a.txt", random_trajectory(6))   # overwrite in place
    assert sorted(os.listdir(tmp_path)) == ["a.txt"]
    assert len(TR.read_kitti(tmp_path / "a.txt")) == 6


def test_bad_files(tmp_path):
    (tmp_path / "short.txt").write_text("1 0 0 0 0 1 0 0 0 0 1\n")
    with pytest.raises(ValueError, match=r"short.txt:1: expected 12 numbers"):
        TR.read_kitti(tmp_path / "short.txt")
    (tmp_path / "empty.txt").write_text("\n\n")
    with pytest.raises(ValueError, match="empty trajectory"):
        TR.read_kitti(tmp_path / "empty.txt")
    (tmp_path / "nan.txt").write_text("1 0 0 nan 0 1 0 0 0 0 1 0\n")
    with pytest.raises(ValueError, match="NaN"):
        TR.read_kitti(tmp_path / "nan.txt")
    (tmp_path / "t.txt").write_text("# c\n0.0 1 2 3 0 0 0\n")
    with pytest.raises(ValueError, match=r"t.txt:2: expected 8 fields"):
        TR.read_tum(tmp_path / "t.txt")
    (tmp_path / "x.txt").write_text("1 2 3\n")
    with pytest.raises(ValueError, match="cannot tell the format"):
        TR.read_trajectory(tmp_path / "x.txt")


def test_bad_arrays():
    with pytest.raises(ValueError, match="poses: empty"):
        TR.format_kitti(np.zeros((0, 4, 4)))
    bad = random_trajectory(5)
    bad[2, 1, 1] = np.inf
    with pytest.raises(ValueError, match=r"poses: 1 pose\(s\) contain NaN/Inf, first at index 2"):
        TR.format_tum(bad)
    with pytest.raises(ValueError, match="timestamps"):
        TR.format_tum(random_trajectory(5), timestamps=np.zeros(4))
    with pytest.raises(ValueError, match="rel:"):
        relative_to_absolute(np.zeros((3, 3, 3)))
