"""Score a replay: what the estimator node said against the scenario's ground truth.

    python -m offline.bags.score --bag data/bags/demo --recording data/demo/recording --out data/demo/report

Inputs, per replayed bag: the scenario bag (its ``faults.json`` or ground-truth topic, the
true joint states, the encoder stream) and a recording of the node's outputs made during
the replay (``/armpose_estimator/joint_states`` and ``/diagnostics``, time-stamped on the
bag's time axis, as :class:`armpose_ros.ros.replay_node.BagRecorder` writes them).

* **Faults**: for each injected fault, detected or not and the delay from its start to the
  first alarm on that joint in ``/diagnostics``: WARN or ERROR for offset, drift, stuck and
  noise ("detected"; the ERROR delay is reported too), STALE for a dropout.  Alarms on other
  joints during a fault are isolation errors.
* **False alarms**: healthy stretches are the times outside every fault (from its start to
  ``recovery_s`` after its end) after the first ``warmup_s``; an alarm onset (a joint going
  from OK or STALE to WARN or ERROR) there is a false alarm.  Reported per minute, for WARN-or-
  worse and for ERROR.  Occlusions are healthy stretches and are also reported on their own
  (low confidence on the hidden joints, no ERROR).
* **Estimation error**: per joint, |wrap(estimate - truth)| at every estimate's stamp.

The report: ``<name>.json``, ``<name>.md`` and per bag a PNG (encoder, estimate and truth per
joint over time, with alarm bands and the fault windows) and an error PNG.
"""
from __future__ import annotations

import argparse
import json
import math
import sys
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from armpose_ros.kinematics import wrap_angle as _wrap
from armpose_ros.monitor import JUMP_ONLY, Check, Level, RaisedBy
from armpose_ros.params import JOINTS, NODE_NAME
from offline.bags.scenario import FAULT_KINDS as KINDS
from offline.bags.scenario import read_ground_truth as load_ground_truth

OK, WARN, ERROR, STALE = (int(v) for v in (Level.OK, Level.WARN, Level.ERROR, Level.STALE))
LEVEL_NAMES = {int(v): v.name for v in Level}
ESTIMATE_TOPIC = f"/{NODE_NAME}/joint_states"
# a fault is detected by an alarm raised while it lasts (GRACE_S after its end allowed: none, an alarm at the end is the
# encoder's return to the truth, not a detection); an alarm raised after it is a false one (RECOVERY_S: none of the
# time after a fault is left out); how long an alarm raised during a fault lingers after its end is reported
GRACE_S = 0.0
RECOVERY_S = 0.0


# --------------------------------------------------------------------------------------
# reading
# --------------------------------------------------------------------------------------
def _stamp(h) -> float:
    return h.stamp.sec + h.stamp.nanosec * 1e-9


def read_joint_states(bag, topic: str, names=JOINTS):
    """(stamps (n,), positions (n, dof) in ``names`` order, NaN where a joint is absent)."""
    from armpose_ros.replay import Bag, typestore

    ts = typestore()
    b = Bag(bag)
    if topic not in b.info.topics:
        return np.zeros(0), np.zeros((0, len(names)))
    index = {n: i for i, n in enumerate(names)}
    t, q = [], []
    for m in b.messages([topic]):
        js = ts.deserialize_cdr(m.data, m.msgtype)
        row = np.full(len(names), np.nan)
        for n, p in zip(js.name, js.position, strict=False):
            if n in index:
                row[index[n]] = p
        t.append(_stamp(js.header))
        q.append(row)
    return np.asarray(t, float), np.asarray(q, float).reshape(-1, len(names))


def _level(v) -> int:
    if isinstance(v, (bytes, bytearray)):
        return v[0] if v else 0
    return int(v)


def _f(s) -> float:
    try:
        return float(s)
    except (TypeError, ValueError):
        return math.nan


@dataclass
class DiagSeries:
    """Per joint, the statuses the node published, in order; ``t`` on the bag time axis (s)."""

    t: np.ndarray  # (n,)
    level: np.ndarray  # (n, 6) int
    message: list[list[str]]  # (n, 6): for people (reports), never parsed
    confidence: np.ndarray  # (n, 6)
    discrepancy: np.ndarray  # (n, 6) deg
    image_stamp: np.ndarray  # (n,) s
    warn_deg: np.ndarray  # (6,)
    error_deg: np.ndarray  # (6,)
    pipeline_level: np.ndarray  # (n,)
    pipeline_message: list[str]
    check: np.ndarray | None = None  # (n, 6) str: the status's ``check`` key (monitor.Check); None: all checked
    raised_by: np.ndarray | None = None  # (n, 6) str: its ``raised by`` key (monitor.RaisedBy); None: the camera

    def level_at(self, j: int, t: float) -> int:
        k = np.searchsorted(self.t, t, side="right") - 1
        return int(self.level[k, j]) if k >= 0 else STALE


def read_diagnostics(recording, hardware_id: str | None = None) -> DiagSeries:
    from armpose_ros.replay import Bag, typestore

    ts = typestore()
    b = Bag(recording)
    rows = []
    for m in b.messages(["/diagnostics"]):
        arr = ts.deserialize_cdr(m.data, m.msgtype)
        st = {s.name.rsplit(": ", 1)[-1]: s for s in arr.status
              if hardware_id is None or s.hardware_id == hardware_id}
        if not all(j in st for j in JOINTS):
            continue
        rows.append((m.t_ns * 1e-9, st))
    n = len(rows)
    level = np.full((n, 6), STALE, int)
    conf, disc = np.full((n, 6), np.nan), np.full((n, 6), np.nan)
    img = np.full(n, np.nan)
    msgs = []
    check, raised = np.full((n, 6), Check.STALE.value, object), np.full((n, 6), RaisedBy.NONE.value, object)
    warn, err = np.full(6, np.nan), np.full(6, np.nan)
    pl, pm = np.full(n, STALE, int), []
    for k, (_t, st) in enumerate(rows):
        row = []
        for j, name in enumerate(JOINTS):
            s = st[name]
            v = {kv.key: kv.value for kv in s.values}
            level[k, j] = _level(s.level)
            row.append(str(s.message))
            if "check" not in v:
                raise ValueError(f"{recording}: its diagnostics carry no 'check' key (recorded by an older node): "
                                 "record it again")
            check[k, j], raised[k, j] = v["check"], v.get("raised by", RaisedBy.NONE.value)
            conf[k, j] = _f(v.get("confidence"))
            disc[k, j] = _f(v.get("discrepancy (deg)"))
            if math.isfinite(_f(v.get("warn threshold (deg)"))):
                warn[j] = _f(v.get("warn threshold (deg)"))
                err[j] = _f(v.get("error threshold (deg)"))
            img[k] = _f(v.get("image stamp (s)"))
        msgs.append(row)
        p = st.get("pipeline")
        pl[k] = _level(p.level) if p is not None else STALE
        pm.append(str(p.message) if p is not None else "")
    return DiagSeries(np.array([r[0] for r in rows], float), level, msgs, conf, disc, img, warn, err, pl, pm,
                      check, raised)


# --------------------------------------------------------------------------------------
# intervals
# --------------------------------------------------------------------------------------
def _subtract(base: list[tuple[float, float]], cut: list[tuple[float, float]]) -> list[tuple[float, float]]:
    out = list(base)
    for a, b in cut:
        nxt = []
        for x, y in out:
            if b <= x or a >= y:
                nxt.append((x, y))
                continue
            if a > x:
                nxt.append((x, a))
            if b < y:
                nxt.append((b, y))
        out = nxt
    return [(x, y) for x, y in out if y - x > 1e-9]


def _alarm_share(ds: DiagSeries, j: int, a: float, b: float) -> float:
    """The share of [a, b] during which joint j's published level was WARN or ERROR (the level holds until the next
    status)."""
    if b <= a or not len(ds.t):
        return 0.0
    edges = np.append(ds.t, max(b, ds.t[-1]))
    on = 0.0
    for k in range(len(ds.t)):
        if ds.level[k, j] in (WARN, ERROR):
            on += max(0.0, min(b, edges[k + 1]) - max(a, edges[k]))
    return on / (b - a)


def _alarm_after_end(ds: DiagSeries, j: int, onset: float, end: float) -> float:
    """How long (s) the alarm episode of joint j that began at ``onset`` lasted past the fault's ``end`` (0: it ended
    with the fault or before)."""
    for t_on, t_off, _worst in _episodes(ds, j):
        if t_on <= onset <= t_off or abs(t_on - onset) < 1e-9:
            return round(max(0.0, t_off - end), 3)
    return 0.0


def _inside(t: float, iv) -> bool:
    return any(a <= t < b for a, b in iv)


def _episodes(ds: DiagSeries, j: int) -> list[tuple[float, float, int]]:
    """Joint j's alarm episodes: maximal runs of WARN / ERROR, as (start, end, worst level), bag axis."""
    out = []
    start, worst = None, OK
    for k in range(len(ds.t)):
        lv = int(ds.level[k, j])
        if lv in (WARN, ERROR):
            if start is None:
                start, worst = float(ds.t[k]), lv
            worst = max(worst, lv)
        elif start is not None:
            out.append((start, float(ds.t[k]), worst))
            start = None
    if start is not None:
        out.append((start, float(ds.t[-1]), worst))
    return out


# --------------------------------------------------------------------------------------
# one bag
# --------------------------------------------------------------------------------------
@dataclass
class BagScore:
    name: str
    duration: float
    faults: list[dict] = field(default_factory=list)
    occlusions: list[dict] = field(default_factory=list)
    healthy_s: float = 0.0
    false_alarms: list[dict] = field(default_factory=list)  # onsets in healthy stretches
    isolation: list[dict] = field(default_factory=list)  # alarms on other joints during a fault
    error_time_healthy_s: float = 0.0
    estimates: int = 0
    errors_deg: np.ndarray | None = None  # (n, 6) |wrapped| error at the estimates
    error_t: np.ndarray | None = None
    occluded_mask: np.ndarray | None = None
    plots: list[str] = field(default_factory=list)
    session: dict = field(default_factory=dict)
    # per joint, of the statuses that were not STALE: how many, and how many checked the WARN / the ERROR threshold
    coverage: dict = field(default_factory=dict)


def _checked(ds: DiagSeries) -> tuple[np.ndarray, np.ndarray]:
    """(n, 6) bool, per status and joint: the estimate was compared with the encoder against the WARN threshold,
    and against the ERROR threshold (the others said the joint cannot be checked now, or had no encoder value)."""
    if ds.check is None:
        every = np.ones(ds.level.shape, bool)
        return every, every.copy()
    c = np.asarray(ds.check).astype(str)
    return (np.isin(c, (Check.WARN_AND_ERROR.value, Check.WARN_ONLY.value)),
            np.isin(c, (Check.WARN_AND_ERROR.value, Check.ERROR_ONLY.value)))


def _jump_only(ds: DiagSeries, k: int, j: int) -> bool:
    """Status ``k`` of joint ``j`` was raised by the encoder's jump alone (the camera did not confirm it)."""
    return ds.raised_by is not None and str(ds.raised_by[k, j]) == RaisedBy.ENCODER_JUMP.value


def _low_confidence(ds: DiagSeries, k: int, j: int) -> bool:
    return ds.check is not None and str(ds.check[k, j]) == Check.LOW_CONFIDENCE.value


def score_bag(bag, recording, *, recovery_s: float = RECOVERY_S, warmup_s: float = 1.0, grace_s: float = GRACE_S,
              out_dir=None, plots: bool = True, name: str | None = None) -> BagScore:
    bag, recording = Path(bag), Path(recording)
    gt = load_ground_truth(bag)
    session = {}
    sj = recording / "session.json"
    if sj.is_file():
        session = json.loads(sj.read_text())
    topics = gt["topics"]
    truth, enc = read_joint_states(bag, topics["ground_truth"]), read_joint_states(bag, topics["joint_states"])
    est, ds = read_joint_states(recording, ESTIMATE_TOPIC), read_diagnostics(recording, session.get("hardware_id"))
    return score_series(gt, truth, enc, est, ds, name=name or gt.get("scenario", bag.name), session=session,
                        recovery_s=recovery_s, warmup_s=warmup_s, grace_s=grace_s, out_dir=out_dir, plots=plots)


def score_series(gt: dict, truth, enc, est, ds: DiagSeries, *, name: str, session: dict | None = None,
                 recovery_s: float = RECOVERY_S, warmup_s: float = 1.0, grace_s: float = GRACE_S, out_dir=None,
                 plots: bool = True) -> BagScore:
    """:func:`score_bag` on series already read: ``truth``, ``enc``, ``est`` are (t, q) with t in s on the
    recording's clock, ``ds`` the statuses on the same clock (e.g. made offline by running the
    :class:`~armpose_ros.monitor.FaultMonitor` on recorded estimates, to compare monitor settings)."""
    t0 = float(gt["start_time"])
    dur = float(gt["duration"])
    rel = lambda t: np.asarray(t, float) - t0  # noqa: E731
    ds = replace(ds, t=rel(ds.t))
    (t_true, q_true), (t_enc, q_enc), (t_est, q_est) = truth, enc, est
    t_true, t_enc, t_est = rel(t_true), rel(t_enc), rel(t_est)
    sc = BagScore(name, dur, session=session or {})
    warn, err = ds.warn_deg, ds.error_deg
    warn_checked, error_checked = _checked(ds)

    # --- faults
    fault_windows = []
    for f in gt["faults"]:
        a, b = float(f["start"]), float(f["end"])
        fault_windows.append((a, b + max(recovery_s, grace_s)))
        joints = list(range(6)) if f["joint"] == "all" else [int(f["joint"]) - 1]
        m_enc = (t_enc >= a) & (t_enc < b)
        true_at = np.stack([np.interp(t_enc[m_enc], t_true, q_true[:, j]) for j in range(6)], 1) \
            if m_enc.any() else np.zeros((0, 6))
        d = np.degrees(np.abs(_wrap(q_enc[m_enc] - true_at))) if m_enc.any() else np.zeros((0, 6))
        res = {**{k: f[k] for k in ("kind", "joint", "joint_name", "start", "end", "size", "unit")}}
        j = joints[0]
        if f["kind"] != "dropout" and d.size:
            dj = d[:, j]
            res["max_encoder_error_deg"] = round(float(np.nanmax(dj)), 3) if np.isfinite(dj).any() else None
            for key, thr in (("exceeds_warn_at", warn[j]), ("exceeds_error_at", err[j])):
                idx = np.flatnonzero(dj >= thr) if math.isfinite(thr) else []
                res[key] = round(float(t_enc[m_enc][idx[0]] - a), 3) if len(idx) else None
        win = (ds.t >= a) & (ds.t <= b + grace_s)
        if f["kind"] == "dropout":
            hit = [k for k in np.flatnonzero(win) if all(ds.level[k, jj] == STALE for jj in joints)]
            res["expected"] = "STALE"
            res["detected"] = bool(hit)
            res["delay_s"] = round(float(ds.t[hit[0]] - a), 3) if hit else None
            res["message"] = ds.message[hit[0]][j] if hit else None
            res["error_delay_s"] = None
            res["camera_delay_s"] = None
        else:
            alarm = [k for k in np.flatnonzero(win) if ds.level[k, j] in (WARN, ERROR)]
            error = [k for k in np.flatnonzero(win) if ds.level[k, j] == ERROR]
            res["expected"] = "WARN or ERROR"
            res["detected"] = bool(alarm)
            res["delay_s"] = round(float(ds.t[alarm[0]] - a), 3) if alarm else None
            res["error_delay_s"] = round(float(ds.t[error[0]] - a), 3) if error else None
            # the first alarm with the camera's evidence (not the encoder's implausible jump alone)
            seen = [k for k in alarm if not _jump_only(ds, k, j)]
            res["camera_delay_s"] = round(float(ds.t[seen[0]] - a), 3) if seen else None
            k = alarm[0] if alarm else None
            res["image_stamp_delay_s"] = (round(float(ds.image_stamp[k] - t0 - a), 3)
                                          if k is not None and math.isfinite(ds.image_stamp[k]) else None)
            res["message"] = ds.message[k][j] if k is not None else None
            res["alarm_share"] = round(_alarm_share(ds, j, a, b), 3)
            res["alarm_after_end_s"] = _alarm_after_end(ds, j, float(ds.t[alarm[0]]), b) if alarm else None
            # how often the monitor could judge the joint against each threshold during the fault: a fault missed
            # while the estimate was too vague for the WARN threshold is a different miss from one it saw and let by
            for key, chk in (("warn_checked_fraction", warn_checked), ("error_checked_fraction", error_checked)):
                res[key] = round(float(chk[win, j].mean()), 3) if win.any() else None
            # isolation: alarms on the other joints while this fault lasts
            for jj in range(6):
                if jj == j:
                    continue
                for t_on, _t_off, worst in _episodes(ds, jj):
                    if a <= t_on <= b + grace_s:
                        sc.isolation.append({"fault": f"{f['kind']} {f['joint_name']} at {a:.1f} s",
                                             "joint": JOINTS[jj], "t": round(t_on, 3), "level": LEVEL_NAMES[worst]})
        sc.faults.append(res)

    # --- coverage: how much of the time the monitor could judge each joint against each threshold
    live = ds.level != STALE
    sc.coverage = {"statuses": live.sum(0).tolist(), "error_checked": (live & error_checked).sum(0).tolist(),
                   "warn_checked": (live & warn_checked).sum(0).tolist()}

    # --- healthy stretches and false alarms
    healthy = _subtract([(warmup_s, dur)], fault_windows)
    sc.healthy_s = float(sum(b - a for a, b in healthy))
    for j in range(6):
        for t_on, t_off, worst in _episodes(ds, j):
            if _inside(t_on, healthy):
                sc.false_alarms.append({"joint": JOINTS[j], "t": round(t_on, 3), "duration_s": round(t_off - t_on, 3),
                                        "level": LEVEL_NAMES[worst],
                                        "occluded": any(o["start"] <= t_on < o["end"] for o in gt["occlusions"])})
    # time spent at ERROR in healthy stretches by alarms raised there (one raised during a fault that lingers after it
    # is the fault's alarm_after_end_s)
    if len(ds.t):
        edges = np.append(ds.t, max(dur, ds.t[-1]))
        for j in range(6):
            for t_on, _t_off, worst in _episodes(ds, j):
                if worst != ERROR or not _inside(t_on, healthy):
                    continue
                for k in np.flatnonzero((ds.t >= t_on) & (ds.t <= _t_off) & (ds.level[:, j] == ERROR)):
                    a, b = edges[k], edges[k + 1]
                    sc.error_time_healthy_s += sum(max(0.0, min(b, y) - max(a, x)) for x, y in healthy)

    # --- occlusions
    for o in gt["occlusions"]:
        a, b = float(o["start"]), float(o["end"])
        win = (ds.t >= a) & (ds.t < b)
        hidden = [jj - 1 for jj in o["joints"]]
        low = [k for k in np.flatnonzero(win) if all(_low_confidence(ds, k, jj) or (ds.confidence[k, jj] < 0.5)
                                                      for jj in hidden)]
        errs = [(JOINTS[jj], round(float(ds.t[k]), 3)) for k in np.flatnonzero(win) for jj in range(6)
                if ds.level[k, jj] == ERROR]
        sc.occlusions.append({"start": a, "end": b, "target": o["target"], "joints": o["joint_names"],
                              "diagnostics": int(win.sum()), "low_confidence_fraction":
                              round(len(low) / max(1, int(win.sum())), 3), "first_low_confidence_s":
                              round(float(ds.t[low[0]] - a), 3) if low else None,
                              "errors": errs[:10], "any_error": bool(errs),
                              "min_confidence": [round(float(np.nanmin(ds.confidence[win, jj])), 3)
                                                 if win.any() and np.isfinite(ds.confidence[win, jj]).any() else None
                                                 for jj in hidden],
                              "visibility": o.get("visibility")})

    # --- estimation error
    sc.estimates = int(len(t_est))
    if len(t_est) and len(t_true):
        true_at = np.stack([np.interp(t_est, t_true, q_true[:, j]) for j in range(6)], 1)
        sc.errors_deg = np.degrees(np.abs(_wrap(q_est - true_at)))
        sc.error_t = t_est
        sc.occluded_mask = np.zeros(len(t_est), bool)
        for o in gt["occlusions"]:
            sc.occluded_mask |= (t_est >= o["start"]) & (t_est < o["end"])
    if plots and out_dir is not None:
        sc.plots = plot_bag(sc, gt, ds, (t_true, q_true), (t_enc, q_enc), (t_est, q_est), Path(out_dir))
    return sc


# --------------------------------------------------------------------------------------
# many bags: the summary
# --------------------------------------------------------------------------------------
def _err_stats(e: np.ndarray) -> dict:
    if e is None or not len(e):
        return {}
    out = {}
    for j, n in enumerate(JOINTS):
        x = e[:, j][np.isfinite(e[:, j])]
        if not len(x):
            continue
        out[n] = {"rmse": round(float(np.sqrt(np.mean(x ** 2))), 3), "mae": round(float(np.mean(x)), 3),
                  "p95": round(float(np.percentile(x, 95)), 3), "max": round(float(np.max(x)), 3), "n": int(len(x))}
    return out


NEVER_JUMPING = ("offset from start", "slow drift")
SLOW_DRIFT_DEG_S = 1.0  # a drift at most this fast is reported as its own kind: the step check cannot see it


def category(f: dict) -> str:
    """A fault's row in the report: its kind, or one of :data:`NEVER_JUMPING` (an offset present from the bag's
    first frame, a drift of at most SLOW_DRIFT_DEG_S), the faults found by the evidence over time alone."""
    if f["kind"] == "offset" and float(f["start"]) <= 0.0:
        return NEVER_JUMPING[0]
    if f["kind"] == "drift" and abs(float(f["size"])) <= SLOW_DRIFT_DEG_S:
        return NEVER_JUMPING[1]
    return f["kind"]


AFTER_END_S = 1.5  # a false alarm this soon after a fault on its joint ended: most likely the encoder's return


def _after_fault_end(a: dict, faults: list[dict]) -> str | None:
    """The kind of the fault on the alarm's joint (or on all joints) that ended at most AFTER_END_S before it, or
    None: the alarm the encoder's jump back to the truth raised, the step check not seeing it as a return."""
    for f in faults:
        if f["bag"] == a["bag"] and f["joint_name"] in (a["joint"], "all") and 0.0 <= a["t"] - f["end"] <= AFTER_END_S:
            return category(f)
    return None


def summarize(scores: list[BagScore], *, delay_limit_s: float = 1.0, title: str = "fault detection") -> dict:
    faults = [dict(f, bag=s.name) for s in scores for f in s.faults]
    healthy_min = sum(s.healthy_s for s in scores) / 60.0
    fa = [dict(a, bag=s.name) for s in scores for a in s.false_alarms]
    fa = [dict(a, after_fault=_after_fault_end(a, faults)) for a in fa]
    fa_warn = [a for a in fa if a["level"] in ("WARN", "ERROR")]
    fa_err = [a for a in fa if a["level"] == "ERROR"]
    by_kind = {}
    for k in (*KINDS, *NEVER_JUMPING):
        fk = [f for f in faults if category(f) == k]
        if not fk and k in NEVER_JUMPING:
            continue
        det = [f for f in fk if f["detected"]]
        delays = [f["delay_s"] for f in det]
        by_kind[k] = {"count": len(fk), "detected": len(det),
                      "detection_rate": round(len(det) / len(fk), 3) if fk else None,
                      "delay_median_s": round(float(np.median(delays)), 3) if delays else None,
                      "delay_max_s": round(float(np.max(delays)), 3) if delays else None,
                      "error_detected": sum(f.get("error_delay_s") is not None for f in fk),
                      "camera_detected": sum(f.get("camera_delay_s") is not None for f in fk),
                      "alarm_share_median": round(float(np.median([f["alarm_share"] for f in fk])), 3)
                      if fk and all("alarm_share" in f for f in fk) else None,
                      "alarm_after_end_max_s": round(float(np.max(after)), 3)
                      if (after := [f["alarm_after_end_s"] for f in det if f.get("alarm_after_end_s") is not None])
                      else None}

    def lasting(f):  # an offset present from the bag's first frame (a lost mastering): it never jumps
        return category(f) == NEVER_JUMPING[0]

    def required(f):  # the acceptance: offsets >= 5 deg on joints 1-3, >= 10 deg on joints 4-5 (the jumps)
        if f["kind"] != "offset" or f["joint"] == "all" or lasting(f):
            return False
        j, s = int(f["joint"]), abs(float(f["size"]))
        return (j <= 3 and s >= 5.0) or (j in (4, 5) and s >= 10.0)

    req = [f for f in faults if required(f)]
    req_ok = [f for f in req if f["detected"] and f["delay_s"] is not None and f["delay_s"] <= delay_limit_s]
    e_all = np.concatenate([s.errors_deg for s in scores if s.errors_deg is not None]) \
        if any(s.errors_deg is not None for s in scores) else None
    occ = (np.concatenate([s.occluded_mask for s in scores if s.occluded_mask is not None])
           if e_all is not None else None)
    occlusions = [dict(o, bag=s.name) for s in scores for o in s.occlusions]
    error_time = sum(s.error_time_healthy_s for s in scores)
    criteria = {
        "no_error_on_healthy_stretches": {"pass": not fa_err and error_time == 0.0, "error_onsets": len(fa_err),
                                          "error_time_s": round(error_time, 3)},
        "at_most_1_false_warn_per_minute": {"pass": healthy_min > 0 and len(fa_warn) / healthy_min <= 1.0,
                                            "false_warn_per_minute": round(len(fa_warn) / healthy_min, 3)
                                            if healthy_min else None},
        "offsets_detected_within_1s": {"pass": len(req_ok) == len(req) and len(req) > 0, "required": len(req),
                                       "detected_in_time": len(req_ok),
                                       "camera_confirmed_in_time": sum(
                                           f.get("camera_delay_s") is not None and f["camera_delay_s"] <= delay_limit_s
                                           for f in req),
                                       "missed": [f"{f['bag']}: {f['joint_name']} {f['size']:+g} deg at "
                                                  f"{f['start']:.1f} s (delay {f['delay_s']}"
                                                  + (f"; its statuses checked WARN in {f['warn_checked_fraction']:.0%}"
                                                     f", ERROR in {f['error_checked_fraction']:.0%}"
                                                     if f.get("warn_checked_fraction") is not None else "") + ")"
                                                  for f in req if f not in req_ok]},
    }
    if any(lasting(f) for f in faults):  # found while they last, by the evidence over time (no jump to see)
        lf = [f for f in faults if lasting(f)]
        criteria["lasting_offsets_detected"] = {"pass": all(f["detected"] for f in lf), "count": len(lf),
                                                "detected": sum(bool(f["detected"]) for f in lf),
                                                "delays_s": [f["delay_s"] for f in lf]}
    slow = [f for f in faults if category(f) == NEVER_JUMPING[1]]
    if slow:  # a drift from zero: no jump either, found by the evidence before the drift ends
        criteria["slow_drifts_detected"] = {"pass": all(f["detected"] for f in slow), "count": len(slow),
                                            "detected": sum(bool(f["detected"]) for f in slow),
                                            "missed": [f"{f['bag']}: {f['joint_name']} {f['size']:+g} deg/s"
                                                       for f in slow if not f["detected"]]}
    iso_error = [i for s in scores for i in s.isolation if i["level"] == "ERROR"]
    criteria["no_error_on_other_joints"] = {"pass": not iso_error, "errors": len(iso_error),
                                            "warnings": sum(len(s.isolation) for s in scores) - len(iso_error)}
    if occlusions:
        criteria["occlusion_no_error"] = {"pass": not any(o["any_error"] for o in occlusions),
                                          "occlusions": len(occlusions)}
    for c in criteria.values():
        c["pass"] = bool(c["pass"])
    session = scores[0].session if scores else {}
    return {
        "title": title,
        "bags": [{"name": s.name, "duration_s": s.duration, "healthy_s": round(s.healthy_s, 2),
                  "estimates": s.estimates, "faults": len(s.faults), "occlusions": len(s.occlusions),
                  "plots": s.plots, "session": {k: s.session.get(k) for k in ("estimator", "model_path", "rate",
                                                                               "node_counts", "max_lateness_s")}}
                 for s in scores],
        "estimator": session.get("estimator"), "model_path": session.get("model_path"),
        "total_duration_min": round(sum(s.duration for s in scores) / 60.0, 3),
        "healthy_min": round(healthy_min, 3),
        "faults_total": len(faults), "faults_by_kind": by_kind,
        "false_alarms": {"warn_or_error": len(fa_warn), "error": len(fa_err),
                         "after_a_fault_end": sum(_after_fault_end(a, faults) is not None for a in fa_warn),
                         "warn_or_error_per_minute": round(len(fa_warn) / healthy_min, 3) if healthy_min else None,
                         "error_per_minute": round(len(fa_err) / healthy_min, 3) if healthy_min else None,
                         "error_time_on_healthy_s": round(error_time, 3), "list": fa[:200]},
        "isolation_errors": [dict(i, bag=s.name) for s in scores for i in s.isolation][:200],
        "estimation_error_deg": {"all": _err_stats(e_all),
                                 "not_occluded": _err_stats(e_all[~occ]) if e_all is not None else {},
                                 "occluded": _err_stats(e_all[occ]) if e_all is not None and occ.any() else {}},
        "occlusions": occlusions,
        "coverage": _coverage(scores),
        "faults": faults,
        "criteria": criteria,
        "pass": bool(all(c["pass"] for c in criteria.values())),
    }


def _coverage(scores: list[BagScore]) -> dict:
    """Per joint over all bags: the share of the (not STALE) statuses that checked the WARN / the ERROR threshold."""
    covs = [s.coverage for s in scores if s.coverage]
    tot = {k: np.sum([c[k] for c in covs], axis=0) if covs else np.zeros(len(JOINTS))
           for k in ("statuses", "warn_checked", "error_checked")}
    n = np.maximum(tot["statuses"], 1)
    return {"statuses": np.asarray(tot["statuses"], int).tolist(),
            "warn_checked_fraction": np.round(tot["warn_checked"] / n, 3).tolist(),
            "error_checked_fraction": np.round(tot["error_checked"] / n, 3).tolist()}


def write_report(summary: dict, out_dir, name: str = "report") -> tuple[Path, Path]:
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    js = out_dir / f"{name}.json"
    js.write_text(json.dumps(summary, indent=1, default=_json_default))
    md = out_dir / f"{name}.md"
    md.write_text(markdown(summary, out_dir, md.parent))
    return md, js


def _json_default(o):
    if isinstance(o, np.bool_):
        return bool(o)
    if isinstance(o, (np.integer,)):
        return int(o)
    if isinstance(o, (np.floating,)):
        return float(o)
    if isinstance(o, np.ndarray):
        return o.tolist()
    return str(o)


def _fmt(v, nd=2, unit=""):
    if v is None:
        return "-"
    if isinstance(v, float):
        return f"{v:.{nd}f}{unit}"
    return f"{v}{unit}"


def markdown(s: dict, out_dir: Path, md_dir: Path) -> str:
    L = [f"# {s['title']}", ""]
    L.append(f"Estimator: **{s.get('estimator') or '?'}**" + (f" ({s['model_path']})" if s.get("model_path") else "")
             + f"; {len(s['bags'])} bag(s), {s['total_duration_min']:.1f} min replayed, {s['healthy_min']:.1f} min "
             f"healthy, {s['faults_total']} faults.")
    over = (s.get("run") or {}).get("overrides")
    if over:  # a candidate setting, not the node's defaults: say which
        L += ["", f"Node parameters over the defaults ({s['run'].get('params_file')}): "
              + "; ".join(f"`{k}` {v}" for k, v in over.items()) + "."]
    L += ["", "## Acceptance", "", "| criterion | result | |", "|---|---|---|"]
    for k, c in s["criteria"].items():
        detail = ", ".join(f"{a}: {b}" for a, b in c.items() if a not in ("pass", "missed"))
        if c.get("missed"):
            detail += "; missed: " + "; ".join(c["missed"])
        L.append(f"| {k.replace('_', ' ')} | {'PASS' if c['pass'] else 'FAIL'} | {detail} |")
    L += ["", "## Faults by kind", "", "Detected: WARN or ERROR on the faulty joint (STALE for a dropout); delay from "
          "the fault's start to the alarm on /diagnostics. Seen by the camera: an alarm with the camera's evidence (an "
          "absolute threshold, or a step the camera did not follow), not only the encoder's implausible jump "
          f"(\"{JUMP_ONLY}\"). Detection counts only an alarm raised while the fault lasts; an alarm raised after it "
          "is a false one. Alarm share: the median share of the fault's "
          "duration with the alarm up; after the end: the longest an alarm raised during a fault stayed up after it.",
          "", "| kind | faults | detected | rate | delay median (s) | delay max (s) | reached ERROR | seen by the "
          "camera | alarm share | after the end max (s) |", "|---|---|---|---|---|---|---|---|---|---|"]
    for k, v in s["faults_by_kind"].items():
        if v["count"]:
            L.append(f"| {k} | {v['count']} | {v['detected']} | {_fmt(v['detection_rate'])} | "
                     f"{_fmt(v['delay_median_s'])} | {_fmt(v['delay_max_s'])} | {v['error_detected']} | "
                     f"{v.get('camera_detected', '-')} | {_fmt(v.get('alarm_share_median'))} | "
                     f"{_fmt(v.get('alarm_after_end_max_s'))} |")
    req = s["criteria"].get("offsets_detected_within_1s", {})
    ck = {True: [], False: []}
    for f in s["faults"]:
        if f.get("warn_checked_fraction") is not None:
            ck[bool(f["detected"])].append(f["warn_checked_fraction"])
    if ck[True] or ck[False]:
        L += ["", "WARN checked: the share of a fault's joint statuses (during the fault and 1 s after) that compared "
              "the estimate with the encoder against the WARN threshold (the others checked the ERROR threshold "
              "only, the estimate too vague for WARN, or could not check the joint at all). Median over the faults "
              f"(not dropouts): detected {_fmt(float(np.median(ck[True])) if ck[True] else None)}, "
              f"missed {_fmt(float(np.median(ck[False])) if ck[False] else None)}."
              + (f" The {len(req.get('missed', []))} offsets required within 1 s but not detected so have their "
                 "shares in the acceptance table above." if req.get("missed") else "")]
    cov = s.get("coverage")
    if cov and sum(cov["statuses"]):
        L += ["", "## Coverage", "", "Share of each joint's statuses (not STALE) in which the monitor compared the "
              "estimate with the encoder: the rest said the joint cannot be checked now (its estimate too vague "
              "for the threshold) or had no encoder value.", "", "| | " + " | ".join(JOINTS) + " |",
              "|---|" + "---:|" * len(JOINTS),
              "| WARN threshold checked | " + " | ".join(f"{v:.2f}" for v in cov["warn_checked_fraction"]) + " |",
              "| ERROR threshold checked | " + " | ".join(f"{v:.2f}" for v in cov["error_checked_fraction"]) + " |",
              "| statuses | " + " | ".join(str(v) for v in cov["statuses"]) + " |"]
    fa = s["false_alarms"]
    L += ["", "## False alarms on healthy stretches", "",
          f"{fa['warn_or_error']} alarms (WARN or worse; {_fmt(fa['warn_or_error_per_minute'], 3)} per minute), "
          f"{fa['error']} of them reaching ERROR, {fa['error_time_on_healthy_s']:.1f} s at ERROR; "
          f"{len(s['isolation_errors'])} alarms on other joints during faults. "
          f"{fa.get('after_a_fault_end', 0)} of the {fa['warn_or_error']} began within {AFTER_END_S:g} s after a "
          "fault on the same joint ended (the encoder's jump back to the truth, not seen as a return)."]
    if fa["list"]:
        L += ["", "| bag | joint | t (s) | lasted (s) | worst level | occluded | after the end of |",
              "|---|---|---|---|---|---|---|"]
        L += [f"| {a['bag']} | {a['joint']} | {a['t']:.2f} | {a['duration_s']:.2f} | {a['level']} | {a['occluded']} | "
              f"{a.get('after_fault') or '-'} |" for a in fa["list"][:40]]
    L += ["", "## Estimation error (deg, |estimate - truth| at every estimate)", "",
          "| joint | RMSE | MAE | p95 | max | RMSE occluded |", "|---|---|---|---|---|---|"]
    ea, eo = s["estimation_error_deg"]["all"], s["estimation_error_deg"].get("occluded", {})
    for n in JOINTS:
        if n in ea:
            L.append(f"| {n} | {ea[n]['rmse']:.2f} | {ea[n]['mae']:.2f} | {ea[n]['p95']:.2f} | {ea[n]['max']:.2f} | "
                     f"{_fmt(eo.get(n, {}).get('rmse'))} |")
    if s["occlusions"]:
        L += ["", "## Occlusions", "", "| bag | window (s) | target | low-confidence fraction | first low (s) | "
              "ERROR | visibility before -> during |", "|---|---|---|---|---|---|---|"]
        for o in s["occlusions"]:
            v = o.get("visibility") or {}
            vis = f"{v.get('before')} -> {v.get('during')}" if v else "-"
            L.append(f"| {o['bag']} | {o['start']:.1f}-{o['end']:.1f} | {o['target']} | "
                     f"{o['low_confidence_fraction']:.2f} | {_fmt(o['first_low_confidence_s'])} | "
                     f"{'yes' if o['any_error'] else 'no'} | {vis} |")
    L += ["", "## Every fault", "", "| bag | kind | joint | window (s) | size | detected | delay (s) | "
          "ERROR delay (s) | camera delay (s) | max encoder error (deg) | alarm share | after the end (s) |",
          "|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for f in s["faults"][:400]:
        L.append(f"| {f['bag']} | {f['kind']} | {f['joint_name']} | {f['start']:.1f}-{f['end']:.1f} | "
                 f"{_fmt(f['size'], 1)} {f['unit']} | {'yes' if f['detected'] else 'NO'} | {_fmt(f['delay_s'])} | "
                 f"{_fmt(f.get('error_delay_s'))} | {_fmt(f.get('camera_delay_s'))} | "
                 f"{_fmt(f.get('max_encoder_error_deg'), 1)} | {_fmt(f.get('alarm_share'))} | "
                 f"{_fmt(f.get('alarm_after_end_s'))} |")
    plots = [p for b in s["bags"] for p in b["plots"]]
    if plots:
        L += ["", "## Plots", ""]
        for p in plots[:40]:
            rel = Path(p).relative_to(md_dir) if Path(p).is_relative_to(md_dir) else Path(p)
            L.append(f"![{Path(p).stem}]({rel.as_posix()})")
    return "\n".join(L) + "\n"


# --------------------------------------------------------------------------------------
# plots
# --------------------------------------------------------------------------------------
def _with_gaps(t, y, factor: float = 3.0):
    """(t, y) with a NaN inserted wherever samples are missing, so lines do not bridge dropouts."""
    t, y = np.asarray(t, float), np.asarray(y, float)
    if len(t) < 3:
        return t, y
    dt = np.diff(t)
    gap = np.flatnonzero(dt > factor * np.median(dt))
    return np.insert(t, gap + 1, np.nan), np.insert(y, gap + 1, np.nan)


def plot_bag(sc: BagScore, gt: dict, ds: DiagSeries, truth, enc, est, out_dir: Path) -> list[str]:
    try:
        import matplotlib
        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:  # the plots are optional
        return []
    out_dir.mkdir(parents=True, exist_ok=True)
    safe = "".join(c if c.isalnum() or c in "-_" else "_" for c in sc.name)
    colors = {WARN: "#f5c542", ERROR: "#e0403a", STALE: "#9a9a9a"}
    fig, axes = plt.subplots(6, 1, figsize=(13, 13), sharex=True)
    (tt, qt), (te, qe), (ts_, qs) = truth, enc, est
    edges = np.append(ds.t, sc.duration) if len(ds.t) else np.zeros(0)
    for j, ax in enumerate(axes):
        for k in range(len(ds.t)):
            lv = int(ds.level[k, j])
            if lv in colors:
                ax.axvspan(edges[k], max(edges[k], edges[k + 1]), color=colors[lv], alpha=0.35, lw=0)
        for f in gt["faults"]:
            if f["joint"] == "all" or int(f["joint"]) - 1 == j:
                ax.axvspan(f["start"], f["end"], fill=False, hatch="//", edgecolor="#5050a0", lw=0.8)
                ax.text(f["start"], 1.0, f" {f['kind']}", transform=ax.get_xaxis_transform(), fontsize=7, va="top",
                        color="#303080")
        for o in gt["occlusions"]:
            if j + 1 in o["joints"]:
                ax.axvspan(o["start"], o["end"], ymin=0, ymax=0.06, color="#9040c0", alpha=0.8, lw=0)
        # all three wrapped to [-180, 180) deg, as the node publishes them: one pose, one value
        ax.plot(tt, np.degrees(_wrap(qt[:, j])), color="k", lw=1.2, label="truth")
        ax.plot(*_with_gaps(te, np.degrees(_wrap(qe[:, j]))), color="#1f6fd0", lw=0.9, label="encoder")
        if len(ts_):
            ax.plot(ts_, np.degrees(_wrap(qs[:, j])), ".", color="#f08020", ms=2.0, label="estimate")
        ax.set_ylabel(f"{JOINTS[j]} (deg)", fontsize=8)
        ax.set_xlim(0, sc.duration)
        ax.tick_params(labelsize=7)
        ax.grid(alpha=0.3)
    axes[0].legend(loc="upper right", fontsize=7, ncol=3)
    axes[-1].set_xlabel("time (s)")
    fig.suptitle(f"{sc.name}: encoder, estimate and truth; bands: WARN (yellow), ERROR (red), STALE (grey); "
                 "hatched: injected fault; purple: occlusion", fontsize=9)
    fig.tight_layout()
    p1 = out_dir / f"{safe}_timeline.png"
    fig.savefig(p1, dpi=80)
    plt.close(fig)
    out = [str(p1)]
    if sc.errors_deg is not None:
        fig, axes = plt.subplots(6, 1, figsize=(13, 9), sharex=True)
        for j, ax in enumerate(axes):
            ax.plot(sc.error_t, sc.errors_deg[:, j], lw=0.8, color="#303030")
            if math.isfinite(ds.warn_deg[j]):
                ax.axhline(ds.warn_deg[j], color=colors[WARN], lw=1)
                ax.axhline(ds.error_deg[j], color=colors[ERROR], lw=1)
            ax.set_ylabel(f"a{j + 1} err", fontsize=8)
            ax.set_xlim(0, sc.duration)
            ax.tick_params(labelsize=7)
            ax.grid(alpha=0.3)
        axes[-1].set_xlabel("time (s)")
        fig.suptitle(f"{sc.name}: |estimate - truth| (deg); lines: WARN and ERROR thresholds", fontsize=9)
        fig.tight_layout()
        p2 = out_dir / f"{safe}_error.png"
        fig.savefig(p2, dpi=80)
        plt.close(fig)
        out.append(str(p2))
    return out


def score(pairs, out_dir, *, name: str = "report", title: str = "fault detection", plots: bool = True,
          **kw) -> tuple[dict, Path, Path]:
    """Score ``[(scenario_bag, recording), ...]`` and write ``out_dir/<name>.{json,md}`` (+ PNGs)."""
    out_dir = Path(out_dir)
    scores = [score_bag(b, r, out_dir=out_dir, plots=plots, **kw) for b, r in pairs]
    s = summarize(scores, title=title)
    md, js = write_report(s, out_dir, name)
    return s, md, js


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m offline.bags.score", description=__doc__.split("\n\n")[0])
    ap.add_argument("--bag", action="append", required=True, help="scenario bag (repeat for several)")
    ap.add_argument("--recording", action="append", required=True, help="recording of the replay of each --bag")
    ap.add_argument("--out", required=True, help="report folder")
    ap.add_argument("--name", default="report")
    ap.add_argument("--no-plots", action="store_true")
    a = ap.parse_args(argv)
    if len(a.bag) != len(a.recording):
        ap.error("give one --recording per --bag")
    s, md, js = score(list(zip(a.bag, a.recording, strict=True)), a.out, name=a.name, plots=not a.no_plots)
    print(f"{md}\n{js}\n{'PASS' if s['pass'] else 'FAIL'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
