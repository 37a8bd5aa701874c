"""Exact rewrites of an exported ONNX graph that make it cheaper on the CPU: same weights, same outputs.

``torch.onnx.export`` writes the coordinate head as the network computes it in training. Two of its pieces cost
onnxruntime more than they need to:

- ``matvec``: the soft-argmaxes multiply the bin distributions by the bin centres, a constant *vector*.
  onnxruntime runs a MatMul by a vector on a slow path: 0.19 ms for 203 x 256 on the AMD EPYC here, about 10x
  what the same product takes as a one-column matrix. The rewrite multiplies by the column and squeezes it.
- ``fold_keypoint_maps``: the 1x1 convolution to the keypoint maps, the reshape to one row per keypoint and
  the first Linear of the shared MLP are all linear, so they can be applied in the other order. The Linear's
  weights first contract each feature channel's pixels (per map channel), then the 1x1 weights mix the channels
  per keypoint. The biases become one (keypoint x hidden) bias. For the shipped network this is 15 M
  multiply-adds instead of 33 M. It is applied only where it saves at least a quarter; the fovea's 12x12
  maps would save too little.

Each rewrite is found by pattern. :func:`optimize_file` runs the old and the new graph on the same inputs and
keeps the new one only if their outputs agree. The rewrites applied are recorded in the model's
``metadata_props``, and a second run finds nothing more to do.

``python -m offline.learn.graph_rewrite models/kr6r900sixx.onnx models/kr6r900sixx_fovea.onnx`` rewrites files in place.
The export (:mod:`offline.learn.export`) applies it to every model it writes.
"""
from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
import onnx
from onnx import helper, numpy_helper, shape_inference

REWRITES_KEY = "armpose_graph_rewrites"
FOLD_MIN_SAVING = 0.25  # fold only where it removes at least this share of the multiply-adds
RTOL = 1e-5  # largest output difference accepted, relative to the largest output (float32 sums in another order)


class _Graph:
    """A model's graph with its initializers as arrays, its consumers and fresh names."""

    def __init__(self, model: onnx.ModelProto):
        self.model = model
        self.g = model.graph
        self.inits = {t.name: numpy_helper.to_array(t) for t in self.g.initializer}
        self.names = {n for node in self.g.node for n in (*node.input, *node.output, node.name)} | set(self.inits)

    def fresh(self, base: str) -> str:
        name, k = base, 1
        while name in self.names:
            name, k = f"{base}_{k}", k + 1
        self.names.add(name)
        return name

    def constant(self, array: np.ndarray, base: str) -> str:
        name = self.fresh(base)
        self.g.initializer.append(numpy_helper.from_array(np.ascontiguousarray(array), name))
        self.inits[name] = array
        return name

    def consumers(self) -> dict[str, list[onnx.NodeProto]]:
        out: dict[str, list[onnx.NodeProto]] = {}
        for node in self.g.node:
            for i in node.input:
                out.setdefault(i, []).append(node)
        return out

    def replace(self, first: onnx.NodeProto, removed: list[onnx.NodeProto], new: list[onnx.NodeProto]) -> None:
        """Put ``new`` where ``first`` was and drop ``removed`` (the graph stays topologically sorted: ``new``
        reads only what ``first`` could read).  Nodes are told apart by their outputs, which are unique: the
        protobuf list copies its messages, so a node object taken before a change is not the one in the graph."""
        drop = {tuple(n.output) for n in removed}
        nodes = []
        for node in self.g.node:
            if tuple(node.output) == tuple(first.output):
                nodes.extend(new)
            if tuple(node.output) not in drop:
                nodes.append(node)
        del self.g.node[:]
        self.g.node.extend(nodes)

    def prune(self) -> None:
        """Drop nodes and initializers no graph output needs any more (e.g. a removed reshape's shape chain)."""
        live = {o.name for o in self.g.output}
        keep = []
        for node in reversed(list(self.g.node)):
            if any(o in live for o in node.output):
                keep.append(node)
                live.update(node.input)
        del self.g.node[:]
        self.g.node.extend(reversed(keep))
        used = [t for t in self.g.initializer if t.name in live]
        del self.g.initializer[:]
        self.g.initializer.extend(used)
        self.inits = {k: v for k, v in self.inits.items() if k in live}
        defined = {i.name for i in self.g.input} | set(self.inits) | {o for n in keep for o in n.output}
        undefined = {i for n in keep for i in n.input if i and i not in defined}
        if undefined:
            raise ValueError(f"graph rewrite left inputs without a producer: {sorted(undefined)}")


def _matvec(gr: _Graph) -> list[str]:
    """MatMul by a constant vector -> MatMul by a one-column matrix, then Squeeze of that axis."""
    applied, columns = [], {}
    for node in list(gr.g.node):
        v = node.input[1] if node.op_type == "MatMul" else None
        if v not in gr.inits or gr.inits[v].ndim != 1:
            continue
        if v not in columns:
            columns[v] = gr.constant(gr.inits[v][:, None], f"{v}_column")
        axis = gr.constant(np.array([-1], np.int64), f"{node.name}_axis")
        col = gr.fresh(f"{node.output[0]}_column")
        gr.replace(node, [node], [
            helper.make_node("MatMul", [node.input[0], columns[v]], [col], name=node.name),
            helper.make_node("Squeeze", [col, axis], [node.output[0]], name=gr.fresh(f"{node.name}_squeeze")),
        ])
        applied.append(node.name)
    return applied


def _static_dims(shapes: dict, name: str) -> list[int | None]:
    t = shapes.get(name)
    if t is None:
        return []
    return [d.dim_value if d.HasField("dim_value") else None for d in t.type.tensor_type.shape.dim]


def fold_macs(m: int, c: int, C: int, P: int, H: int) -> tuple[int, int]:
    """Multiply-adds per image of the head's start as exported and folded: ``m`` keypoints with ``c`` maps each
    of ``P`` pixels, ``C`` feature channels, ``H`` hidden units."""
    return m * c * C * P + m * c * P * H, c * C * P * H + m * c * C * H


def _fold_keypoint_maps(gr: _Graph) -> list[str]:
    """Conv 1x1 (m*c maps) -> Reshape (N, m, c*P) -> MatMul W0 (c*P, H) -> Add b0, applied in the other order."""
    shapes = {v.name: v for v in shape_inference.infer_shapes(gr.model, data_prop=True).graph.value_info}
    applied = []
    for conv in list(gr.g.node):
        if conv.op_type != "Conv" or conv.input[1] not in gr.inits:
            continue
        W = gr.inits[conv.input[1]]
        attrs = {a.name: helper.get_attribute_value(a) for a in conv.attribute}
        if (W.ndim != 4 or W.shape[2:] != (1, 1) or attrs.get("group", 1) != 1
                or any(v != 1 for v in (*attrs.get("strides", []), *attrs.get("dilations", [])))
                or any(attrs.get("pads", [])) or attrs.get("auto_pad", b"NOTSET") not in (b"NOTSET", "NOTSET")):
            continue
        consumers = gr.consumers()
        users = [n for n in consumers.get(conv.output[0], []) if n.op_type != "Shape"]  # Shape: the batch size
        if len(users) != 1 or users[0].op_type != "Reshape":
            continue
        reshape = users[0]
        mm = consumers.get(reshape.output[0], [])
        if len(mm) != 1 or mm[0].op_type != "MatMul" or mm[0].input[0] != reshape.output[0]:
            continue
        mm = mm[0]
        W0 = gr.inits.get(mm.input[1])
        add = consumers.get(mm.output[0], [])
        if W0 is None or W0.ndim != 2 or len(add) != 1 or add[0].op_type != "Add":
            continue
        add = add[0]
        b_name = next(i for i in add.input if i != mm.output[0])
        b0 = gr.inits.get(b_name)
        if b0 is None or b0.shape != (W0.shape[1],):
            continue
        conv_shape, rows = _static_dims(shapes, conv.output[0]), _static_dims(shapes, reshape.output[0])
        if len(conv_shape) != 4 or None in conv_shape[1:] or len(rows) != 3 or rows[1] is None:
            continue
        KC, C = W.shape[:2]
        P, m, H = conv_shape[2] * conv_shape[3], rows[1], W0.shape[1]
        if KC % m or W0.shape[0] != (KC // m) * P:
            continue
        c = KC // m
        before, after = fold_macs(m, c, C, P, H)
        if after > (1.0 - FOLD_MIN_SAVING) * before:
            continue
        bc = gr.inits[conv.input[2]] if len(conv.input) > 2 and conv.input[2] else np.zeros(KC, W.dtype)
        W0c = W0.reshape(c, P, H)  # the Linear's rows per map channel
        A = W[:, :, 0, 0].reshape(m, c * C)  # [k, c*C + channel]: keypoint k's 1x1 weights, map by map
        bias = np.einsum("kc,ch->kh", bc.reshape(m, c), W0c.sum(1)) + b0  # the conv bias through the Linear
        base = conv.name.strip("/").replace("/", "_") or "keypoint_maps"
        s_in = gr.constant(np.array([-1, 1, C, P], np.int64), f"{base}_features_shape")
        s_g = gr.constant(np.array([-1, c * C, H], np.int64), f"{base}_contracted_shape")
        w0 = gr.constant(W0c.astype(W0.dtype), f"{base}_W0_per_map")
        a = gr.constant(A.astype(W.dtype), f"{base}_A")
        bb = gr.constant(bias.astype(b0.dtype), f"{base}_bias")
        x, xf, g, g2, h = (conv.input[0], *(gr.fresh(f"{base}_{s}") for s in ("features", "G", "G_rows", "h")))
        gr.replace(conv, [conv, reshape, mm, add], [
            helper.make_node("Reshape", [x, s_in], [xf], name=gr.fresh(f"{base}_features")),  # (N, 1, C, P)
            helper.make_node("MatMul", [xf, w0], [g], name=gr.fresh(f"{base}_contract_pixels")),  # (N, c, C, H)
            helper.make_node("Reshape", [g, s_g], [g2], name=gr.fresh(f"{base}_rows")),  # (N, c*C, H)
            helper.make_node("MatMul", [a, g2], [h], name=gr.fresh(f"{base}_mix_channels")),  # (N, m, H)
            helper.make_node("Add", [h, bb], [add.output[0]], name=gr.fresh(f"{base}_add_bias")),
        ])
        applied.append(conv.name)
    return applied


REWRITES = {"matvec": _matvec, "fold_keypoint_maps": _fold_keypoint_maps}


def rewrite(model: onnx.ModelProto) -> tuple[onnx.ModelProto, dict[str, list[str]]]:
    """A rewritten copy of ``model`` and, per rewrite, the nodes it changed (empty if nothing applied)."""
    out = onnx.ModelProto()
    out.CopyFrom(model)
    gr = _Graph(out)
    applied = {}
    for name, fn in REWRITES.items():
        done = fn(gr)
        if done:
            gr.prune()
            applied[name] = done
    if applied:
        record = "; ".join(f"{k}: {', '.join(v)}" for k, v in applied.items())
        old = next((p for p in out.metadata_props if p.key == REWRITES_KEY), None)
        if old is None:
            out.metadata_props.add(key=REWRITES_KEY, value=record)
        else:
            old.value = f"{old.value}; {record}"
        onnx.checker.check_model(out, full_check=True)
    return out, applied


def max_difference(a: onnx.ModelProto, b: onnx.ModelProto, batch: int = 3, seed: int = 0) -> tuple[float, float]:
    """Largest difference of the first output of two graphs on the same random normal input, and the largest
    magnitude of ``a``'s output."""
    import onnxruntime as ort

    opts = ort.SessionOptions()
    opts.log_severity_level = 3
    sa, sb = (ort.InferenceSession(m.SerializeToString(), opts, providers=["CPUExecutionProvider"]) for m in (a, b))
    inp = sa.get_inputs()[0]
    x = np.random.default_rng(seed).normal(size=(batch, *inp.shape[1:])).astype(np.float32)
    ya, yb = sa.run(None, {inp.name: x})[0], sb.run(None, {inp.name: x})[0]
    if ya.shape != yb.shape:
        return float("inf"), float(np.abs(ya).max())
    return float(np.abs(ya.astype(np.float64) - yb).max()), float(np.abs(ya).max())


def optimize_file(path, out=None, rtol: float = RTOL) -> dict[str, list[str]]:
    """Rewrite an ONNX file (in place unless ``out``) if the rewritten graph gives the same outputs."""
    path = Path(path)
    model = onnx.load(path)
    new, applied = rewrite(model)
    if applied:
        diff, scale = max_difference(model, new)
        if not diff <= rtol * max(scale, 1.0):
            raise ValueError(f"{path}: the rewritten graph differs from the original by {diff:g} (outputs up to "
                             f"{scale:g}, accepted {rtol:g} of that); rewrites {applied}; the file is left as it was")
        onnx.save(new, Path(out or path))
    elif out is not None:
        onnx.save(model, Path(out))
    return applied


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("models", nargs="+", type=Path, help="ONNX files, rewritten in place")
    ap.add_argument("--rtol", type=float, default=RTOL,
                    help="largest output difference accepted, relative to the largest output")
    a = ap.parse_args(argv)
    for p in a.models:
        before = onnx.load(p)
        applied = optimize_file(p, rtol=a.rtol)
        if applied:
            diff, scale = max_difference(before, onnx.load(p))
            print(f"{p}: {applied}; max output difference {diff:.3g} (outputs up to {scale:.3g})")
        else:
            print(f"{p}: nothing to rewrite")


if __name__ == "__main__":
    main()
