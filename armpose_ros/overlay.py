"""The operator view (the paper's GUI): camera image, estimated and encoder skeletons, per-joint bars.

Pure numpy + OpenCV.  Skeletons are the link frame origins of the kinematic chain
projected with the calibrated camera: the camera estimate in cyan, the encoder
reading in white (dashed where an encoder value is missing).  A panel in the
top-left corner has one bar per joint: its length is the discrepancy relative to
the joint's ERROR threshold, its colour the joint's level (green OK, amber WARN,
red ERROR, grey STALE or not checked: low confidence, thresholds off, no encoder value), then the level
word and the reason in short (``joint_label``).  The image stamp is written in the top-right corner.
All colours are RGB.
"""
from __future__ import annotations

import numpy as np

from .monitor import Check, JointReport, Level, RaisedBy

GREEN, AMBER, RED, GREY = (40, 200, 60), (255, 170, 0), (230, 30, 30), (150, 150, 150)
CYAN, WHITE, YELLOW = (0, 220, 255), (255, 255, 255), (255, 230, 0)
LEVEL_COLOUR = {Level.OK: GREEN, Level.WARN: AMBER, Level.ERROR: RED, Level.STALE: GREY}


_RAISED = {RaisedBy.CAMERA: "threshold", RaisedBy.STEP: "step check", RaisedBy.ENCODER_JUMP: "encoder jump",
           RaisedBy.EVIDENCE: "evidence"}
_UNCHECKED = {Check.LOW_CONFIDENCE: "low confidence", Check.THRESHOLDS_OFF: "not checked",
              Check.NO_ENCODER: "no encoder value", Check.STALE: "stale"}


def joint_label(r: JointReport) -> str:
    """The level word and the reason in short, e.g. 'ERROR step check', 'OK not checked', 'WARN held, low
    confidence' (from the report's data, not its message)."""
    why = _RAISED.get(r.raised_by, "")
    if r.held:
        why = "held, " + _UNCHECKED.get(r.check, "not checked")
    elif not why and not r.checked:
        why = _UNCHECKED.get(r.check, "not checked")
    return f"{r.level.name} {why}".strip()


def bar_colour(r: JointReport) -> tuple[int, int, int]:
    """The level's colour where the joint was compared or raised; grey where an OK was no comparison."""
    return LEVEL_COLOUR[r.level] if r.checked or r.level != Level.OK else GREY


def skeleton_pixels(robot, camera, q) -> tuple[np.ndarray, list[tuple[int, int]]]:
    """Pixels (L, 2) of the link frame origins at q (NaN behind the camera) and the parent-child edges."""
    T = robot.link_frames(np.asarray(q, dtype=float))
    uv = camera.project(T[:, :3, 3]).uv
    edges = [(int(p), i) for i, p in enumerate(robot.parent_index) if p >= 0]
    return uv, edges


def _draw_skeleton(img, uv, edges, colour, thickness=2):
    import cv2

    for a, b in edges:
        pa, pb = uv[a], uv[b]
        if np.all(np.isfinite(pa)) and np.all(np.isfinite(pb)) and np.abs(np.r_[pa, pb]).max() < 1e5:
            cv2.line(img, tuple(int(round(v)) for v in pa), tuple(int(round(v)) for v in pb), colour, thickness,
                     cv2.LINE_AA)
    for p in uv:
        if np.all(np.isfinite(p)) and np.abs(p).max() < 1e5:
            cv2.circle(img, (int(round(p[0])), int(round(p[1]))), thickness + 2, colour, -1, cv2.LINE_AA)


def draw_overlay(image_rgb: np.ndarray, robot, camera, q_estimate, q_encoder=None,
                 reports: list[JointReport] | None = None, points=None, kept=None, status_text: str = "",
                 stamp: float | None = None) -> np.ndarray:
    """A copy of the image with the skeletons, the predicted points, the per-joint bars and the image ``stamp``
    (s) drawn on it."""
    import cv2

    img = np.ascontiguousarray(image_rgb, dtype=np.uint8).copy()
    if points is not None:
        pr = camera.project(np.asarray(points, dtype=float))
        ok = pr.in_image
        if kept is not None:
            ok = ok & np.asarray(kept, bool)
        uv = pr.uv[ok].astype(int)
        for du in (-1, 0):  # a 2x2 dot a point, in one indexed write each (a Python loop over them costs ms)
            for dv in (-1, 0):
                img[np.clip(uv[:, 1] + dv, 0, None), np.clip(uv[:, 0] + du, 0, None)] = YELLOW
    if q_encoder is not None:
        qe = np.asarray(q_encoder, dtype=float)
        if np.all(np.isfinite(qe)):
            uv, edges = skeleton_pixels(robot, camera, qe)
            _draw_skeleton(img, uv, edges, WHITE, 2)
    if q_estimate is not None and np.all(np.isfinite(q_estimate)):
        uv, edges = skeleton_pixels(robot, camera, q_estimate)
        _draw_skeleton(img, uv, edges, CYAN, 2)
    if reports:
        _draw_bars(img, reports)
    if stamp is not None:
        text = f"stamp {stamp:.3f} s"
        (w, _h), _ = cv2.getTextSize(text, cv2.FONT_HERSHEY_SIMPLEX, 0.45, 1)
        cv2.putText(img, text, (img.shape[1] - w - 8, 18), cv2.FONT_HERSHEY_SIMPLEX, 0.45, WHITE, 1, cv2.LINE_AA)
    if status_text:
        cv2.putText(img, status_text, (8, img.shape[0] - 10), cv2.FONT_HERSHEY_SIMPLEX, 0.45, WHITE, 1, cv2.LINE_AA)
    return img


def _draw_bars(img, reports: list[JointReport]):
    import cv2

    x0, y0, row, bar_w = 8, 8, 18, 120
    h = row * (len(reports) + 1) + 8
    panel = img[y0 - 4:y0 + h, x0 - 4:x0 + 400]
    panel[:] = (panel * 0.35).astype(np.uint8)  # darken for contrast
    y = y0 + len(reports) * row + row - 3
    cv2.putText(img, "camera", (x0, y), cv2.FONT_HERSHEY_SIMPLEX, 0.4, CYAN, 1, cv2.LINE_AA)
    cv2.putText(img, "encoder", (x0 + 60, y), cv2.FONT_HERSHEY_SIMPLEX, 0.4, WHITE, 1, cv2.LINE_AA)
    cv2.putText(img, "|d| / ERROR threshold", (x0 + 130, y), cv2.FONT_HERSHEY_SIMPLEX, 0.4, GREY, 1, cv2.LINE_AA)
    for k, r in enumerate(reports):
        y = y0 + k * row
        colour = bar_colour(r)
        frac = 0.0
        if np.isfinite(r.discrepancy) and np.isfinite(r.error) and r.error > 0:
            frac = min(1.0, float(r.discrepancy / r.error))
        cv2.rectangle(img, (x0 + 40, y + 2), (x0 + 40 + bar_w, y + row - 4), GREY, 1)
        if frac > 0:
            cv2.rectangle(img, (x0 + 40, y + 2), (x0 + 40 + max(1, int(frac * bar_w)), y + row - 4), colour, -1)
        if np.isfinite(r.warn) and np.isfinite(r.error):  # WARN mark
            xw = x0 + 40 + int(min(1.0, r.warn / r.error) * bar_w)
            cv2.line(img, (xw, y + 1), (xw, y + row - 3), AMBER, 1)
        label = r.name.replace("joint_", "").upper()
        cv2.putText(img, label, (x0, y + row - 5), cv2.FONT_HERSHEY_SIMPLEX, 0.42, colour, 1, cv2.LINE_AA)
        text = ("--" if not np.isfinite(r.discrepancy) else f"{np.degrees(r.discrepancy):5.1f} deg") + \
            "  " + joint_label(r)
        cv2.putText(img, text, (x0 + 46 + bar_w, y + row - 5), cv2.FONT_HERSHEY_SIMPLEX, 0.38, WHITE, 1, cv2.LINE_AA)
