"""The evaluation pipeline behind ``fourdrvo eval``, ``fourdrvo baselines`` and ``fourdrvo demo``.

Plug-in points (how data readers and the model connect):

* **Frame source** = any iterable of :class:`fourdrvo.records.SequenceData` (one per sequence:
  name, radar frames, ground-truth relative poses, optional images and calibration); the registry
  and the built-in readers are :mod:`fourdrvo.data.sources`.
* **Predictor** = a :class:`fourdrvo.records.PairPredictor`: ``name``, ``reset()`` and
  ``predict(seq, k, init) -> PairPrediction`` giving ``T_{k<-k+1}`` for frames k, k+1 (plus,
  optionally, per-point confidences for the Fig.-11 overlay). :class:`BaselinePredictor` adapts the
  classical baselines; a checkpoint is turned into a predictor by a loader
  ``loader(checkpoint_path: str, device: str) -> PairPredictor`` named by ``"module:callable"``.

Outputs of one run go to ``<out>/<YYYYmmdd-HHMMSS>/`` (a ``latest`` symlink points at the newest
complete run; it moves only after the last output is written):
``trajectories/<seq>/<method>.kitti`` and ``.tum`` (``gt`` too; :mod:`fourdrvo.eval.trajectories`), ``table.md`` /
``table.json`` (Table I + details), ``plots/trajectory_<seq>.png`` (Fig. 6),
``plots/errors_vs_length.png`` (Fig. 7) and ``plots/confidence_<method>_<seq>_<k>.png`` (Fig. 11).
"""
from __future__ import annotations

import os
import re
import time
from pathlib import Path
from typing import Callable, Dict, List, Mapping, Optional, Sequence, Union

import numpy as np

from fourdrvo.baselines import Baseline, runtime_summary, split_frame
from fourdrvo.data.sources import resolve_callable
from fourdrvo.eval import metrics as M
from fourdrvo.geometry import relative_to_absolute
from fourdrvo.eval.trajectories import load_trajectory_dir, write_trajectories
from fourdrvo.io import DEFAULT_DT, TEMP_PREFIX, fsync_dir
from fourdrvo.records import FrameSource, PairPrediction, PairPredictor, SequenceData

PathLike = Union[str, os.PathLike]


# ----------------------------------------------------------------------------------------------
# predictors
# ----------------------------------------------------------------------------------------------
class BaselinePredictor:
    """Adapts a :class:`fourdrvo.baselines.Baseline` to :class:`PairPredictor`."""

    def __init__(self, baseline: Baseline):
        self.baseline = baseline
        self.name = baseline.name

    def reset(self) -> None:
        self.baseline.reset()

    def predict(self, seq: SequenceData, k: int, init: np.ndarray) -> PairPrediction:
        if k == 0:  # a clip's own rig (e.g. the radar's lever arm for doppler-ackermann), or the default
            self.baseline.configure_rig(seq.meta.get("rig"))
        xa, va = split_frame(seq.frames[k], f"frames[{k}]")
        xb, vb = split_frame(seq.frames[k + 1], f"frames[{k + 1}]")
        return PairPrediction(self.baseline.estimate(xa, xb, va, vb, float(seq.intervals()[k]), init))

    def settings(self) -> dict:
        return self.baseline.settings()


class _SharedPredictions:
    """A predictor whose predictions of the sequence in hand are kept, so that a second consumer
    (the map-refined entry of ``refine="both"``) reuses them instead of running the network again.

    Only for predictors that ignore ``init`` (the network): the refined chain passes its own
    refined poses as ``init``, which would change a baseline's answer but not the network's.
    """

    def __init__(self, predictor: PairPredictor):
        self.predictor = predictor
        self.name = predictor.name
        self._seq: Optional[str] = None
        self._kept: Dict[int, PairPrediction] = {}

    def reset(self) -> None:
        self.predictor.reset()

    def predict(self, seq: SequenceData, k: int, init: np.ndarray) -> PairPrediction:
        if seq.name != self._seq:
            self._seq, self._kept = seq.name, {}
        if k not in self._kept:
            self._kept[k] = self.predictor.predict(seq, k, init)
        return self._kept[k]

    def settings(self) -> dict:
        inner = getattr(self.predictor, "settings", None)
        return inner() if callable(inner) else {}


REFINE_MODES = ("none", "map", "both")


def with_refinement(predictor: PairPredictor, refine: str = "none") -> List[PairPredictor]:
    """The predictors to evaluate for ``predictor`` under ``refine``:

    * ``"none"``: ``[predictor]``;
    * ``"map"``: ``[predictor + map]``: its pose seeds KISS-ICP's scan-to-local-map registration
      (:class:`fourdrvo.baselines.map_refine.MapRefinedPredictor`, the ``kiss-icp`` baseline's
      settings), named ``"<name>+map"``;
    * ``"both"``: both entries, the network run once per pair (its predictions are shared).
    """
    from fourdrvo.baselines.map_refine import MapRefinedPredictor

    if refine not in REFINE_MODES:
        raise ValueError(f"refine: expected one of {', '.join(REFINE_MODES)}, got {refine!r}")
    if refine == "none":
        return [predictor]
    if refine == "map":
        return [MapRefinedPredictor(predictor)]
    shared = _SharedPredictions(predictor)
    return [shared, MapRefinedPredictor(shared)]


def load_checkpoint_predictor(checkpoint: PathLike, loader: str, device: str = "cpu") -> PairPredictor:
    """Build the model predictor with ``loader(checkpoint, device)`` (``loader`` = ``"module:callable"``);
    a training run's ``last.json`` / ``best.json`` pointer stands for the weights it names."""
    from fourdrvo.model.checkpoint import resolve_pointer

    checkpoint = resolve_pointer(os.fspath(checkpoint))
    if not Path(checkpoint).is_file():
        raise ValueError(f"checkpoint: {checkpoint} is not a file")
    pred = resolve_callable(loader, "loader")(str(checkpoint), device)
    for attr in ("name", "reset", "predict"):
        if not hasattr(pred, attr):
            raise ValueError(f"loader: {loader!r} returned {type(pred).__name__} without {attr!r}")
    return pred


# ----------------------------------------------------------------------------------------------
# run directory
# ----------------------------------------------------------------------------------------------
def make_run_dir(out_root: PathLike) -> Path:
    """Create ``<out_root>/<YYYYmmdd-HHMMSS>[-i]``. ``latest`` does not move yet: the caller calls
    :func:`mark_latest` once every output of the run is written, so ``latest`` always names a
    complete run (a run that fails midway leaves its directory, never the pointer, behind)."""
    root = Path(out_root)
    root.mkdir(parents=True, exist_ok=True)
    stamp = time.strftime("%Y%m%d-%H%M%S")
    run, i = root / stamp, 1
    while True:
        try:
            run.mkdir()
            break
        except FileExistsError:
            run, i = root / f"{stamp}-{i}", i + 1
    return run


def mark_latest(run_dir: PathLike) -> Path:
    """Point ``<run_dir>/../latest`` at the complete run ``run_dir`` (a relative symlink, replaced
    atomically; the directory fsync'ed); an OSError names the link."""
    run = Path(run_dir)
    link = run.parent / "latest"
    tmp = run.parent / f"{TEMP_PREFIX}latest.{os.getpid()}"
    try:
        if tmp.is_symlink() or tmp.exists():
            tmp.unlink()
        os.symlink(run.name, tmp)
        os.replace(tmp, link)
        fsync_dir(run.parent)
    except OSError as e:
        if tmp.is_symlink():
            tmp.unlink()
        raise OSError(e.errno, e.strerror, str(link)) from None
    return run


# ----------------------------------------------------------------------------------------------
# evaluation core
# ----------------------------------------------------------------------------------------------
def _safe(name: str) -> str:
    return re.sub(r"[^A-Za-z0-9_.\-]+", "_", name)


def report_trajectories(run_dir: Path, gt: Mapping[str, np.ndarray], preds: Mapping[str, Mapping[str, np.ndarray]],
                        lengths: Sequence[float] = M.PAPER_LENGTHS, step: int = M.DEFAULT_STEP,
                        plots: bool = True, runtime: Optional[Mapping[str, Mapping[str, float]]] = None,
                        settings: Optional[Mapping[str, dict]] = None, reference: Optional[dict] = None) -> dict:
    """Metrics, tables and plots for absolute trajectories already in memory.

    Args:
        gt: sequence -> ``[n, 4, 4]``; preds: method -> sequence -> ``[n, 4, 4]`` (same ``n``).
    Returns the table dict (also written as ``table.md`` / ``table.json``).
    """
    seqs = list(gt)
    results: Dict[str, Dict[str, M.SequenceMetrics]] = {}
    for m, per in preds.items():
        results[m] = {}
        for s in seqs:
            if s not in per:
                raise ValueError(f"pred: method {m!r} has no trajectory for sequence {s!r}")
            try:
                results[m][s] = M.evaluate_sequence(s, gt[s], per[s], lengths, step)
            except ValueError as exc:
                raise ValueError(f"{exc} (method {m!r}, sequence {s!r})") from None
    ref = dict(reference or {})
    ref.update({"lengths_m": list(map(float, lengths)), "step_frames": int(step)})
    ref["zero_motion"] = {s: M.zero_motion_floor(gt[s], lengths, step).as_dict() for s in seqs}
    from fourdrvo.eval.report import build_table, write_table

    table = build_table(results, seqs, runtime=runtime, settings=settings, reference=ref)
    write_table(table, run_dir)
    if plots:
        from fourdrvo.eval import plots as figures

        for s in seqs:
            figures.plot_trajectories_xy(gt[s], {m: preds[m][s] for m in preds}, run_dir / "plots" / f"trajectory_{_safe(s)}.png",
                                     title=f"sequence {s}")
        pooled = {m: M.pooled_relative_errors([(gt[s], preds[m][s]) for s in seqs], lengths, step) for m in preds}
        figures.plot_errors_vs_length(pooled, run_dir / "plots" / "errors_vs_length.png",
                                  title="average error over all segments of all sequences")
    return table


def predict_sequence(predictor: PairPredictor, seq: SequenceData, progress: bool = True,
                     on_prediction: Optional[Callable[[int, PairPrediction], None]] = None):
    """Run ``predictor`` over all pairs of ``seq`` with a constant-velocity initial guess.

    Returns ``(rel[n-1, 4, 4], runtime_s[n-1])``. A non-finite or malformed prediction raises
    ``ValueError`` naming the predictor, sequence and frame.
    """
    n = len(seq.frames)
    predictor.reset()
    rel = np.empty((n - 1, 4, 4))
    times = np.empty(n - 1)
    init = np.eye(4)
    it = range(n - 1)
    if progress:
        from tqdm import tqdm
        it = tqdm(it, desc=f"{predictor.name} {seq.name}", unit="frame", leave=False)
    for k in it:
        t0 = time.perf_counter()
        try:
            out = predictor.predict(seq, k, init)
        except (RuntimeError, ValueError, FloatingPointError, ArithmeticError) as e:
            # e.g. torch.linalg's "SVD did not converge" for NaN weights: say where it happened.
            first = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
            raise ValueError(f"predictor {predictor.name!r} failed on sequence {seq.name!r}, frame {k}: "
                             f"{first}") from e
        times[k] = time.perf_counter() - t0
        T = np.asarray(out.T, np.float64)
        if T.shape != (4, 4) or not np.isfinite(T).all():
            raise ValueError(f"T: predictor {predictor.name!r} gave a non-finite or non-4x4 pose for "
                             f"sequence {seq.name!r}, frame {k}")
        rel[k] = T
        init = T
        if on_prediction is not None:
            on_prediction(k, out)
    return rel, times


def _confidence_plotter(run_dir: Path, method: str, seq: SequenceData, frames: Sequence[int]):
    """Callback drawing Fig. 11 for the chosen frames when the prediction carries confidences."""
    wanted = set(int(k) for k in frames)

    def cb(k: int, out: PairPrediction) -> None:
        if k not in wanted or out.confidence is None or seq.images is None or seq.K is None \
                or seq.T_cam_radar is None:
            return
        from fourdrvo.eval import plots as figures
        from fourdrvo.geometry import project_points

        pts = np.asarray(out.points if out.points is not None else np.asarray(seq.frames[k])[:, :3], np.float64)
        uv, depth = project_points(np.asarray(seq.K, np.float64), np.asarray(seq.T_cam_radar, np.float64), pts[:, :3])
        figures.plot_confidence_overlay(seq.images[k], uv, out.confidence, run_dir / "plots" /
                                    f"confidence_{_safe(method)}_{_safe(seq.name)}_{k:06d}.png", depth=depth,
                                    title=f"{method}: point confidence, {seq.name} frame {k}")
    return cb


def evaluate_source(source: FrameSource, predictors: Sequence[PairPredictor], out_root: PathLike,
                    lengths: Sequence[float] = M.PAPER_LENGTHS, step: int = M.DEFAULT_STEP, plots: bool = True,
                    confidence_frames: Sequence[int] = (0,), progress: bool = True,
                    reference: Optional[dict] = None) -> Path:
    """Run every predictor over every sequence of ``source``; write trajectories, tables, plots.

    Returns the run directory. Raises ``ValueError`` for an empty source or no predictors.
    """
    if not predictors:
        raise ValueError("predictors: nothing to evaluate")
    names = [p.name for p in predictors]
    if len(set(names)) != len(names) or "gt" in names:
        raise ValueError(f"predictors: names must be unique and not 'gt', got {names}")
    run_dir = make_run_dir(out_root)
    gt: Dict[str, np.ndarray] = {}
    preds: Dict[str, Dict[str, np.ndarray]] = {p.name: {} for p in predictors}
    times: Dict[str, List[np.ndarray]] = {p.name: [] for p in predictors}
    seq_meta = {}
    for seq in source:
        seq.validate()
        if seq.name in gt:
            raise ValueError(f"source: sequence {seq.name!r} appears twice")
        G = relative_to_absolute(seq.gt_rel, name=f"gt_rel of {seq.name!r}")
        gt[seq.name] = G
        seq_meta[seq.name] = {"n_frames": len(seq.frames), **seq.meta}
        write_trajectories(run_dir, "gt", seq.name, G, seq.timestamps, seq.dt)
        for p in predictors:
            cb = _confidence_plotter(run_dir, p.name, seq, confidence_frames) if plots else None
            rel, t = predict_sequence(p, seq, progress, cb)
            P = relative_to_absolute(rel)
            preds[p.name][seq.name] = P
            times[p.name].append(t)
            write_trajectories(run_dir, p.name, seq.name, P, seq.timestamps, seq.dt)
    if not gt:
        raise ValueError("source: no sequences to evaluate")
    runtime = {m: runtime_summary(np.concatenate(ts)) for m, ts in times.items()}
    settings = {p.name: p.settings() for p in predictors if hasattr(p, "settings")}
    ref = dict(reference or {})
    ref["sequences"] = seq_meta
    report_trajectories(run_dir, gt, preds, lengths, step, plots, runtime, settings, ref)
    return mark_latest(run_dir)


# ----------------------------------------------------------------------------------------------
# predictions-directory mode
# ----------------------------------------------------------------------------------------------
def evaluate_prediction_dirs(gt_dir: PathLike, pred_dirs: Mapping[str, PathLike], out_root: PathLike,
                             fmt: str = "auto", sequences: Optional[Sequence[str]] = None,
                             lengths: Sequence[float] = M.PAPER_LENGTHS, step: int = M.DEFAULT_STEP,
                             plots: bool = True, reference: Optional[dict] = None) -> Path:
    """Evaluate trajectory files: ``gt_dir``'s against each ``pred_dirs[name]``'s (folders as
    :func:`fourdrvo.eval.trajectories.load_trajectory_dir` reads them; a ``(folder, method)`` pair
    reads that method of a run folder and shows it as ``name``).

    Sequences are those of ``gt_dir`` (or ``sequences``); every method must have all of them.
    Predicted and GT trajectories must have the same number of poses (frames are matched by index).
    """
    if not pred_dirs:
        raise ValueError("pred: no prediction directories given")
    gt_all = load_trajectory_dir(gt_dir, fmt, "gt", method="gt")
    seqs = list(sequences) if sequences else list(gt_all)
    missing = [s for s in seqs if s not in gt_all]
    if missing:
        raise ValueError(f"sequences: {missing} have no ground truth in {gt_dir}")
    gt = {s: gt_all[s] for s in seqs}
    preds = {}
    for m, d in pred_dirs.items():
        d, method = d if isinstance(d, tuple) else (d, m)
        have = load_trajectory_dir(d, fmt, f"pred[{m}]", method=method)
        lacking = [s for s in seqs if s not in have]
        if lacking:
            raise ValueError(f"pred: {m!r} ({d}) lacks sequences {lacking}")
        preds[m] = {s: have[s] for s in seqs}
        for s in seqs:   # fail before anything is written
            M.check_pair(gt[s], preds[m][s], f"gt[{s!r}]", f"pred[{m!r}][{s!r}]")
    run_dir = make_run_dir(out_root)
    for s in seqs:
        write_trajectories(run_dir, "gt", s, gt[s])
        for m in preds:
            write_trajectories(run_dir, m, s, preds[m][s])
    ref = dict(reference or {})
    ref.update({"gt_dir": str(gt_dir),
                "pred_dirs": {m: "#".join(map(str, d)) if isinstance(d, tuple) else str(d) for m, d in pred_dirs.items()}})
    report_trajectories(run_dir, gt, preds, lengths, step, plots, reference=ref)
    return mark_latest(run_dir)
