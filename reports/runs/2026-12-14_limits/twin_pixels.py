"""How much of the image the image twins change, against the small errors issue 5's targets allow.

For fresh evaluation renders (the training randomization, full 640x480 camera), the scene is drawn
once and rendered, without the sensor noise, at the true pose, at its wrist twin and shoulder twin
(`RobotModel.wrist_flip`, `shoulder_twin`), and at the true pose with one joint off by the issue's
RMSE target for it. Per render pair: pixels whose robot-or-not label changes (silhouette), pixels
whose link label changes, pixels whose colour changes by more than 8/255 in any channel.

Usage (repository root): PYTHONPATH=. python reports/runs/2026-12-14_limits/twin_pixels.py N SEED OUT.npz
"""

import sys

import numpy as np

from armpose_ros.metadata import ModelMetadata
from training.evaluate import TestRenderer

TARGET_DEG = (1.5, 1.5, 2.0, 4.0, 4.0, 8.0)  # issue 5, link visibility > 90 %


def diff(a, b):
    """(silhouette, link label, colour) changed pixel counts between two frames of one scene."""
    sil = ((a.mask > 0) != (b.mask > 0)).sum()
    lab = (((a.mask > 0) | (b.mask > 0)) & (a.mask != b.mask)).sum()
    col = (np.abs(a.rgb.astype(np.int16) - b.rgb.astype(np.int16)).max(-1) > 8).sum()
    return sil, lab, col


def capture_scenes(gen):
    """Wrap the generator's renderer so each image's camera and scene are kept (``grab``) for
    rendering the same scene at other poses with the returned original ``render``."""
    grab = {}
    render = gen.renderer.render

    def capture(q, camera, scene=None, link_frames=None):
        grab.update(camera=camera, scene=scene)
        return render(q, camera, scene, link_frames)

    gen.renderer.render = capture
    return render, grab


def main(n: int, seed: int, out: str):
    md = ModelMetadata.load("models/kr6r900sixx.json")
    ren = TestRenderer(md.tool.name, seed)
    gen, robot = ren.gen, md.robot
    render, grab = capture_scenes(gen)
    keys = ["wrist", "shoulder"] + [f"target_j{j + 1}" for j in range(6)]
    res = {k: np.full((n, 3), -1, dtype=np.int64) for k in keys}
    vis, qs, robot_px = np.zeros((n, 7)), np.zeros((n, 6)), np.zeros(n, dtype=np.int64)
    for i in range(n):
        s = gen.make(i)
        q, cam, scene = s["q"], grab["camera"], grab["scene"]
        vis[i], qs[i] = s["visibility"], q
        base = render(q, cam, scene)
        robot_px[i] = (base.mask > 0).sum()
        alts = {"wrist": robot.wrist_flip(q), "shoulder": robot.shoulder_twin(q)}
        for j in range(6):
            qj = q.copy()
            qj[j] += np.radians(TARGET_DEG[j])
            alts[f"target_j{j + 1}"] = qj
        for k, qa in alts.items():
            if qa is not None:
                res[k][i] = diff(base, render(qa, cam, scene))
        if i % 50 == 0:
            print(i, {k: res[k][i].tolist() for k in ("wrist", "shoulder", "target_j1", "target_j4")}, flush=True)
    np.savez(out, vis=vis, q=qs, robot_px=robot_px, **res)
    ren.close()


if __name__ == "__main__":
    main(int(sys.argv[1]), int(sys.argv[2]), sys.argv[3])
