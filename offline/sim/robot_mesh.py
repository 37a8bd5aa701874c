"""Meshes of the robot and its tool, and the dense home cloud ``P_initial`` built from them.

Visual meshes come from the robot description (rtb-data for the KR6), loaded with
trimesh; the tool is built from its primitives.  Everything is expressed in the
base frame at the home pose, with a link index per vertex.
"""
from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import numpy as np
import trimesh

from armpose_ros.tool import Primitive, Tool, get_tool
from offline.sim.description import RobotDescription, load_description


@dataclass
class LinkMesh:
    link: str
    mesh: trimesh.Trimesh  # in the link frame
    rgba: np.ndarray
    part: str = "robot"  # "robot" or "tool"


def primitive_mesh(p: Primitive, max_edge: float = 0.015) -> trimesh.Trimesh:
    if p.kind == "box":
        m = trimesh.creation.box(extents=p.size)
    else:
        r, length = p.size
        m = trimesh.creation.cylinder(radius=r, height=length, sections=32)
        m.apply_transform(trimesh.transformations.rotation_matrix(np.pi / 2, [0, 1, 0]))  # axis z -> x
    m.apply_translation(p.xyz)
    # subdivide so that the tool has vertices spread over its surface, like a scanned mesh
    v, f = trimesh.remesh.subdivide_to_size(m.vertices, m.faces, max_edge=max_edge)
    return trimesh.Trimesh(v, f, process=True)


def _load_visual(path, origin, scale) -> trimesh.Trimesh:
    scene_or_mesh = trimesh.load(str(path), force="mesh", process=False)
    m = scene_or_mesh
    m.apply_scale(scale) if np.any(scale != 1) else None
    m.apply_transform(origin)
    m.merge_vertices()
    return m


def link_meshes(desc: RobotDescription, tool: Tool) -> list[LinkMesh]:
    """One mesh per visual (link frame) plus one per tool primitive (in the tool's link frame)."""
    out = [LinkMesh(v.link, _load_visual(v.mesh, v.origin, v.scale), v.rgba) for v in desc.visuals]
    out += [LinkMesh(tool.link, primitive_mesh(p), np.asarray(p.rgba), "tool") for p in tool.primitives]
    return out


@dataclass
class DenseCloud:
    """Deduplicated mesh vertices at the home pose (base frame) and their link index."""

    P_initial: np.ndarray  # (N, 3)
    labels: np.ndarray  # (N,) index into model.links
    part: np.ndarray  # (N,) 0 robot, 1 tool
    normals: np.ndarray  # (N, 3)


def dense_cloud(desc: RobotDescription, tool: Tool, decimals: int = 6) -> DenseCloud:
    model = desc.model
    pts, labels, part, normals = [], [], [], []
    for lm in link_meshes(desc, tool):
        T = model.home_frames[model.link_index[lm.link]]
        v = lm.mesh.vertices @ T[:3, :3].T + T[:3, 3]
        pts.append(v)
        normals.append(lm.mesh.vertex_normals @ T[:3, :3].T)
        labels.append(np.full(len(v), model.link_index[lm.link]))
        part.append(np.full(len(v), lm.part == "tool", dtype=np.int8))
    P, L, S, N = (np.concatenate(a) for a in (pts, labels, part, normals))
    # the same vertex can appear in several faces' copies or at a mesh seam: keep one per link
    key = np.concatenate([np.round(P, decimals), L[:, None]], axis=1)
    _, idx = np.unique(key, axis=0, return_index=True)
    idx.sort()
    return DenseCloud(P[idx], L[idx], S[idx], N[idx])


@lru_cache(maxsize=4)
def kr6(tool_name: str = "gripper") -> tuple[RobotDescription, Tool, DenseCloud]:
    """The KR 6 R900 sixx from rtb-data with a preset tool, cached per process."""
    desc = load_description()
    tool = get_tool(tool_name)
    return desc, tool, dense_cloud(desc, tool)
