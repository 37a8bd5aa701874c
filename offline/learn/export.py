"""Export a trained perspective generator to ONNX with its metadata JSON beside it."""
from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np
import torch

from armpose_ros.camera import CameraModel
from armpose_ros.metadata import InputSpec, Keypoints, ModelMetadata
from armpose_ros.tool import Tool
from armpose_ros.viewpoints import Viewpoint
from offline.learn.graph_rewrite import optimize_file


def build_metadata(name: str, desc, tool: Tool, viewpoints: list[Viewpoint], camera: CameraModel,
                   input_spec: InputSpec, P_initial: np.ndarray, labels: np.ndarray,
                   source_index: np.ndarray | None = None, extra: dict | None = None) -> ModelMetadata:
    return ModelMetadata(name, desc.model, tool, list(viewpoints), camera, input_spec,
                         Keypoints(P_initial, labels, source_index), onnx_file=f"{name}.onnx", extra=extra or {})


def export_onnx(net, metadata: ModelMetadata, out_dir, opset: int = 17) -> Path:
    """Write ``<name>.onnx`` and ``<name>.json``; returns the ONNX path.  Batch size is dynamic; the graph gets
    the exact rewrites of :mod:`offline.learn.graph_rewrite`."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    spec = metadata.input
    if tuple(net.output_shape) != tuple(metadata.output_shape):
        raise ValueError(f"network output {tuple(net.output_shape)} does not match the metadata's "
                         f"{metadata.output_shape}")
    net = net.eval().float().to(memory_format=torch.contiguous_format)
    x = torch.zeros(1, 3, spec.height, spec.width)
    path = out_dir / f"{metadata.name}.onnx"
    torch.onnx.export(net, (x,), str(path), input_names=[metadata.input_name], output_names=[metadata.output_name],
                      dynamic_axes={metadata.input_name: {0: "batch"}, metadata.output_name: {0: "batch"}},
                      opset_version=opset, dynamo=False)
    optimize_file(path)
    metadata.onnx_file = path.name
    metadata.save(path.with_suffix(".json"))
    return path


def export_fovea(net, metadata: ModelMetadata, spec, keypoint_index, out_dir, opset: int = 17) -> Path:
    """Write the fovea's network as ``<name>_fovea.onnx`` beside the main model and add it to ``<name>.json``.

    ``keypoint_index``: the keypoints (indices into ``metadata.keypoints``) the network outputs, in order.
    """
    from armpose_ros.metadata import FoveaModel

    out_dir = Path(out_dir)
    idx = tuple(int(i) for i in keypoint_index)
    if tuple(net.output_shape) != (len(idx), 3):
        raise ValueError(f"fovea network output {tuple(net.output_shape)} does not match its {len(idx)} keypoints")
    fovea = FoveaModel(f"{metadata.name}_fovea.onnx", spec, idx)
    replace(metadata, fovea=fovea)  # checks that the keypoints exist and lie on the fovea's links
    metadata.fovea = fovea
    net = net.eval().float().to(memory_format=torch.contiguous_format)
    x = torch.zeros(1, 3, spec.size, spec.size)
    path = out_dir / fovea.file
    torch.onnx.export(net, (x,), str(path), input_names=[fovea.input_name], output_names=[fovea.output_name],
                      dynamic_axes={fovea.input_name: {0: "batch"}, fovea.output_name: {0: "batch"}},
                      opset_version=opset, dynamo=False)
    optimize_file(path)
    metadata.save(out_dir / f"{metadata.name}.json")
    return path
