"""The synthetic camera's renderer: surfaces are painted into the frame (the textured planes are
copied in place into the image), and rendering has no side effects on the renderer's geometry."""
import cv2
import numpy as np

from fourdrvo.data.synthetic import ClipSimulator, SynthConfig
from fourdrvo.geometry import invert_pose


def _sim():
    return ClipSimulator(SynthConfig(n_clips=1, n_frames=6, seed=4, image_size=(320, 200), lidar_points=0), 0)


def test_ground_and_objects_cover_the_sky_below_the_horizon():
    sim = _sim()
    r = sim.renderer
    T = sim.T_odom_radar[0] @ invert_pose(sim.T_cam_radar)
    img = r.render(T, float(sim.traj.times[0]))
    sky = cv2.convertScaleAbs(r.sky, alpha=r.exposure) if r.exposure != 1.0 else r.sky
    H = img.shape[0]
    below = (img[int(0.7 * H):] == sky[int(0.7 * H):]).all(axis=2)
    assert below.mean() < 0.02, below.mean()          # the textured ground was drawn there
    assert (img != sky).any(axis=2).mean() > 0.4      # and facades / objects above it


def test_rendering_is_repeatable_and_leaves_the_geometry_untouched():
    sim = _sim()
    r = sim.renderer
    tables = [a.copy() for a in r._static_faces] + [r._wall_quads.copy()]
    frames = []
    for k in (0, 3, 0):
        T = sim.T_odom_radar[k] @ invert_pose(sim.T_cam_radar)
        frames.append(r.render(T, float(sim.traj.times[k])))
    assert np.array_equal(frames[0], frames[2])
    assert not np.array_equal(frames[0], frames[1])
    for a, b in zip(tables, list(r._static_faces) + [r._wall_quads]):
        assert np.array_equal(a, b)
