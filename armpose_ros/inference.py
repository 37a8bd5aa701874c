"""ONNX inference of the perspective generator: camera image -> clouds at the n viewpoints.

onnxruntime only; the crop, size and normalization come from the model metadata,
so the runtime reproduces exactly what the network was trained on.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .fovea import FoveaView, sample_fovea
from .metadata import ModelMetadata
from .preprocess import crop_and_resize, normalize


@dataclass(frozen=True)
class ModelFiles:
    onnx: Path
    metadata: Path

    @staticmethod
    def beside(onnx_path) -> ModelFiles:
        p = Path(onnx_path)
        return ModelFiles(p, p.with_suffix(".json"))


def _session(path: Path, threads: int):
    import onnxruntime as ort

    opts = ort.SessionOptions()
    opts.intra_op_num_threads = int(threads)
    opts.inter_op_num_threads = 1
    opts.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    # no busy-waiting of the intra-op threads between runs: on 2 cores they took the core the image transport
    # and the executor need (node at 2 threads: end to end p50 48 ms spinning, 19 ms not; 22 ms at 1 thread)
    opts.add_session_config_entry("session.intra_op.allow_spinning", "0")
    try:
        return ort.InferenceSession(str(path), opts, providers=["CPUExecutionProvider"])
    except Exception as e:  # onnxruntime raises its own exception types
        raise ValueError(f"cannot load ONNX model {path}: {e}") from e


class FoveaRuntime:
    """The second stage: re-reads the wrist keypoints in a full-resolution fovea (:mod:`armpose_ros.fovea`)."""

    def __init__(self, onnx_path, metadata: ModelMetadata, threads: int = 2):
        self.metadata = metadata
        self.model = metadata.fovea
        self.spec = self.model.spec
        self.index = np.asarray(self.model.keypoint_index, dtype=int)
        path = Path(onnx_path)
        if not path.is_file():
            raise FileNotFoundError(f"fovea model file not found: {path}")
        self.session = _session(path, threads)
        inp, out = self.session.get_inputs()[0], self.session.get_outputs()[0]
        self.input_name, self.output_name = inp.name, out.name
        S = self.spec.size
        if list(inp.shape[1:]) != [3, S, S]:
            raise ValueError(f"{path}: input shape {inp.shape} does not match the metadata's fovea 3x{S}x{S}")
        if list(out.shape[1:]) != [len(self.index), 3]:
            raise ValueError(f"{path}: output shape {out.shape} does not match the metadata's "
                             f"{len(self.index)} fovea keypoints x 3")

    def anchors(self, P_base: np.ndarray) -> np.ndarray:
        """Where the fovea of each predicted cloud (B, m, 3) looks: the centroid of its wrist keypoints, (B, 3) in
        the camera frame."""
        A = self.metadata.camera.to_camera(np.asarray(P_base)[:, self.index].mean(axis=1))
        A[:, 2] = np.maximum(A[:, 2], 0.3)  # a first stage gone wild still gives a fovea in front of the camera
        return A

    def read(self, images_rgb, anchors) -> tuple[np.ndarray, list[FoveaView]]:
        """Full camera images (B of (H, W, 3) uint8) and fovea anchors (B, 3, camera frame) -> the fovea's
        keypoints (B, k, 3) in the base frame (and the foveas used)."""
        md, cam = self.metadata, self.metadata.camera
        views = [FoveaView.at(self.spec, a) for a in np.asarray(anchors, dtype=float)]
        x = np.concatenate([normalize(sample_fovea(img, cam, v, self.spec.size), md.input.mean, md.input.std)
                            for img, v in zip(images_rgb, views, strict=True)])
        uvdz = self.session.run([self.output_name], {self.input_name: x})[0].astype(np.float64)
        T = cam.T_base_camera
        X = np.stack([v.lift(uvdz[b, :, :2], uvdz[b, :, 2]) for b, v in enumerate(views)])
        return X @ T[:3, :3].T + T[:3, 3], views

    def refine(self, images_rgb, P_base: np.ndarray) -> tuple[np.ndarray, list[FoveaView]]:
        """Full camera images (B of (H, W, 3) uint8) and first-stage clouds (B, m, 3) in the base frame -> the
        clouds with the fovea's keypoints replaced by its reading (and the foveas used)."""
        P = np.array(P_base, dtype=float, copy=True)
        X, views = self.read(images_rgb, self.anchors(P))
        P[:, self.index] = X
        return P, views


class PerspectiveGeneratorRuntime:
    """Loads ``<name>.onnx`` and ``<name>.json``; checks that they agree before the first frame."""

    def __init__(self, onnx_path, metadata: ModelMetadata | None = None, threads: int = 2):
        files = ModelFiles.beside(onnx_path)
        if not files.onnx.is_file():
            raise FileNotFoundError(f"model file not found: {files.onnx}")
        self.metadata = metadata if metadata is not None else ModelMetadata.load(files.metadata)
        self.session = _session(files.onnx, threads)
        inp = self.session.get_inputs()[0]
        out = self.session.get_outputs()[0]
        self.input_name, self.output_name = inp.name, out.name
        spec = self.metadata.input
        if list(inp.shape[1:]) != [3, spec.height, spec.width]:
            raise ValueError(f"{files.onnx}: input shape {inp.shape} does not match the metadata's "
                             f"3x{spec.height}x{spec.width}")
        if list(out.shape[1:]) != list(self.metadata.output_shape):
            raise ValueError(f"{files.onnx}: output shape {out.shape} does not match the metadata's "
                             f"{self.metadata.output_shape}")
        fv = self.metadata.fovea
        self.fovea = None if fv is None else FoveaRuntime(files.onnx.parent / fv.file, self.metadata, threads)

    def preprocess(self, image_rgb: np.ndarray) -> np.ndarray:
        """Full camera image (H, W, 3) uint8 RGB -> network input (1, 3, h, w) float32."""
        spec = self.metadata.input
        cam = self.metadata.camera
        if image_rgb.shape[:2] != (cam.height, cam.width):
            raise ValueError(f"image is {image_rgb.shape[1]}x{image_rgb.shape[0]}, but the model's camera "
                             f"calibration is {cam.width}x{cam.height}")
        patch = crop_and_resize(image_rgb, spec.crop, (spec.width, spec.height))
        return normalize(patch, spec.mean, spec.std)

    def run(self, x: np.ndarray) -> np.ndarray:
        """Network input (B, 3, h, w) -> clouds (B, n, m, 3) in metres, in the viewpoint frames."""
        return self.session.run([self.output_name], {self.input_name: x})[0]

    def __call__(self, image_rgb: np.ndarray) -> np.ndarray:
        return self.run(self.preprocess(image_rgb))[0]
