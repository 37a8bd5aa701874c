"""Reading synthetic datasets written by :mod:`offline.sim.datagen`, and the ``P_ref`` targets.

Shards are compressed ``.npz`` files; ``np.load`` decompresses a member only when it is
read, so :meth:`SyntheticDataset.labels` reads the small label arrays of every shard
without touching the images.

The network's targets are not stored: :func:`targets` computes ``P_ref`` (paper eq. 2-3)
for any subset of the dense cloud's points (``keypoint_index``) from the stored joint
angles, in each of the n viewpoint frames, so the vertex reduction can choose keypoints
after the images are rendered.
"""
from __future__ import annotations

import json
from functools import lru_cache
from pathlib import Path

import numpy as np

from armpose_ros.viewpoints import default_viewpoints, stack_T_V, to_viewpoints

LABEL_KEYS = ("q", "visibility", "K", "T_base_camera", "index", "n_distractors", "n_occluders")
FOVEA_KEYS = ("fovea_R", "fovea_z0")  # fovea datasets (config fovea.enabled): the fovea in the calibrated camera


class SyntheticDataset:
    """Random access to a dataset folder (``manifest.json`` + shards); the last shard read is cached."""

    def __init__(self, root):
        self.root = Path(root)
        mpath = self.root / "manifest.json"
        if not mpath.is_file():
            raise FileNotFoundError(f"no manifest.json in {self.root} (not a dataset, or generation not finished)")
        self.manifest = json.loads(mpath.read_text())
        if self.manifest.get("format") != "armpose-synthetic-v1":
            raise ValueError(f"{mpath}: unknown dataset format {self.manifest.get('format')!r}")
        self.shards = self.manifest["shards"]
        self.starts = np.array([s["start"] for s in self.shards], dtype=np.int64)
        self.counts = np.array([s["count"] for s in self.shards], dtype=np.int64)
        self._cache: tuple[int, dict] | None = None

    def __len__(self) -> int:
        return int(self.counts.sum())

    @property
    def image_size(self) -> tuple[int, int]:
        return self.manifest["image"]["width"], self.manifest["image"]["height"]

    def shard(self, k: int, keys=None) -> dict:
        """All arrays of shard ``k`` (or only ``keys``) as numpy arrays."""
        if self._cache is not None and self._cache[0] == k and keys is None:
            return self._cache[1]
        with np.load(self.root / self.shards[k]["file"]) as z:
            out = {key: z[key] for key in (keys or z.files)}
        if keys is None:
            self._cache = (k, out)
        return out

    def iter_shards(self, keys=None):
        for k in range(len(self.shards)):
            yield self.shard(k, keys)

    def locate(self, i: int) -> tuple[int, int]:
        if not 0 <= i < len(self):
            raise IndexError(f"index {i} out of range for {len(self)} images")
        k = int(np.searchsorted(self.starts, i, side="right") - 1)
        return k, int(i - self.starts[k])

    def __getitem__(self, i: int) -> dict:
        k, j = self.locate(int(i))
        s = self.shard(k)
        item = {"image": s["images"][j], "mask": s["masks"][j]}
        item.update({key: s[key][j] for key in LABEL_KEYS + FOVEA_KEYS if key in s})
        if "depth_mm" in s:
            d = s["depth_mm"][j].astype(np.float32) / 1000.0
            d[d == 0] = np.inf
            item["depth"] = d
        return item

    @property
    def is_fovea(self) -> bool:
        return bool(self.manifest.get("config", {}).get("fovea", {}).get("enabled", False))

    def labels(self) -> dict:
        """The label arrays of all images, concatenated in index order (images are not read)."""
        keys = LABEL_KEYS + (FOVEA_KEYS if self.is_fovea else ())
        parts = [self.shard(k, keys) for k in range(len(self.shards))]
        return {key: np.concatenate([p[key] for p in parts]) for key in keys}


@lru_cache(maxsize=4)
def _cloud(tool: str):
    from offline.sim.robot_mesh import kr6

    desc, _tool, cloud = kr6(tool)
    return desc.model, cloud


def targets(q, keypoint_index, tool: str = "gripper", viewpoints=None) -> np.ndarray:
    """``P_ref`` of the keypoints at each viewpoint: q (B, dof) or (dof,) -> (B, n, m, 3) or (n, m, 3).

    ``keypoint_index`` (m,) indexes the dense cloud ``offline.sim.robot_mesh.kr6(tool)`` (its
    ``P_initial`` and ``labels``); ``viewpoints``: list of :class:`Viewpoint` or stacked
    ``T_V`` (n, 4, 4); default: ``default_viewpoints(4)``.
    """
    model, cloud = _cloud(tool)
    idx = np.asarray(keypoint_index, dtype=np.int64)
    if idx.ndim != 1 or (len(idx) and (idx.min() < 0 or idx.max() >= len(cloud.P_initial))):
        raise IndexError(f"keypoint_index must be 1-D within [0, {len(cloud.P_initial)})")
    if viewpoints is None:
        T_V = stack_T_V(default_viewpoints(4))
    elif isinstance(viewpoints, np.ndarray):
        T_V = viewpoints
    else:
        T_V = stack_T_V(list(viewpoints))
    P = model.pose_points(np.asarray(q, dtype=float), cloud.P_initial[idx], cloud.labels[idx])
    return to_viewpoints(P, T_V)
