"""Result tables shaped like the paper's Table I (rows = methods, columns = sequences + Mean).

``build_table`` turns per-(method, sequence) :class:`fourdrvo.eval.metrics.SequenceMetrics` into one
JSON-ready dict; ``format_markdown`` renders it; ``write_table`` writes ``<stem>.md`` and
``<stem>.json`` atomically. Units: ``t_rel`` fraction (m/m), ``r_rel`` deg/m (20..160 m);
KITTI columns in % and deg/100 m (the devkit's own print units); RTE m/frame, RAE deg/frame.
"""
from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Dict, List, Mapping, Optional, Sequence

from fourdrvo.eval.metrics import STILL_M, TURN_DEG, SequenceMetrics, mean_over_sequences
from fourdrvo.io import atomic_write_text

UNITS = {
    "t_rel": "m/m (fraction; x100 = %), mean over 20..160 m segments",
    "r_rel": "deg/m, mean over 20..160 m segments",
    "kitti_t": "% (KITTI 100..800 m)",
    "kitti_r": "deg/100 m (KITTI 100..800 m)",
    "rte": "m per frame (mean ||t|| of the per-frame error pose)",
    "rae": "deg per frame (mean angle of the per-frame error pose)",
    "turn_gain": f"fraction of the true rotation turned, on frames turning >= {TURN_DEG:g} deg (1 = right, 0 = no turn)",
    "step_gain": f"fraction of the true translation travelled, on frames moving >= {STILL_M:g} m (1 = right, "
                 "below 1: steps too short)",
    "rae_turn": f"deg per frame, the frames turning >= {TURN_DEG:g} deg",
    "rae_still": f"deg per frame, the frames moving < {STILL_M:g} m (the car stands: the estimate's own rotation)",
    "yaw_bias": "deg per frame, the mean rotation about the trajectories' z axis (the radar frame's yaw) the estimate "
                "turns beyond the truth (+: further left; per sequence signed, the means: of its absolute value per "
                "sequence)",
    "runtime": "ms per frame (time.perf_counter around the estimator only)",
}


def _num(x) -> Optional[float]:
    return None if x is None or not math.isfinite(float(x)) else float(x)


def build_table(results: Mapping[str, Mapping[str, SequenceMetrics]], sequences: Optional[Sequence[str]] = None,
                runtime: Optional[Mapping[str, Mapping[str, float]]] = None,
                settings: Optional[Mapping[str, dict]] = None, reference: Optional[Mapping[str, str]] = None) -> dict:
    """Collect everything into one dict (the JSON file's content).

    Args:
        results: method -> sequence name -> metrics.
        sequences: column order (default: the first method's order). Every method must have
            every sequence (ValueError naming ``results`` otherwise).
        runtime: method -> runtime summary (``runtime_summary`` of the baselines), optional.
        settings: method -> settings dict, optional.
        reference: free-form provenance (checkpoint, data path, command line).
    The "Mean" of each method is the plain mean of its per-sequence values (sequences without any
    segment, i.e. shorter than 20 m, are left out of the mean and listed in ``excluded``).
    """
    if not results:
        raise ValueError("results: no methods to tabulate")
    first = next(iter(results.values()))
    seqs = list(sequences) if sequences is not None else list(first)
    if not seqs:
        raise ValueError("results: no sequences to tabulate")
    methods = {}
    for m, per in results.items():
        missing = [s for s in seqs if s not in per]
        if missing:
            raise ValueError(f"results: method {m!r} lacks sequences {missing}")
        rows = {s: per[s].as_dict() for s in seqs}
        excluded = [s for s in seqs if rows[s]["t_rel"] is None]
        methods[m] = {
            "per_sequence": rows,
            "mean": {"t_rel": _num(mean_over_sequences(rows[s]["t_rel"] for s in seqs)),
                     "r_rel": _num(mean_over_sequences(rows[s]["r_rel"] for s in seqs)),
                     "kitti_t_rel": _num(mean_over_sequences(rows[s]["kitti"]["t_rel"] for s in seqs)),
                     "kitti_r_rel": _num(mean_over_sequences(rows[s]["kitti"]["r_rel"] for s in seqs)),
                     "rte_m": _num(mean_over_sequences(rows[s]["rte_m"] for s in seqs)),
                     "rae_deg": _num(mean_over_sequences(rows[s]["rae_deg"] for s in seqs)),
                     **{k: _num(mean_over_sequences(rows[s].get(k) for s in seqs))
                        for k in ("turn_gain", "rae_turn_deg", "rae_still_deg", "step_gain")},
                     # signed biases of different sequences would cancel in a plain mean
                     "yaw_bias_abs_deg": _num(mean_over_sequences(
                         None if rows[s].get("yaw_bias_deg") is None else abs(rows[s]["yaw_bias_deg"]) for s in seqs))},
            "excluded_from_mean": excluded,
        }
        if runtime and m in runtime:
            methods[m]["runtime"] = dict(runtime[m])
        if settings and m in settings:
            methods[m]["settings"] = settings[m]
    return {"sequences": seqs, "methods": methods, "units": UNITS, "reference": dict(reference or {})}


def _f(x, digits: int, scale: float = 1.0) -> str:
    return "n/a" if x is None else f"{x * scale:.{digits}f}"


def format_markdown(table: dict, digits: int = 3) -> str:
    """Render :func:`build_table`'s dict: Table I (t_rel / r_rel per sequence + Mean), then details."""
    seqs = table["sequences"]
    head = ["Method"] + [f"{s} {k}" for s in seqs for k in ("t_rel", "r_rel")] + ["Mean t_rel", "Mean r_rel"]
    Ls = table.get("reference", {}).get("lengths_m")
    seg = f"segments {', '.join(f'{x:g}' for x in Ls)} m" if Ls else "segments 20..160 m"
    lines = [f"## Relative errors (paper Table I): t_rel in m/m, r_rel in deg/m, {seg}", "",
             "| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for m, d in table["methods"].items():
        cells = [m]
        for s in seqs:
            r = d["per_sequence"][s]
            cells += [_f(r["t_rel"], digits), _f(r["r_rel"], digits)]
        cells += [_f(d["mean"]["t_rel"], digits), _f(d["mean"]["r_rel"], digits)]
        lines.append("| " + " | ".join(cells) + " |")
    excl = {m: d["excluded_from_mean"] for m, d in table["methods"].items() if d["excluded_from_mean"]}
    if excl:
        lines += ["", "Sequences shorter than the shortest segment (n/a) are left out of the Mean: "
                  + "; ".join(f"{m}: {', '.join(v)}" for m, v in excl.items())]
    # The means of RAE hide what a method does in turns when most frames are straight, and t_rel
    # mixes a scale drift with the heading's
    lines += ["", "## Rotation by motion, and the step length (means over sequences that have such frames)", "",
              "| Method | RAE [deg] | RAE turning [deg] | turn gain | RAE standing [deg] | abs yaw bias [deg] | step gain |",
              "|---|---|---|---|---|---|---|"]
    for m, d in table["methods"].items():
        mean = d["mean"]
        lines.append(f"| {m} | {_f(mean['rae_deg'], 4)} | {_f(mean.get('rae_turn_deg'), 4)} | "
                     f"{_f(mean.get('turn_gain'), digits)} | {_f(mean.get('rae_still_deg'), 4)} | "
                     f"{_f(mean.get('yaw_bias_abs_deg'), 4)} | {_f(mean.get('step_gain'), digits)} |")
    head2 = ["Method", "Sequence", "frames", "GT length [m]", "segments", "t_rel", "r_rel",
             "KITTI t [%]", "KITTI r [deg/100m]", "RTE [m]", "RAE [deg]", "RAE turning [deg]", "turn gain",
             "RAE standing [deg]", "yaw bias [deg]", "step gain"]
    lines += ["", "## Details per sequence", "", "| " + " | ".join(head2) + " |", "|" + "---|" * len(head2)]
    for m, d in table["methods"].items():
        for s in seqs:
            r = d["per_sequence"][s]
            lines.append("| " + " | ".join([
                m, s, str(r["n_frames"]), f"{r['path_length_m']:.1f}", str(r["paper"]["n_segments"]),
                _f(r["t_rel"], digits), _f(r["r_rel"], digits),
                _f(r["kitti"]["t_rel"], 2, 100.0), _f(r["kitti"]["r_rel"], 2, 100.0),
                _f(r["rte_m"], 4), _f(r["rae_deg"], 4), _f(r.get("rae_turn_deg"), 4), _f(r.get("turn_gain"), digits),
                _f(r.get("rae_still_deg"), 4), _f(r.get("yaw_bias_deg"), 4), _f(r.get("step_gain"), digits)]) + " |")
    rt = {m: d["runtime"] for m, d in table["methods"].items() if "runtime" in d}
    if rt:
        lines += ["", "## Runtime per frame [ms]", "", "| Method | mean | median | max |", "|---|---|---|---|"]
        for m, r in rt.items():
            lines.append(f"| {m} | {_f(r.get('mean_ms'), 2)} | {_f(r.get('median_ms'), 2)} | {_f(r.get('max_ms'), 2)} |")
    lines += ["", "Units: " + "; ".join(f"{k}: {v}" for k, v in table["units"].items()), ""]
    return "\n".join(lines)


def write_table(table: dict, out_dir, stem: str = "table", digits: int = 3) -> Dict[str, Path]:
    """Write ``<out_dir>/<stem>.md`` and ``<stem>.json`` atomically; return both paths."""
    out_dir = Path(out_dir)
    md = atomic_write_text(out_dir / f"{stem}.md", format_markdown(table, digits))
    js = atomic_write_text(out_dir / f"{stem}.json", json.dumps(table, indent=2, allow_nan=False) + "\n")
    return {"markdown": md, "json": js}
