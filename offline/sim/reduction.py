"""Vertex reduction (paper section IV): from the dense home cloud to about 1 % of its vertices.

Offline.  Three stages, each counted in the report:

0. **Spatial pre-subsample** (not in the paper; it only makes step 1 cheap): one vertex per
   occupied ``voxel`` cube per link (the first in mesh order).  Neighbouring vertices closer
   than a centimetre are near-duplicates for every purpose here.
1. **Pearson correlation**: over a database of random poses, the Pearson correlation of the
   vertex coordinates; of every group of highly dependent vertices (|r| > ``pearson_threshold``)
   one is kept, greedily, the vertex with the largest motion first.  Done per link (18k x 18k
   at once would not fit, and points of different links are never redundant for the fit: they
   decide different joints).  The coordinates are taken in the frames that matter for the
   link: for a link moved by joint k, the frame before each of the joints 1..k (joint 1's is the
   base frame); each frame's centred coordinate series is normalised, and the correlation of
   two vertices is the mean over these frames.  In the base frame alone every wrist point is
   correlated > 0.99 with every other, because the big joints dominate their motion, so the
   links that decide joints 5 and 6 would collapse to a handful of points; in the frame before
   the link's own joint, two points are dependent when they lie at the same azimuth about that
   axis (then one only scales the other's signal), which is exactly the redundancy of the
   one-axis fit.  Requiring the dependency in every frame keeps the points that differ in how
   the upstream joints see them (e.g. along the tool, the lever arm about axis 5).
   ``base_link`` does not move: its vertices have no correlation to compute and no joint to
   decide, so ``base_points`` of them are kept by farthest-point sampling (the network still
   has a base to predict).
2. **Wrapper feature selection**: greedy backward elimination in batches, judged by the pose
   estimator itself.  Each round draws ``wrapper_poses`` random poses and their clouds with the
   evaluation's noise (``noise`` Gaussian on every point, ``outlier_fraction`` outliers), and in
   ``occluded_share`` of them the whole wrist (the links from joint 4, 5 or 6 on) replaced by
   garbage, as when it is hidden; fresh clouds every round, so that the selection does not learn
   one draw of the noise.  ``PoseFitter`` (paper mode: estimator + optimizer) fits every cloud
   with the current points.  From each fit (the points the optimizer kept, their robust weights,
   the Jacobian at the fitted pose) the cost of removing each point is computed exactly by a
   rank-3 downdate of the fit's information matrix: the relative rise of each joint's variance
   (:func:`removal_cost`).  This is the leave-one-out that a wrapper measures, by the delta
   method instead of one refit per point and pose: refitting hundreds of subsets and comparing
   their empirical errors was tried first and is hopeless at this scale, because removing one of
   hundreds of points changes the error far less than the error varies over a few dozen poses.
   Each joint counts by its relative loss (in plain degrees joint 6 would decide alone).  The
   points whose removal costs least, averaged over the poses, are removed, ``round_fraction``
   of the way to the target per round (at least ``min_round``), never below ``min_per_link`` on
   a moving link nor below ``min_tool`` tool points (joint 6 must stay solvable).

The result is written as JSON per tool (indices into the dense cloud, link names, the reduced
``P_initial``) for the model metadata, with a markdown report of the counts after each step and
the fitting error on noisy clouds for the dense, the Pearson and the final set (and, for
scale, a random subset of the dense cloud with the final set's count on every link).

CLI: ``python -m offline.sim.reduction --out models --report reports/reduction.md``.
"""
from __future__ import annotations

import argparse
import hashlib
import json
import math
import sys
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from armpose_ros.fitting import PoseFitter, corrupt
from armpose_ros.kinematics import RobotModel

FORMAT = "armpose_ros/keypoints"
VERSION = 1


@dataclass
class ReductionConfig:
    """Parameters of the reduction (lengths in m)."""

    seed: int = 0
    voxel: float = 0.01
    pearson_poses: int = 100
    pearson_threshold: float = 0.995
    base_points: int = 4
    target_fraction: float = 0.01  # of the deduplicated (dense) vertices
    min_per_link: int = 10
    min_tool: int = 10
    wrapper_poses: int = 128
    occluded_share: float = 0.3
    round_fraction: float = 0.1
    min_round: int = 4
    noise: float = 0.005
    outlier_fraction: float = 0.3
    eval_poses: int = 100
    eval_dense_poses: int = 30

    @staticmethod
    def fast() -> ReductionConfig:
        """A small configuration for tests (seconds)."""
        return ReductionConfig(voxel=0.03, pearson_poses=40, pearson_threshold=0.99, wrapper_poses=8,
                               round_fraction=0.5, min_round=4, eval_poses=10, eval_dense_poses=0,
                               min_per_link=6, min_tool=6)


@dataclass
class Selection:
    """The reduced keypoints of one tool and how they were obtained."""

    tool: str
    source_index: np.ndarray  # indices into the dense cloud, ascending
    labels: np.ndarray  # link index per keypoint
    P_initial: np.ndarray  # (m, 3)
    dense_count: int
    steps: dict  # counts after each step
    per_link: dict  # link name -> count, for each step
    errors: dict = field(default_factory=dict)  # set -> mode -> RMSE per joint (deg), ms per fit
    seconds: float = 0.0


# --- step 0 ---------------------------------------------------------------------------------
def voxel_subsample(P: np.ndarray, labels: np.ndarray, voxel: float) -> np.ndarray:
    """Indices (ascending) of the first vertex of each occupied voxel, per link."""
    if voxel <= 0:
        return np.arange(len(P))
    keys = np.concatenate([np.floor(P / voxel).astype(np.int64), labels[:, None].astype(np.int64)], axis=1)
    _, idx = np.unique(keys, axis=0, return_index=True)
    return np.sort(idx)


def farthest_points(P: np.ndarray, n: int) -> np.ndarray:
    """n indices spread over P by farthest-point sampling, from the point farthest from the centroid."""
    if n <= 0 or len(P) == 0:
        return np.zeros(0, dtype=int)
    n = min(n, len(P))
    sel = [int(np.argmax(np.linalg.norm(P - P.mean(axis=0), axis=1)))]
    d = np.linalg.norm(P - P[sel[0]], axis=1)
    for _ in range(n - 1):
        sel.append(int(np.argmax(d)))
        d = np.minimum(d, np.linalg.norm(P - P[sel[-1]], axis=1))
    return np.sort(np.array(sel))


# --- step 1 ---------------------------------------------------------------------------------
def _pre_frames_inv(model: RobotModel, q: np.ndarray) -> list[np.ndarray]:
    """Inverse of the frame before each actuated joint (parent frame times the joint origin), (B, 4, 4)."""
    T = model.link_frames(q)
    return [np.linalg.inv(T[:, model.link_index[j.parent]] @ j.origin) for j in model.revolute]


def pearson_select(model: RobotModel, P: np.ndarray, labels: np.ndarray, poses: np.ndarray,
                   threshold: float, base_points: int, min_per_link: int = 0) -> np.ndarray:
    """Step 1: indices into P kept by the per-link Pearson filter (see the module docstring).

    A link that keeps fewer than ``min_per_link`` vertices gets the least correlated of the
    others added, one by one, until it has them (or has no more).
    """
    X = model.pose_points(poses, P, labels)  # (B, n, 3) base frame
    inv = _pre_frames_inv(model, poses)
    k_of = model.link_joint[labels]
    keep = []
    for link in np.unique(labels):
        s = np.flatnonzero(labels == link)
        k = model.link_joint[link]
        if k < 0:
            keep.append(s[farthest_points(P[s], base_points)])
            continue
        blocks, motion = [], None
        for j in range(k + 1):
            Y = np.einsum("bij,bnj->bni", inv[j][:, :3, :3], X[:, s]) + inv[j][:, None, :3, 3]
            Y = (Y - Y.mean(axis=0)).transpose(1, 0, 2).reshape(len(s), -1)
            nrm = np.linalg.norm(Y, axis=1)
            blocks.append((Y / np.maximum(nrm, 1e-12)[:, None]).astype(np.float32))
            if j == k:
                motion = nrm  # how far the point moves with its own joint (its lever arm)
        F = np.concatenate(blocks, axis=1) / np.float32(math.sqrt(len(blocks)))
        C = F @ F.T  # mean over the frames of the Pearson correlation
        removed = np.zeros(len(s), dtype=bool)
        kept_here = []
        for i in np.argsort(-motion, kind="stable"):
            if removed[i]:
                continue
            kept_here.append(i)
            removed |= np.abs(C[i]) > threshold
        while len(kept_here) < min(min_per_link, len(s)):
            worst = np.abs(C[kept_here]).max(axis=0)
            worst[kept_here] = np.inf
            kept_here.append(int(np.argmin(worst)))
        keep.append(s[np.sort(np.array(kept_here, dtype=int))])
        assert np.all(k_of[s] == k)
    return np.sort(np.concatenate(keep))


# --- step 2 ---------------------------------------------------------------------------------
def angle_errors(q_est: np.ndarray, q_true: np.ndarray) -> np.ndarray:
    """Wrapped angle errors (rad)."""
    return np.remainder(q_est - q_true + np.pi, 2 * np.pi) - np.pi


def fit_errors(model: RobotModel, P: np.ndarray, labels: np.ndarray, clouds: np.ndarray, q_true: np.ndarray,
               mode: str = "paper", **fitter_kw) -> tuple[np.ndarray, float]:
    """Angle errors (B, dof) rad of PoseFitter on the clouds (B, m, 3), and seconds per fit."""
    fitter = PoseFitter(model, P, labels, mode=mode, **fitter_kw)
    E = np.empty((len(clouds), model.dof))
    t0 = time.process_time()
    for b in range(len(clouds)):
        E[b] = angle_errors(fitter.fit(clouds[b]).q, q_true[b])
    return E, (time.process_time() - t0) / max(1, len(clouds))


def occlude(clouds: np.ndarray, joint_of_point: np.ndarray, share: float, rng: np.random.Generator,
            first=(3, 4, 5)) -> np.ndarray:
    """In place: in a ``share`` of the clouds, every point of the links moved by joint k (a random one of
    ``first``, 0-based: joints 4-6) onwards is replaced by garbage, as when the wrist is hidden."""
    B = len(clouds)
    for b in np.flatnonzero(rng.random(B) < share):
        sel = joint_of_point >= rng.choice(first)
        lo, hi = clouds[b].min(axis=0), clouds[b].max(axis=0)
        clouds[b, sel] = lo + (hi - lo) * rng.random((int(sel.sum()), 3))
    return clouds


def removal_cost(fitter: PoseFitter, cloud: np.ndarray, scale=None) -> tuple[np.ndarray, np.ndarray]:
    """Run the fitter on one cloud; per point, the relative rise of each angle's variance if it were gone.

    From the fit: kept points, robust (Cauchy) weights w_i of their residuals, Jacobian J_i at the
    fitted pose, information H = sum w_i J_i^T J_i, covariance C = H^-1.  Removing point i gives
    C' = C + C J_i^T (I / w_i - J_i C J_i^T)^-1 J_i C (exact rank-3 downdate), so the cost of
    removing it is (C'_jj - C_jj) / C_jj per joint j, (m, dof); points the fitter dropped cost 0.
    Also returns the fitted q.
    """
    res = fitter.fit(cloud, mode="paper")
    c = fitter.refine_scale if scale is None else scale
    J = fitter.jacobian(res.q)  # (m, 3, dof)
    r = np.nan_to_num(res.residual, nan=0.0)
    w = np.where(res.kept, 1.0 / (1.0 + (r / c) ** 2), 0.0)
    H = np.einsum("i,iaj,iak->jk", w, J, J)
    dof = H.shape[0]
    C = np.linalg.inv(H + (1e-12 + 1e-10 * np.trace(H)) * np.eye(dof))
    G = J @ C  # (m, 3, dof)
    on = w > 0
    cost = np.zeros((len(w), dof))
    if on.any():
        Mi = np.eye(3) / w[on, None, None] - np.einsum("iaj,ibj->iab", G[on], J[on])
        # a point whose removal makes a joint unsolvable has M_i singular: its cost is effectively infinite
        Mi += 1e-12 * np.eye(3)
        X = np.linalg.solve(Mi, G[on])  # (n, 3, dof)
        cost[on] = np.einsum("iaj,iaj->ij", G[on], X) / np.diag(C)
    return np.maximum(cost, 0.0), res.q


def wrapper_select(model: RobotModel, P: np.ndarray, labels: np.ndarray, is_tool: np.ndarray, target: int,
                   cfg: ReductionConfig, rng: np.random.Generator, log=None) -> tuple[np.ndarray, list[dict]]:
    """Step 2: indices into P kept by backward elimination (see the module docstring)."""
    fixed = model.link_joint[labels] < 0  # base points: they never enter the fit, kept as they are
    links = [lk for lk in np.unique(labels) if model.link_joint[lk] >= 0]
    current = np.arange(len(P))
    history = []
    while True:
        movable = current[~fixed[current]]
        excess = len(movable) - (target - int(fixed[current].sum()))
        if excess <= 0:
            break
        # fresh poses and noise every round: the selection must not learn one draw of the noise
        q = model.random_poses(cfg.wrapper_poses, rng)
        clouds, _ = corrupt(model.pose_points(q, P[current], labels[current]), rng, noise=cfg.noise,
                            outlier_fraction=cfg.outlier_fraction)
        occlude(clouds, model.link_joint[labels[current]], cfg.occluded_share, rng)
        fitter = PoseFitter(model, P[current], labels[current], mode="paper")
        cost = np.zeros((len(current), model.dof))
        err = np.zeros((cfg.wrapper_poses, model.dof))
        for b in range(cfg.wrapper_poses):
            c, q_hat = removal_cost(fitter, clouds[b])
            cost += np.minimum(c, 1e6)
            err[b] = angle_errors(q_hat, q[b])
        # every joint counts by its relative loss (in plain degrees joint 6 would decide alone)
        score = cost.mean(axis=1) / cfg.wrapper_poses
        cnt = {lk: int(np.sum(labels[movable] == lk)) for lk in links}
        n_tool = int(is_tool[movable].sum())
        n_remove = min(excess, max(cfg.min_round, math.ceil(cfg.round_fraction * excess)))
        removed = []
        for j in np.argsort(score, kind="stable"):
            if len(removed) == n_remove:
                break
            i = current[j]
            if fixed[i] or cnt[labels[i]] <= cfg.min_per_link or (is_tool[i] and n_tool <= cfg.min_tool):
                continue
            removed.append(i)
            cnt[labels[i]] -= 1
            n_tool -= int(is_tool[i])
        if not removed:
            break
        current = np.setdiff1d(current, removed)
        rmse = np.degrees(np.sqrt(np.mean(err ** 2, axis=0)))
        history.append({"points": int(len(current)), "removed": len(removed),
                        "rmse_deg_before": rmse.round(3).tolist()})
        if log:
            log(f"  wrapper: {len(current)} points (removed {len(removed)}; RMSE before, deg: {rmse.round(2)})")
    return current, history


# --- the whole reduction ----------------------------------------------------------------------
def per_link_counts(model: RobotModel, labels: np.ndarray) -> dict:
    return {model.links[i]: int(np.sum(labels == i)) for i in np.unique(labels)}


def evaluate_sets(model: RobotModel, dense_P, dense_labels, sets: dict, cfg: ReductionConfig,
                  rng: np.random.Generator, log=None) -> dict:
    """RMSE per joint (deg) and ms per fit of both modes on noisy, corrupted clouds, per set.

    The same poses and the same noise draw (on the dense cloud) for every set; the dense set
    is evaluated on the first ``eval_dense_poses`` poses only (it is slow).
    """
    q = model.random_poses(cfg.eval_poses, rng)
    clouds, _ = corrupt(model.pose_points(q, dense_P, dense_labels), rng, noise=cfg.noise,
                        outlier_fraction=cfg.outlier_fraction)
    out = {}
    for name, idx in sets.items():
        n = cfg.eval_dense_poses if name == "dense" else cfg.eval_poses
        if n <= 0:
            continue
        out[name] = {"points": int(len(idx)), "poses": int(n)}
        for mode in ("paper", "refine"):
            E, sec = fit_errors(model, dense_P[idx], dense_labels[idx], clouds[:n][:, idx], q[:n], mode=mode)
            out[name][mode] = {"rmse_deg": np.degrees(np.sqrt(np.mean(E ** 2, axis=0))).round(4).tolist(),
                               "ms_per_fit": round(sec * 1e3, 3)}
        if log:
            log(f"  eval {name}: {out[name]}")
    return out


def reduce_tool(tool: str, cfg: ReductionConfig | None = None, log=None, evaluate: bool = True) -> Selection:
    """Run the reduction for one tool preset of the KR6."""
    from offline.sim.robot_mesh import kr6

    cfg = cfg or ReductionConfig()
    t0 = time.time()
    rng = np.random.default_rng(cfg.seed)
    desc, _tool, cloud = kr6(tool)
    model = desc.model
    P, L, part = cloud.P_initial, cloud.labels, cloud.part
    N = len(P)
    target = max(1, int(round(cfg.target_fraction * N)))
    steps = {"dense": N}
    per_link = {"dense": per_link_counts(model, L)}

    i0 = voxel_subsample(P, L, cfg.voxel)
    steps["voxel"] = len(i0)
    per_link["voxel"] = per_link_counts(model, L[i0])
    poses = model.random_poses(cfg.pearson_poses, rng)
    i1 = i0[pearson_select(model, P[i0], L[i0], poses, cfg.pearson_threshold, cfg.base_points,
                           max(cfg.min_per_link, cfg.min_tool))]
    steps["pearson"] = len(i1)
    per_link["pearson"] = per_link_counts(model, L[i1])
    if log:
        log(f"{tool}: dense {N}, voxel {len(i0)}, pearson {len(i1)}, target {target}")
    sub, history = wrapper_select(model, P[i1], L[i1], part[i1] == 1, target, cfg, rng, log=log)
    i2 = np.sort(i1[sub])
    steps["final"] = len(i2)
    per_link["final"] = per_link_counts(model, L[i2])
    steps["wrapper_rounds"] = len(history)
    errors = {}
    if evaluate:
        rnd = np.sort(np.concatenate([rng.choice(np.flatnonzero(L == lk), int(np.sum(L[i2] == lk)), replace=False)
                                      for lk in np.unique(L[i2])]))
        errors = evaluate_sets(model, P, L, {"dense": np.arange(N), "pearson": i1, "final": i2,
                                             "random (final's per-link counts)": rnd}, cfg, rng, log)
    return Selection(tool, i2, L[i2], P[i2], N, steps, per_link, errors, time.time() - t0)


def dense_checksum(P: np.ndarray) -> str:
    """sha1 of the dense cloud rounded to 1e-6 m: tells whether a selection still fits the meshes."""
    return hashlib.sha1(np.round(np.asarray(P, dtype=float), 6).tobytes()).hexdigest()


def selection_to_dict(sel: Selection, model: RobotModel, dense_P: np.ndarray, cfg: ReductionConfig) -> dict:
    return {
        "format": FORMAT, "version": VERSION, "tool": sel.tool, "robot": model.name,
        "dense_count": int(sel.dense_count), "dense_sha1": dense_checksum(dense_P),
        "source_index": sel.source_index.astype(int).tolist(),
        "labels": [model.links[i] for i in sel.labels],
        "P_initial": np.round(sel.P_initial, 9).tolist(),
        "steps": sel.steps, "per_link": sel.per_link, "errors": sel.errors,
        "config": asdict(cfg),
    }


def load_selection(path, model: RobotModel | None = None):
    """Read a keypoints JSON -> (Keypoints, dict).  With ``model`` the link names are checked."""
    from armpose_ros.metadata import Keypoints

    d = json.loads(Path(path).read_text())
    if d.get("format") != FORMAT:
        raise ValueError(f"{path}: not an {FORMAT} file")
    if model is not None:
        unknown = sorted(set(d["labels"]) - set(model.link_index))
        if unknown:
            raise ValueError(f"{path}: links {unknown} are not in robot '{model.name}'")
        labels = np.array([model.link_index[n] for n in d["labels"]], dtype=int)
    else:
        labels = np.zeros(len(d["labels"]), dtype=int)
    return Keypoints(np.asarray(d["P_initial"], dtype=float), labels, np.asarray(d["source_index"], dtype=int)), d


# --- report -----------------------------------------------------------------------------------
def _fmt_row(v) -> str:
    return " | ".join(f"{x:.2f}" for x in v)


def report_markdown(selections: list[Selection], cfg: ReductionConfig, model: RobotModel) -> str:
    J = [f"A{i + 1}" for i in range(model.dof)]
    lines = ["# Vertex reduction (paper section IV)", "",
             "Generated by `python -m offline.sim.reduction --out models --report reports/reduction.md` "
             "(method in the docstring of `offline/sim/reduction.py`); the selections are "
             "`models/keypoints_<tool>.json` (indices into the deduplicated dense cloud of "
             "`offline.sim.robot_mesh`).", "",
             "Steps: **voxel** one vertex per 1 cm cube per link (only to make the next step cheap); "
             "**pearson** per link, of the vertices whose coordinate series over random poses correlate above "
             f"{cfg.pearson_threshold} (mean over the frames before each joint that moves the link), the one that "
             f"moves most is kept; base_link, which never moves, keeps {cfg.base_points} spread points; "
             "**final** wrapper backward elimination to "
             f"{cfg.target_fraction:.0%} of the dense count, judged by `PoseFitter` on noisy, corrupted clouds "
             f"({cfg.wrapper_poses} fresh poses per round, {cfg.occluded_share:.0%} of them with the wrist hidden): "
             "the points whose removal raises the fitted angles' variance least go first, at least "
             f"{cfg.min_per_link} per moving link and {cfg.min_tool} on the tool.", "",
             "Notes: in the base frame alone the wrist links' vertices all correlate > 0.99 (the big joints "
             "dominate their motion), so a base-frame Pearson step would leave links 5 and 6 a handful of points; "
             "hence the per-joint frames.  A wrapper that refits random subsets and compares their empirical errors "
             "was tried first: at a few dozen poses per subset its ranking was no better than chance, so the "
             "leave-one-out is computed from each fit instead (exact rank-3 downdate of the fit's information).  "
             "Links 1 and 2 end at the minimum: joints 1-3 are decided mostly by the long forearm and wrist "
             "points, and when the wrist is hidden by links 3 and 4 (see the wrist rows of "
             "`benchmarks/results/fitting.md`).", "",
             f"Noise model of the evaluations: Gaussian {cfg.noise * 1000:.0f} mm per coordinate on every point, "
             f"{cfg.outlier_fraction:.0%} of the points replaced by outliers (half displaced 5-50 cm, half uniform "
             "in the workspace); `PoseFitter` defaults; the same poses and noise draw for every set. "
             "RMSE in degrees over random poses within the joint limits.", ""]
    for sel in selections:
        s = sel.steps
        lines += [f"## Tool `{sel.tool}`", "",
                  "| step | vertices | share of dense |", "|---|---:|---:|"]
        for k in ("dense", "voxel", "pearson", "final"):
            lines.append(f"| {k} | {s[k]} | {100.0 * s[k] / s['dense']:.2f} % |")
        lines += ["", f"Wrapper rounds: {s.get('wrapper_rounds', 0)}; time {sel.seconds:.0f} s.", "",
                  "Points per link:", "", "| link | " + " | ".join(("dense", "voxel", "pearson", "final")) + " |",
                  "|---|---:|---:|---:|---:|"]
        for link in sel.per_link["dense"]:
            lines.append(f"| {link} | " + " | ".join(str(sel.per_link[k].get(link, 0))
                                                     for k in ("dense", "voxel", "pearson", "final")) + " |")
        if sel.errors:
            lines += ["", "Fitting error on noisy, corrupted clouds (RMSE, deg):", "",
                      "| set | points | poses | mode | " + " | ".join(J) + " | ms/fit |",
                      "|---|---:|---:|---|" + "---:|" * (model.dof + 1)]
            for name, e in sel.errors.items():
                for mode in ("paper", "refine"):
                    lines.append(f"| {name} | {e['points']} | {e['poses']} | {mode} | {_fmt_row(e[mode]['rmse_deg'])} "
                                 f"| {e[mode]['ms_per_fit']:.1f} |")
        lines.append("")
    lines += ["Timings are process CPU time on the development machine (2 shared cores), for orientation only; "
              "see `benchmarks/results/fitting.md` for the runtime benchmark.", ""]
    return "\n".join(lines)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--out", required=True, help="folder for keypoints_<tool>.json")
    ap.add_argument("--report", default=None, help="markdown report path (default: <out>/reduction.md)")
    ap.add_argument("--tools", nargs="+", default=["none", "gripper"])
    ap.add_argument("--fast", action="store_true", help="the small test configuration")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--no-eval", action="store_true", help="skip the dense / Pearson / final evaluation")
    args = ap.parse_args(argv)
    from offline.sim.robot_mesh import kr6

    cfg = ReductionConfig.fast() if args.fast else ReductionConfig()
    cfg.seed = args.seed
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)

    def log(msg):
        print(msg, file=sys.stderr, flush=True)

    sels = []
    for tool in args.tools:
        sel = reduce_tool(tool, cfg, log=log, evaluate=not args.no_eval)
        desc, _, cloud = kr6(tool)
        path = out / f"keypoints_{tool}.json"
        d = selection_to_dict(sel, desc.model, cloud.P_initial, cfg)
        # one key per line, values compact: small and diff-friendly
        path.write_text("{\n" + ",\n".join(f" {json.dumps(k)}: {json.dumps(v)}" for k, v in d.items()) + "\n}\n")
        log(f"wrote {path}: {sel.steps}")
        sels.append(sel)
    report = Path(args.report) if args.report else out / "reduction.md"
    report.parent.mkdir(parents=True, exist_ok=True)
    report.write_text(report_markdown(sels, cfg, kr6(args.tools[0])[0].model))
    log(f"wrote {report}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
