"""Calibration of the synthetic radar against View-of-Delft: classical scan matching on the
held-out synthetic test set beside the published VoD numbers, per-scan statistics beside VoD's.

    python benchmarks/radar_realism.py [--testset configs/synthetic_testset.json] [--clips N]
        [--frames N] [--workers 2] [--json OUT.json] [--write DIR]

For every test clip (radar only, no images: the baselines read no images) the script simulates
the scans, crops them like the VoD frame source (camera field of view and |z| <= 3 m), runs
point-to-point ICP, point-to-plane ICP and GICP from ``fourdrvo.baselines`` with their default
settings (``make_baseline`` / ``run_baseline``; nothing here tunes them) and evaluates them with
``fourdrvo.eval.metrics.relative_errors`` (KITTI devkit procedure, 20-160 m, a start every 10 frames).
It prints per-clip tables with each clip's zero-motion floor, the means beside the published VoD
means of 4DRVO-Net's Table I (ICP-po2po 0.43 / 1.37, ICP-po2pl 0.76 / 1.93, GICP 0.38 / 0.51;
t_rel m/m, r_rel deg/m), the medians and the means without VoD's outlier sequence 19 beside VoD's,
per-frame errors (yaw, tilt, translation) and the per-scan statistics (points after the crop,
range percentiles before it, moving share, scan-to-scan nearest-neighbour distance under the true
pose, the share of 8-neighbour neighbourhoods flatter in height than in plan).
``--write DIR`` also writes the test set in the VoD layout (with images) for ``fourdrvo eval``.
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import time
from concurrent.futures import ProcessPoolExecutor

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import numpy as np  # noqa: E402

METHODS = ("icp-po2po", "icp-po2pl", "gicp")
#: 4DRVO-Net paper, Table I (View-of-Delft test sequences 03 04 09 17 19 22 24): mean t_rel (m/m), r_rel (deg/m)
PUBLISHED = {"icp-po2po": (0.43, 1.37), "icp-po2pl": (0.76, 1.93), "gicp": (0.38, 0.51)}
#: ... and per sequence (t_rel, r_rel), same table: one sequence (19) dominates the ICP means
VOD_SEQUENCES = ("03", "04", "09", "17", "19", "22", "24")
PUBLISHED_PER_SEQUENCE = {
    "icp-po2po": ((0.39, 1.00), (0.21, 1.14), (0.15, 0.72), (0.16, 0.53), (1.40, 4.70), (0.44, 0.76), (0.24, 0.77)),
    "icp-po2pl": ((0.42, 2.19), (0.37, 1.83), (0.50, 1.32), (0.23, 0.68), (3.04, 5.62), (0.42, 1.20), (0.35, 0.67)),
    "gicp": ((0.46, 0.68), (0.30, 0.39), (0.51, 0.32), (0.40, 0.10), (0.51, 1.23), (0.34, 0.57), (0.15, 0.30)),
}
#: notes/model-and-data.md 1.2, 3.5: VoD per-scan facts and the test split's zero-motion floor
VOD_FACTS = {"points after crop": "181-223 (examples); ~180-300", "range p50 (m)": "18-34", "range p95 (m)": "58-85",
             "zero-motion floor": "0.93 / 1.30"}
DEFAULT_TESTSET = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "configs",
                               "synthetic_testset.json")
TOLERANCE = 0.35


def _nn_mean(a: np.ndarray, b: np.ndarray) -> float:
    """Mean distance from each point of ``b`` to its nearest neighbour in ``a``."""
    from scipy.spatial import cKDTree

    if len(a) == 0 or len(b) == 0:
        return float("nan")
    return float(cKDTree(a).query(b)[0].mean())


def _flat_share(points: np.ndarray, k: int = 8) -> float:
    """Share of the points whose neighbourhood (the point and its ``k`` nearest neighbours, the
    baselines' ``num_neighbors``) is flatter in height than in plan: the smallest principal axis
    lies within 45 deg of vertical, so a plane covariance (GICP, point-to-plane ICP) takes it for a
    horizontal surface."""
    from scipy.spatial import cKDTree

    if len(points) <= k:
        return float("nan")
    _, nb = cKDTree(points).query(points, k + 1)
    q = points[nb] - points[nb].mean(axis=1, keepdims=True)
    _, vec = np.linalg.eigh(np.einsum("nki,nkj->nij", q, q))
    return float(np.mean(np.abs(vec[:, 2, 0]) > np.sqrt(0.5)))


def per_frame_errors(rel_true: np.ndarray, rel_est: np.ndarray):
    """Mean per-pair errors of estimated relative poses: |yaw error| (deg), tilt error (deg: the
    angle between the true and the estimated z axis, i.e. roll and pitch) and translation error (m)."""
    from fourdrvo.geometry import invert_pose

    E = invert_pose(rel_true) @ rel_est
    yaw = lambda T: np.arctan2(T[:, 1, 0], T[:, 0, 0])
    d_yaw = np.degrees(np.abs(np.angle(np.exp(1j * (yaw(rel_est) - yaw(rel_true))))))
    tilt = np.degrees(np.arccos(np.clip(E[:, 2, 2], -1.0, 1.0)))
    return float(d_yaw.mean()), float(tilt.mean()), float(np.linalg.norm(E[:, :3, 3], axis=1).mean())


def clip_scans(cfg, c: int):
    """Simulate clip ``c``: cropped frames ``[N, 5] = x, y, z, v_r, RCS`` (the frame source's
    columns), ground-truth trajectory ``G [M, 4, 4]`` and per-scan statistics."""
    from fourdrvo.data.preprocess import FEATURE_COLUMNS
    from fourdrvo.data.synthetic.generate import ClipSimulator
    from fourdrvo.data.preprocess import fov_mask
    from fourdrvo.geometry import invert_pose

    sim = ClipSimulator(cfg, c, with_images=False)
    frames, n_crop, r50, r95, moving, n_raw = [], [], [], [], [], []
    for k in range(sim.n_frames):
        raw, _ = sim.radar(k)
        keep = fov_mask(raw, sim.calib, cfg.image_size, 3.0)
        r = np.linalg.norm(raw[:, :3], axis=1)
        n_raw.append(len(raw)); n_crop.append(int(keep.sum()))
        r50.append(np.percentile(r, 50)); r95.append(np.percentile(r, 95))
        moving.append(float(np.mean(np.abs(raw[keep, 5]) > 0.5)) if keep.any() else 0.0)
        frames.append(raw[keep][:, FEATURE_COLUMNS].astype(np.float64))
    P = sim.T_odom_radar
    G = invert_pose(P[0])[None] @ P
    rel = invert_pose(P[:-1]) @ P[1:]
    nn, flat = [], []
    for k in range(0, sim.n_frames - 1, 5):
        b = frames[k + 1][:, :3] @ rel[k][:3, :3].T + rel[k][:3, 3]
        nn.append(_nn_mean(frames[k][:, :3], b))
        flat.append(_flat_share(frames[k][:, :3]))
    step = np.linalg.norm(rel[:, :3, 3], axis=1)
    yaw = np.degrees(np.abs(np.arctan2(rel[:, 1, 0], rel[:, 0, 0])))
    stats = {"points_raw": float(np.mean(n_raw)), "points_crop": float(np.mean(n_crop)),
             "points_crop_min": int(np.min(n_crop)), "points_crop_max": int(np.max(n_crop)),
             "range_p50": float(np.median(r50)), "range_p95": float(np.median(r95)),
             "moving_share": float(np.mean(moving)), "nn_true_pose_m": float(np.nanmean(nn)),
             "flat_neighbourhoods": float(np.nanmean(flat)),
             "step_p50_m": float(np.median(step)), "step_p95_m": float(np.percentile(step, 95)),
             "step_max_m": float(step.max()), "yaw_p50_deg": float(np.median(yaw)),
             "yaw_p95_deg": float(np.percentile(yaw, 95)), "static_frames": int(np.sum(step < 0.01)),
             "path_m": float(step.sum()), "total_yaw_deg": float(np.degrees(np.abs(np.sum(
                 np.arctan2(rel[:, 1, 0], rel[:, 0, 0])))))}
    return sim, frames, G, stats


def evaluate_clip(args):
    """One clip: scans, the three baselines, the zero-motion floor -> a result dict."""
    cfg, c, initial_guess = args
    from fourdrvo.baselines import make_baseline, run_baseline
    from fourdrvo.eval.metrics import relative_errors, zero_motion_floor
    from fourdrvo.geometry import invert_pose

    t0 = time.perf_counter()
    sim, frames, G, stats = clip_scans(cfg, c)
    t_sim = time.perf_counter() - t0
    zm = zero_motion_floor(G)
    out = {"name": cfg.clip_names()[c], "frames": sim.n_frames, "scene": sim.scene_type,
           "lever_arm": sim.rig.lever_arm, "stats": stats, "zero_motion": (zm.t_rel, zm.r_rel), "methods": {},
           "sim_s_per_frame": t_sim / sim.n_frames, "per_frame": {}}
    rel_true = invert_pose(G[:-1]) @ G[1:]
    for m in METHODS:
        run = run_baseline(make_baseline(m), frames, initial_guess=initial_guess)
        P = np.empty((len(frames), 4, 4))
        P[0] = np.eye(4)
        for k in range(len(frames) - 1):
            P[k + 1] = P[k] @ run.rel[k]
        e = relative_errors(G, P)
        out["methods"][m] = (e.t_rel, e.r_rel)
        out["per_frame"][m] = per_frame_errors(rel_true, run.rel)
    return out


def _fmt(v):
    return "  nan" if not np.isfinite(v) else f"{v:5.2f}"


def report(results) -> dict:
    """Print the tables; return the summary (means and distance to the published values)."""
    print("\nper clip: t_rel (m/m) / r_rel (deg/m), 20-160 m; zero = the zero-motion floor")
    head = f"{'clip':26s} {'scene':9s} {'path':>6s} {'yaw':>5s} " + " ".join(f"{m:>12s}" for m in METHODS) + \
        f" {'zero':>12s}"
    print(head)
    for r in results:
        s = r["stats"]
        cells = " ".join(f"{_fmt(r['methods'][m][0])}/{_fmt(r['methods'][m][1])}" for m in METHODS)
        print(f"{r['name']:26s} {r['scene']:9s} {s['path_m']:6.1f} {s['total_yaw_deg']:5.0f} {cells} "
              f"{_fmt(r['zero_motion'][0])}/{_fmt(r['zero_motion'][1])}")
    mean = lambda vals: float(np.nanmean(vals))
    summary = {"methods": {}}
    print("\nmean over clips (synthetic) beside View-of-Delft (4DRVO-Net Table I):")
    print(f"{'method':10s} {'t_rel':>6s} {'VoD':>5s} {'dev':>6s}   {'r_rel':>6s} {'VoD':>5s} {'dev':>6s}")
    for m in METHODS:
        t = mean([r["methods"][m][0] for r in results]); rr = mean([r["methods"][m][1] for r in results])
        pt, pr = PUBLISHED[m]
        dt, dr = t / pt - 1, rr / pr - 1
        ok = lambda d: "ok" if abs(d) <= TOLERANCE else "off"
        print(f"{m:10s} {t:6.3f} {pt:5.2f} {dt:+6.0%} {ok(dt):3s} {rr:6.3f} {pr:5.2f} {dr:+6.0%} {ok(dr)}")
        summary["methods"][m] = {"t_rel": t, "r_rel": rr, "published": [pt, pr], "dev_t": dt, "dev_r": dr}
    # the VoD means hang on one sequence: the medians over clips beside VoD's medians over sequences
    print("\nmedian over clips beside the median over VoD's 7 test sequences (same table; sequence 19 "
          "is the ICPs' outlier, 1.40 / 4.70 and 3.04 / 5.62):")
    for m in METHODS:
        t = float(np.nanmedian([r["methods"][m][0] for r in results]))
        rr = float(np.nanmedian([r["methods"][m][1] for r in results]))
        pt, pr = np.median(np.array(PUBLISHED_PER_SEQUENCE[m]), axis=0)
        print(f"{m:10s} {t:6.3f} {pt:5.2f} {t / pt - 1:+6.0%}       {rr:6.3f} {pr:5.2f} {rr / pr - 1:+6.0%}")
        summary["methods"][m].update(median_t_rel=t, median_r_rel=rr, published_median=[float(pt), float(pr)])
    zt = mean([r["zero_motion"][0] for r in results]); zr = mean([r["zero_motion"][1] for r in results])
    print(f"{'zero':10s} {zt:6.3f} {0.93:5.2f} {zt / 0.93 - 1:+6.0%}     {zr:6.3f} {1.30:5.2f} {zr / 1.30 - 1:+6.0%}")
    summary["zero_motion"] = [zt, zr]
    # ... and the means without that sequence: what the scan matchers do on VoD's typical sequences
    print("\nmean over clips beside the mean over VoD's test sequences without 19 (same table):")
    for m in METHODS:
        t = summary["methods"][m]["t_rel"]; rr = summary["methods"][m]["r_rel"]
        rows = [v for s, v in zip(VOD_SEQUENCES, PUBLISHED_PER_SEQUENCE[m]) if s != "19"]
        pt, pr = np.mean(np.array(rows), axis=0)
        print(f"{m:10s} {t:6.3f} {pt:5.2f} {t / pt - 1:+6.0%}       {rr:6.3f} {pr:5.2f} {rr / pr - 1:+6.0%}")
        summary["methods"][m].update(published_without_19=[float(pt), float(pr)])
    # per pair, split into yaw and tilt: a drift rate hides whether errors are heading or roll / pitch
    print("\nper-frame errors (mean over the pairs of all clips): |yaw error| deg, tilt (roll / pitch) deg, "
          "translation m")
    for m in METHODS:
        y, tl, tr = np.mean([r["per_frame"][m] for r in results], axis=0)
        print(f"{m:10s} {y:6.3f} {tl:6.3f} {tr:6.3f}")
        summary["methods"][m].update(per_frame_yaw_deg=float(y), per_frame_tilt_deg=float(tl), per_frame_t_m=float(tr))
    keys = ("points_crop", "points_raw", "range_p50", "range_p95", "moving_share", "nn_true_pose_m",
            "flat_neighbourhoods", "step_p50_m", "step_p95_m", "step_max_m", "yaw_p50_deg", "yaw_p95_deg")
    print("\nper-scan statistics (mean of the clips' values):")
    vod = {"points_crop": "~180-300 (examples 181-223)", "points_raw": "242-352 (examples)",
           "range_p50": "18-34", "range_p95": "58-85", "moving_share": "-", "nn_true_pose_m": "-",
           "flat_neighbourhoods": "-",
           "step_p50_m": "~0.3", "step_p95_m": "0.75", "step_max_m": "1.23", "yaw_p50_deg": "0.09",
           "yaw_p95_deg": "1.66"}
    summary["stats"] = {}
    for k in keys:
        v = mean([r["stats"][k] for r in results])
        summary["stats"][k] = v
        print(f"  {k:19s} {v:8.3f}   VoD {vod[k]}")
    print(f"  points_crop range over all scans: {min(r['stats']['points_crop_min'] for r in results)}-"
          f"{max(r['stats']['points_crop_max'] for r in results)}; static frames: "
          f"{sum(r['stats']['static_frames'] for r in results)}")
    return summary


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--testset", default=DEFAULT_TESTSET)
    ap.add_argument("--clips", type=int, default=None, help="only the first N clips (quick iterations)")
    ap.add_argument("--frames", type=int, default=None, help="cap every clip at N frames (quick iterations)")
    ap.add_argument("--workers", type=int, default=1)
    ap.add_argument("--json", default=None, help="write the results here")
    ap.add_argument("--write", default=None, help="also write the test set (VoD layout, images) to this folder")
    ap.add_argument("--initial-guess", choices=("constant-velocity", "identity"), default="constant-velocity",
                    help="each pair's initial guess: the previous estimate (the default, as fourdrvo baselines) "
                         "or the identity (no motion prior)")
    ap.add_argument("--set", action="append", default=[], metavar="FIELD=VALUE",
                    help="override a field of the base radar profile (calibration runs), e.g. --set sigma_el_deg=1.0")
    args = ap.parse_args()
    from dataclasses import fields, replace

    from fourdrvo.data.synthetic.generate import SynthConfig, generate_dataset, load_clip_specs
    from fourdrvo.data.synthetic.radar import PROFILES

    base = PROFILES["vod"]
    overrides = {}
    known = {f.name: f for f in fields(base)}
    for item in args.set:
        key, sep, value = item.partition("=")
        if not sep or key not in known or key == "name":
            print(f"radar_realism: error: --set {item!r}: expected FIELD=VALUE with FIELD one of "
                  f"{sorted(k for k in known if k != 'name')}", file=sys.stderr)
            return 2
        try:
            cur = getattr(base, key)
            overrides[key] = tuple(type(cur[0])(v) for v in value.split(",")) if isinstance(cur, tuple) else \
                type(cur)(value)
        except ValueError:
            print(f"radar_realism: error: --set {item!r}: {value!r} is not a valid {key}", file=sys.stderr)
            return 2

    try:
        specs = load_clip_specs(args.testset)
    except (OSError, ValueError) as exc:
        print(f"radar_realism: error: {exc}", file=sys.stderr)
        return 2
    if args.clips:
        specs = specs[:args.clips]
    if args.frames:
        specs = [replace(s, n_frames=min(s.n_frames, args.frames)) for s in specs]
    try:
        profile = replace(base, **overrides) if overrides else "vod"
    except ValueError as exc:
        print(f"radar_realism: error: --set: {exc}", file=sys.stderr)
        return 2
    cfg = SynthConfig(clip_specs=specs, lidar_points=0, profile=profile)
    if overrides:
        print("radar profile overrides:", ", ".join(f"{k}={v}" for k, v in overrides.items()))
    t0 = time.perf_counter()
    tasks = [(cfg, c, args.initial_guess) for c in range(cfg.n_clips)]
    if args.workers > 1:
        with ProcessPoolExecutor(args.workers) as ex:
            results = list(ex.map(evaluate_clip, tasks))
    else:
        results = [evaluate_clip(t) for t in tasks]
    summary = report(results)
    print(f"\n{cfg.n_clips} clips, {cfg.total_frames()} frames in {time.perf_counter() - t0:.0f} s "
          f"(simulation {np.mean([r['sim_s_per_frame'] for r in results]) * 1000:.0f} ms/scan)")
    if args.json:
        with open(args.json + ".tmp", "w") as f:
            json.dump({"clips": results, "summary": summary, "testset": args.testset}, f, indent=1, default=float)
        os.replace(args.json + ".tmp", args.json)
    if args.write:
        generate_dataset(args.write, cfg, workers=args.workers, progress=True)
        print(f"test set written to {args.write}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
