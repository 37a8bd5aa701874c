"""ONNX inference of the perspective generator: camera image -> clouds at the n viewpoints.

onnxruntime only; the crop, size and normalization come from the model metadata,
so the runtime reproduces exactly what the network was trained on.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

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


class PerspectiveGeneratorRuntime:
    """Loads ``<name>.onnx`` and ``<name>.json``; checks that they agree before the first frame."""

    def __init__(self, onnx_path, metadata: ModelMetadata | None = None, threads: int = 2):
        import onnxruntime as ort

        files = ModelFiles.beside(onnx_path)
        if not files.onnx.is_file():
            raise FileNotFoundError(f"model file not found: {files.onnx}")
        self.metadata = metadata if metadata is not None else ModelMetadata.load(files.metadata)
        opts = ort.SessionOptions()
        opts.intra_op_num_threads = int(threads)
        opts.inter_op_num_threads = 1
        opts.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
        try:
            self.session = ort.InferenceSession(str(files.onnx), opts, providers=["CPUExecutionProvider"])
        except Exception as e:  # onnxruntime raises its own exception types
            raise ValueError(f"cannot load ONNX model {files.onnx}: {e}") from e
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
