"""Model metadata: the JSON beside the ONNX file that makes the runtime self-contained.

It carries everything the node needs besides the network: the robot's
kinematic chain, the tool, the viewpoints, the camera the model was trained
for, how an image becomes the network input (crop, size, normalization), and
the selected keypoints ``P_initial`` in the home pose with their link labels; optionally the
second stage (the wrist fovea) and the fit's calibration on the model's own errors.
"""
from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .camera import CameraModel
from .fovea import FoveaSpec
from .kinematics import RobotModel
from .tool import Tool
from .viewpoints import Viewpoint, stack_T_V

FORMAT = "armpose_ros/model-metadata"
VERSION = 1


@dataclass(frozen=True)
class InputSpec:
    """Crop ``[x0, y0, w, h]`` of the camera image, resized to ``width`` x ``height``, RGB, NCHW."""

    width: int
    height: int
    crop: tuple[int, int, int, int]
    mean: tuple[float, float, float] = (0.485, 0.456, 0.406)
    std: tuple[float, float, float] = (0.229, 0.224, 0.225)

    def to_dict(self) -> dict:
        return {"width": self.width, "height": self.height, "crop": list(self.crop), "mean": list(self.mean),
                "std": list(self.std), "channel_order": "RGB", "layout": "NCHW", "scale": 1.0 / 255.0}

    @staticmethod
    def from_dict(d: dict) -> InputSpec:
        return InputSpec(int(d["width"]), int(d["height"]), tuple(int(v) for v in d["crop"]),
                         tuple(d.get("mean", (0.485, 0.456, 0.406))), tuple(d.get("std", (0.229, 0.224, 0.225))))


@dataclass
class Keypoints:
    """The reduced home cloud: ``P_initial`` (m, 3) in the base frame, link index per point."""

    P_initial: np.ndarray
    labels: np.ndarray
    source_index: np.ndarray | None = None  # index into the dense vertex set, if known

    def __post_init__(self):
        self.P_initial = np.asarray(self.P_initial, dtype=float).reshape(-1, 3)
        self.labels = np.asarray(self.labels, dtype=int)
        if len(self.labels) != len(self.P_initial):
            raise ValueError(f"{len(self.P_initial)} keypoints but {len(self.labels)} labels")

    def __len__(self) -> int:
        return len(self.P_initial)


@dataclass(frozen=True)
class FoveaModel:
    """The optional second stage (:mod:`armpose_ros.fovea`): its ONNX file (beside the main one), the fovea,
    and which keypoints (indices into the keypoint list) it predicts, in order."""

    file: str
    spec: FoveaSpec
    keypoint_index: tuple[int, ...]
    input_name: str = "fovea"
    output_name: str = "uvdz"

    def to_dict(self) -> dict:
        return {"file": self.file, "input": self.input_name, "output": self.output_name, "spec": self.spec.to_dict(),
                "keypoint_index": list(self.keypoint_index),
                "output_shape": [len(self.keypoint_index), 3], "output_units": "fovea px, fovea px, m"}

    @staticmethod
    def from_dict(d: dict) -> FoveaModel:
        return FoveaModel(str(d["file"]), FoveaSpec.from_dict(d["spec"]), tuple(int(i) for i in d["keypoint_index"]),
                          d.get("input", "fovea"), d.get("output", "uvdz"))


@dataclass(frozen=True)
class FitCalibration:
    """Per fit mode, the factor per joint on the fitter's ``sigma_q`` that makes it match the model's errors
    on fresh images (``offline.evaluation.calibrate``): the Gauss-Newton covariance assumes independent point errors,
    a network's are correlated within an image.  ``images`` and ``seed``: the renders it was measured on."""

    sigma_scale: dict[str, tuple[float, ...]]
    images: int
    seed: int

    def check(self, dof: int) -> None:
        for mode, v in self.sigma_scale.items():
            a = np.asarray(v, dtype=float)
            if a.shape != (dof,) or not (np.all(np.isfinite(a)) and np.all(a > 0)):
                raise ValueError(f"calibration sigma_scale[{mode!r}] must be {dof} positive numbers, got {list(v)}")

    def to_dict(self) -> dict:
        return {"sigma_scale": {m: [float(x) for x in v] for m, v in self.sigma_scale.items()},
                "images": self.images, "seed": self.seed}

    @staticmethod
    def from_dict(d: dict) -> FitCalibration:
        try:
            return FitCalibration({str(m): tuple(float(x) for x in v) for m, v in d["sigma_scale"].items()},
                                  int(d["images"]), int(d["seed"]))
        except (KeyError, TypeError, AttributeError, ValueError) as e:
            raise ValueError(f"calibration unreadable ({type(e).__name__}: {e})") from e


@dataclass
class ModelMetadata:
    name: str
    robot: RobotModel
    tool: Tool
    viewpoints: list[Viewpoint]
    camera: CameraModel
    input: InputSpec
    keypoints: Keypoints
    onnx_file: str = ""
    input_name: str = "image"
    output_name: str = "clouds"
    extra: dict = field(default_factory=dict)
    fovea: FoveaModel | None = None
    calibration: FitCalibration | None = None

    def __post_init__(self):
        L = len(self.robot.links)
        if self.calibration is not None:
            self.calibration.check(self.robot.dof)
        if self.fovea is not None:
            idx = np.asarray(self.fovea.keypoint_index, dtype=int)
            if len(idx) == 0 or idx.min() < 0 or idx.max() >= len(self.keypoints) or len(set(idx.tolist())) != len(idx):
                raise ValueError(f"fovea keypoint_index must name distinct keypoints among the {len(self.keypoints)}")
            links = {self.robot.links[i] for i in self.keypoints.labels[idx]}
            if not links <= set(self.fovea.spec.links):
                raise ValueError(f"fovea keypoints lie on links {sorted(links)}, not only on the fovea's "
                                 f"{list(self.fovea.spec.links)}")
        if len(self.keypoints) and (self.keypoints.labels.min() < 0 or self.keypoints.labels.max() >= L):
            raise ValueError(f"keypoint labels must index the robot's {L} links")
        x0, y0, w, h = self.input.crop
        if w <= 0 or h <= 0 or x0 + w <= 0 or y0 + h <= 0 or x0 >= self.camera.width or y0 >= self.camera.height:
            raise ValueError(f"input crop {self.input.crop} does not overlap the "
                             f"{self.camera.width}x{self.camera.height} camera image")

    @property
    def output_shape(self) -> tuple[int, int, int]:
        return (len(self.viewpoints), len(self.keypoints), 3)

    def sigma_scale(self, mode: str):
        """The calibration's factors on the fit's sigma_q for fit ``mode`` (1.0 when not calibrated)."""
        return 1.0 if self.calibration is None else self.calibration.sigma_scale.get(mode, 1.0)

    @property
    def T_V(self) -> np.ndarray:
        return stack_T_V(self.viewpoints)

    def to_dict(self) -> dict:
        kp = {"P_initial": self.keypoints.P_initial.round(9).tolist(),
              "link": [self.robot.links[i] for i in self.keypoints.labels]}
        if self.keypoints.source_index is not None:
            kp["source_index"] = np.asarray(self.keypoints.source_index).tolist()
        return {
            "format": FORMAT, "version": VERSION, "name": self.name,
            "onnx": {"file": self.onnx_file, "input": self.input_name, "output": self.output_name,
                     "output_shape": list(self.output_shape), "output_units": "m"},
            "robot": self.robot.to_dict(), "tool": self.tool.to_dict(),
            "viewpoints": [v.to_dict() for v in self.viewpoints],
            "camera": self.camera.to_dict(), "input": self.input.to_dict(),
            "keypoints": kp, "extra": self.extra,
            **({"fovea": self.fovea.to_dict()} if self.fovea is not None else {}),
            **({"calibration": self.calibration.to_dict()} if self.calibration is not None else {}),
        }

    @staticmethod
    def from_dict(d: dict, source: str = "metadata") -> ModelMetadata:
        if d.get("format") != FORMAT:
            raise ValueError(f"{source}: not an armpose_ros model metadata file (format={d.get('format')!r})")
        if d.get("version") != VERSION:
            raise ValueError(f"{source}: metadata version {d.get('version')} is not supported (expected {VERSION})")
        try:
            robot = RobotModel.from_dict(d["robot"])
            kp = d["keypoints"]
            labels = [robot.link_index[n] for n in kp["link"]]
            md = ModelMetadata(
                d["name"], robot, Tool.from_dict(d["tool"]), [Viewpoint.from_dict(v) for v in d["viewpoints"]],
                CameraModel.from_dict(d["camera"], source=f"{source}: camera"), InputSpec.from_dict(d["input"]),
                Keypoints(np.asarray(kp["P_initial"], dtype=float), np.asarray(labels, dtype=int),
                          None if "source_index" not in kp else np.asarray(kp["source_index"])),
                d["onnx"].get("file", ""), d["onnx"].get("input", "image"), d["onnx"].get("output", "clouds"),
                d.get("extra", {}), FoveaModel.from_dict(d["fovea"]) if d.get("fovea") else None,
                FitCalibration.from_dict(d["calibration"]) if d.get("calibration") else None)
        except KeyError as e:
            raise ValueError(f"{source}: missing key {e}") from e
        declared = tuple(d["onnx"].get("output_shape", md.output_shape))
        if declared != md.output_shape:
            raise ValueError(f"{source}: output_shape {declared} disagrees with {len(md.viewpoints)} viewpoints "
                             f"x {len(md.keypoints)} keypoints")
        return md

    def save(self, path) -> None:
        Path(path).write_text(json.dumps(self.to_dict(), indent=1))

    @staticmethod
    def load(path) -> ModelMetadata:
        path = Path(path)
        if not path.is_file():
            raise FileNotFoundError(f"model metadata not found: {path}")
        try:
            d = json.loads(path.read_text())
        except json.JSONDecodeError as e:
            raise ValueError(f"model metadata {path} is not valid JSON: {e}") from e
        return ModelMetadata.from_dict(d, source=str(path))
