"""Load a robot description (URDF or xacro) into a :class:`RobotModel` plus its visuals.

Offline use only (training, data generation, metadata export): it needs the
``xacro`` and ``yourdfpy`` packages, imported lazily, and for the KR 6 R900 sixx
the ``rtb-data`` package, whose files are used in place.  The node never calls
this; it reads kinematics from the model metadata.

``$(find pkg)`` in xacro files and ``package://pkg/...`` mesh URIs are resolved
through a ``package_dirs`` map, because rtb-data's folders are known to no ament
index (and are named differently from the ROS packages they come from).
"""
from __future__ import annotations

import io
import os
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from unittest import mock

import numpy as np

from armpose_ros.kinematics import Joint, RobotModel, homogeneous, rpy_matrix

KR6_JOINTS = [f"joint_a{i}" for i in range(1, 7)]


@dataclass
class Visual:
    """One visual element of a link: a mesh file, its pose in the link frame and colour."""

    link: str
    mesh: Path
    origin: np.ndarray  # (4, 4) in the link frame
    scale: np.ndarray = field(default_factory=lambda: np.ones(3))
    rgba: np.ndarray = field(default_factory=lambda: np.array([0.7, 0.7, 0.7, 1.0]))


@dataclass
class RobotDescription:
    model: RobotModel
    visuals: list[Visual]
    source: str


def rtb_data_dir() -> Path:
    try:
        import rtbdata
    except ImportError as e:  # pragma: no cover - exercised only without the offline extras
        raise ImportError("the KR6 description needs the 'rtb-data' package "
                          "(pip install -r requirements-train.txt)") from e
    return Path(rtbdata.__file__).parent


def kr6_paths() -> tuple[Path, dict[str, Path]]:
    """The KR 6 R900 sixx xacro inside rtb-data and the package map that resolves it."""
    kuka = rtb_data_dir() / "xacro" / "kuka_description"
    pkgs = {"kuka_kr6_support": kuka / "kuka_kr6", "kuka_resources": kuka / "kuka_resources"}
    return kuka / "kuka_kr6" / "urdf" / "kr6r900sixx.xacro", pkgs


@contextmanager
def _find_packages(package_dirs: dict[str, Path]):
    """Make xacro's ``$(find pkg)`` use ``package_dirs`` first, then the ament index."""
    import xacro.substitution_args as sa

    original = sa._eval_find

    def _eval_find(pkg):
        if pkg in package_dirs:
            return str(package_dirs[pkg])
        return original(pkg)

    with mock.patch.object(sa, "_eval_find", _eval_find):
        yield


def expand_xacro(path: Path, package_dirs: dict[str, Path] | None = None, mappings=None) -> str:
    import xacro

    with _find_packages(package_dirs or {}):
        doc = xacro.process_file(str(path), mappings=mappings or {})
    return doc.toprettyxml(indent="  ")


def _resolver(base_dir: Path, package_dirs: dict[str, Path]):
    def resolve(uri: str) -> Path:
        if uri.startswith("package://"):
            pkg, _, rel = uri[len("package://"):].partition("/")
            if pkg in package_dirs:
                return Path(package_dirs[pkg]) / rel
            try:
                from ament_index_python.packages import get_package_share_directory
                return Path(get_package_share_directory(pkg)) / rel
            except Exception as e:
                raise FileNotFoundError(f"cannot resolve '{uri}': package '{pkg}' is not in "
                                        f"package_dirs {sorted(package_dirs)} nor the ament index") from e
        if uri.startswith("file://"):
            uri = uri[len("file://"):]
        p = Path(uri)
        return p if p.is_absolute() else base_dir / p
    return resolve


def load_description(path: str | os.PathLike | None = None,
                     package_dirs: dict[str, os.PathLike] | None = None,
                     required_joints: list[str] | None = None,
                     check_meshes: bool = True) -> RobotDescription:
    """Load a URDF or xacro file; by default the KR 6 R900 sixx from rtb-data.

    Raises ``FileNotFoundError`` for a missing file or mesh and ``ValueError``
    naming any required joint the description lacks.
    """
    if path is None:
        path, pkgs = kr6_paths()
        required_joints = KR6_JOINTS if required_joints is None else required_joints
    else:
        pkgs = {}
    pkgs.update({k: Path(v) for k, v in (package_dirs or {}).items()})
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"robot description not found: {path}")

    import yourdfpy

    text = expand_xacro(path, pkgs) if path.suffix == ".xacro" else path.read_text()
    try:
        urdf = yourdfpy.URDF.load(io.BytesIO(text.encode()), build_scene_graph=False, load_meshes=False)
    except Exception as e:
        raise ValueError(f"cannot parse robot description {path}: {e}") from e
    robot = urdf.robot

    joints = []
    for j in robot.joints:
        T = np.eye(4) if j.origin is None else np.asarray(j.origin, dtype=float)
        jtype = "revolute" if j.type in ("revolute", "continuous") else j.type
        lim = j.limit
        lower = -np.pi if lim is None or lim.lower is None or j.type == "continuous" else float(lim.lower)
        upper = np.pi if lim is None or lim.upper is None or j.type == "continuous" else float(lim.upper)
        axis = np.array([1.0, 0.0, 0.0]) if j.axis is None else np.asarray(j.axis, dtype=float)
        joints.append(Joint(j.name, j.parent, j.child, jtype, T, axis / np.linalg.norm(axis), lower, upper,
                            float(lim.velocity) if lim is not None and lim.velocity is not None else 0.0))
    names = {j.name for j in joints}
    missing = [n for n in (required_joints or []) if n not in names]
    if missing:
        raise ValueError(f"robot description {path} has no joint(s) {missing}; it has {sorted(names)}")
    children = {j.child for j in joints}
    roots = [link.name for link in robot.links if link.name not in children]
    if len(roots) != 1:
        raise ValueError(f"robot description {path} must have exactly one root link, found {roots}")
    model = RobotModel(robot.name, joints, root=roots[0])

    resolve = _resolver(path.parent, pkgs)
    materials = {m.name: m for m in robot.materials if m.name}
    visuals = []
    for link in robot.links:
        for v in link.visuals:
            if v.geometry is None or v.geometry.mesh is None:
                continue
            mesh = resolve(v.geometry.mesh.filename)
            if check_meshes and not mesh.is_file():
                raise FileNotFoundError(f"mesh of link '{link.name}' not found: {mesh}")
            rgba = np.array([0.7, 0.7, 0.7, 1.0])
            mat = v.material
            if mat is not None and mat.color is None and mat.name in materials:
                mat = materials[mat.name]
            if mat is not None and mat.color is not None:
                rgba = np.asarray(mat.color.rgba, dtype=float)
            scale = v.geometry.mesh.scale
            visuals.append(Visual(link.name, mesh,
                                  np.eye(4) if v.origin is None else np.asarray(v.origin, dtype=float),
                                  np.ones(3) if scale is None else np.broadcast_to(np.asarray(scale, float), 3).copy(),
                                  rgba))
    return RobotDescription(model, visuals, str(path))


__all__ = ["Visual", "RobotDescription", "load_description", "expand_xacro", "kr6_paths",
           "homogeneous", "rpy_matrix"]
