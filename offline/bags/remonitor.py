"""The fault monitor run again, offline, on the inputs an in-process replay recorded.

A replay through the node costs the bag's duration (the long fault benchmark: about 35 minutes) and is what the
scores stand on. A change of the monitor's rules or thresholds does not change what the camera saw, though: the
node records every ``FaultMonitor.update``'s inputs (``EstimatorNode.monitor_inputs``: stamp, estimate,
confidence, encoder, encoder jumps, the seeded fit's discrepancy and sigma; the fits' costs) and
``offline.bags.bagrun`` saves them beside the recording (``monitor_inputs.npz``). Here they go through today's
monitor, with the recorded node parameters or others, and the statuses it gives are scored as the node's would be,
without a replay (8-10 minutes of one core for the long run's 25 bags):

    python benchmarks/fault_detection.py --remonitor --out /tmp/fd_remonitor [--params-file candidate.yaml]

What differs from the node: a status per frame, stamped 20 ms after the image (the node publishes on every
change and every ``diagnostics_period_s``), and STALE while the encoder stream is older than
``encoder_timeout_s`` (from the recorded joint_states, as the node's pipeline state). A result to keep is
measured through the node again.
"""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from armpose_ros.monitor import Check, FaultMonitor, Level, MonitorConfig, RaisedBy

LATENCY_S = 0.02  # a status's time after its image stamp (the node's, about)
MONITOR_INPUTS = "monitor_inputs.npz"  # an in-process replay's monitor inputs, beside its recording


def save_inputs(path: Path, node) -> Path:
    """``node.monitor_inputs`` (as :class:`~armpose_ros.ros.estimator_node.EstimatorNode` appends them) with the
    node's parameters, its confidence tolerance and its model, as one ``.npz``."""
    rows, dof = node.monitor_inputs, len(node.joint_names)

    def col(i, k=dof):  # a column of k values a row (NaN where a row has none)
        return np.array([np.full(k, np.nan) if r[i] is None else np.asarray(r[i], float).reshape(k)
                         for r in rows]).reshape(len(rows), k)

    model = getattr(node, "model_path", "") or node.params.get("model_path", "")
    # beside the monitor's inputs, what offline work on the twin choice needs: the seeded fit's sigma (rad), the
    # blind and seeded fits' robust costs on the cloud, and the blind estimate's twins' (wrist, shoulder, both)
    np.savez_compressed(path, stamp=np.array([float(r[0]) for r in rows]), q=col(1), confidence=col(2),
                        encoder=col(3), jump=col(4), seeded=col(5), seeded_sigma=col(6),
                        costs=col(7, 2), twin_costs=col(8, 3),
                        has_jump=np.array([r[4] is not None for r in rows], bool),
                        params=json.dumps(node.params, default=str),
                        confidence_tolerance_deg=float(node.confidence_tolerance_deg or np.nan),
                        model_path=str(model), joint_names=np.array(node.joint_names))
    return path


def _twins(model_path: str):
    """The model's robot's image twins (what the node compares the encoder with), or None."""
    from armpose_ros.inference import ModelFiles
    from armpose_ros.metadata import ModelMetadata

    if not model_path or not Path(model_path).is_file():
        return None
    return getattr(ModelMetadata.load(ModelFiles.beside(Path(model_path)).metadata).robot, "image_twins", None)


def statuses(inputs: Path, params: dict | None = None, encoder_stamps: np.ndarray | None = None,
             model_path: str = ""):
    """Run today's monitor on the recorded inputs (``params`` over the recorded node parameters).  Returns
    ``(t, level, check, raised_by, discrepancy_deg, confidence, warn_deg, error_deg)``, a row per frame, plus
    STALE rows every 0.1 s wherever ``encoder_stamps`` (the recorded joint_states' times) are older than the node's
    ``encoder_timeout_s``."""
    d = np.load(inputs)
    p = {**json.loads(str(d["params"])), **(params or {})}
    cfg = MonitorConfig.from_params(p, float(d["confidence_tolerance_deg"]))
    mon = FaultMonitor(cfg, equivalent=_twins(str(d["model_path"]) or model_path))
    stamp, n = d["stamp"], len(d["stamp"])
    dof = len(cfg.joint_names)
    level = np.zeros((n, dof), int)
    check = np.full((n, dof), Check.STALE.value, object)
    raised = np.full((n, dof), RaisedBy.NONE.value, object)
    disc, conf = np.full((n, dof), np.nan), np.full((n, dof), np.nan)
    for k in range(n):
        jump = d["jump"][k] if d["has_jump"][k] else None
        reps = mon.update(float(stamp[k]), d["q"][k], d["confidence"][k], d["encoder"][k], jump, d["seeded"][k])
        for j, r in enumerate(reps):
            level[k, j], check[k, j], raised[k, j] = int(r.level), r.check.value, r.raised_by.value
            disc[k, j], conf[k, j] = np.degrees(r.discrepancy), r.confidence
    t = stamp + LATENCY_S
    if encoder_stamps is not None and len(encoder_stamps) and n:
        timeout = float(p.get("encoder_timeout_s", 0.5))
        grid = np.arange(t[0], t[-1], 0.1)
        last = np.searchsorted(encoder_stamps, grid, side="right") - 1
        stale = (last < 0) | (grid - encoder_stamps[np.clip(last, 0, None)] > timeout)
        g = grid[stale]
        if g.size:  # STALE rows, merged in time order
            fill = (int(Level.STALE), Check.STALE.value, RaisedBy.NONE.value, np.nan, np.nan)
            cols = [np.concatenate([a, np.full((g.size, dof), v, a.dtype)])
                    for a, v in zip((level, check, raised, disc, conf), fill, strict=True)]
            t = np.concatenate([t, g])
            order = np.argsort(t, kind="stable")
            t, level, check, raised, disc, conf = t[order], *(a[order] for a in cols)
    return t, level, check, raised, disc, conf, np.asarray(cfg.warn_deg, float), np.asarray(cfg.error_deg, float)


def score_bag(bag: Path, recording: Path, params: dict | None = None, **kw):
    """:func:`offline.bags.score.score_bag` with the statuses of today's monitor on the recorded inputs."""
    from offline.bags.score import ESTIMATE_TOPIC, DiagSeries, load_ground_truth, read_joint_states, score_series

    bag, recording = Path(bag), Path(recording)
    inputs = recording / MONITOR_INPUTS
    if not inputs.is_file():
        raise FileNotFoundError(f"{inputs}: this replay recorded no monitor inputs (an in-process replay of today's "
                                "harness does): replay it through the node")
    gt = load_ground_truth(bag)
    truth = read_joint_states(bag, gt["topics"]["ground_truth"])
    enc = read_joint_states(bag, gt["topics"]["joint_states"])
    session = json.loads((recording / "session.json").read_text()) if (recording / "session.json").is_file() else {}
    t, level, check, raised, disc, conf, warn, err = statuses(inputs, params, encoder_stamps=enc[0],
                                                              model_path=session.get("model_path") or "")
    m = len(t)
    ds = DiagSeries(t, level, [[""] * level.shape[1]] * m, conf, disc, t - LATENCY_S, warn, err, np.zeros(m, int),
                    [""] * m, check, raised)
    return score_series(gt, truth, enc, read_joint_states(recording, ESTIMATE_TOPIC), ds,
                        name=gt.get("scenario", bag.name), session=session, **kw)
