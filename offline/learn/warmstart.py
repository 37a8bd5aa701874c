"""The shipped ONNX model back into a trainable network, so a campaign run can start from it.

The shipped first stage was trained before the campaign kept checkpoints; its only record is the ONNX file,
in which the export folded every BatchNorm into its convolution and ``graph_rewrite`` folded the keypoint
maps into the head's first Linear. Both folds are undone here exactly (the network's outputs equal the ONNX
model's), and each BatchNorm gets back the batch statistics it would see in training, measured on real
renders, so that the first training steps continue the shipped function instead of a renormalized one.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np
import onnx
import torch
from onnx import numpy_helper
from torch import nn

from offline.learn.network import NetConfig, build_network


def _inits(model: onnx.ModelProto) -> dict[str, np.ndarray]:
    return {i.name: numpy_helper.to_array(i) for i in model.graph.initializer}


def _conv_bn_pairs(net: nn.Module, size: int) -> list[tuple[str, nn.Conv2d, nn.BatchNorm2d | None]]:
    """Every Conv2d in forward order with the BatchNorm2d fed by its output (None when none is)."""
    calls, by_out = [], {}

    def hook(mod, inp, out):
        calls.append((mod, inp[0], out))

    names = {m: n for n, m in net.named_modules()}
    hs = [m.register_forward_hook(hook) for m in net.modules() if isinstance(m, (nn.Conv2d, nn.BatchNorm2d))]
    try:
        with torch.no_grad():
            net.eval()(torch.zeros(1, 3, size, size))
    finally:
        for h in hs:
            h.remove()
    pairs = []
    for mod, inp, out in calls:
        if isinstance(mod, nn.Conv2d):
            by_out[id(out)] = len(pairs)
            pairs.append([names[mod], mod, None])
        elif id(inp) in by_out:
            pairs[by_out[id(inp)]][2] = mod
    return [tuple(p) for p in pairs]


def _module_path(node_name: str) -> str:
    """The module an exported node came from: ``/stages.1/stages.1.0/skip/skip.0/Conv`` -> ``stages.1.0.skip.0``
    (a scope is either its parent's name plus a suffix or one attribute name below it)."""
    segs: list[str] = []
    for s in node_name.strip("/").split("/")[:-1]:
        if segs and s.startswith(segs[-1] + "."):
            segs[-1] = s
        else:
            segs.append(s)
    return ".".join(segs)


def net_from_onnx(path: Path, cfg: NetConfig, template: dict | None = None, build=build_network) -> nn.Module:
    """The ``cfg`` network holding the weights of the ONNX first stage at ``path`` (BatchNorms as identities
    over the folded convolutions: equal outputs in eval mode; see :func:`restore_batch_statistics`).

    ``template``: a state dict whose buffers (camera, viewpoints: the shipped model's) the network starts from;
    the per-keypoint depth means are the ONNX model's own (its training data's).  The test compares the outputs
    with onnxruntime's.
    """
    model = onnx.load(str(path))
    W = _inits(model)
    net = build(cfg)  # the first stage (build_network) or the wrist fovea (FoveaNet)
    if template is not None:
        net.load_state_dict(template)
    sd = {k: v.clone() for k, v in net.state_dict().items()}
    convs = [n for n in model.graph.node if n.op_type == "Conv" and n.input[1] in W]
    pairs = _conv_bn_pairs(net, cfg.input_size)
    by_name = {name: (conv, bn) for name, conv, bn in pairs}
    bn_names = {m: n for n, m in net.named_modules()}
    done = set()
    for node in convs:
        name = _module_path(node.name)
        if name not in by_name:
            raise ValueError(f"{path}: no module of the network matches the ONNX node {node.name!r}")
        conv, bn = by_name[name]
        w = torch.from_numpy(W[node.input[1]].copy())
        b = torch.from_numpy(W[node.input[2]].copy()) if len(node.input) > 2 and node.input[2] else None
        if tuple(w.shape) != tuple(conv.weight.shape):
            raise ValueError(f"{path}: {node.name} has weights {tuple(w.shape)}, the network "
                             f"{tuple(conv.weight.shape)}")
        sd[f"{name}.weight"] = w
        if bn is not None:
            p = bn_names[bn]
            sd[f"{p}.weight"] = torch.full_like(sd[f"{p}.weight"], float(np.sqrt(1.0 + bn.eps)))
            sd[f"{p}.bias"] = b if b is not None else torch.zeros_like(sd[f"{p}.bias"])
            sd[f"{p}.running_mean"] = torch.zeros_like(sd[f"{p}.running_mean"])
            sd[f"{p}.running_var"] = torch.ones_like(sd[f"{p}.running_var"])
        elif b is not None:
            sd[f"{name}.bias"] = b
        done.add(name)
    linears = ["out_x", "out_y", "out_z"]
    if "keypoint_maps_Conv_A" in W:
        _unfold_head(model, W, cfg, sd)
        done.add("keypoint_maps")
    else:  # not folded (the rewrite saved too little): the maps were a Conv above, the Linear is a MatMul
        linears.insert(0, "mlp.0")
    for lin in linears:
        scope = "/" + "/".join(lin.split(".")[:1] + [lin]) if "." in lin else f"/{lin}"  # /mlp/mlp.0, /out_x
        mm = next(n for n in model.graph.node if n.op_type == "MatMul" and n.name == f"{scope}/MatMul")
        sd[f"{lin}.weight"] = torch.from_numpy(W[mm.input[1]].T.copy())
        sd[f"{lin}.bias"] = torch.from_numpy(W[f"{lin}.bias"].copy())
    for k in ("mlp.1.weight", "mlp.1.bias"):
        sd[k] = torch.from_numpy(W[k].copy())
    if "z_mean" in sd:  # the first stage lifts to the viewpoints in its graph (the fovea does not)
        z = [W[i] for n in model.graph.node if n.op_type == "Add" for i in n.input
             if i in W and W[i].shape == (cfg.n_points, 1)]
        if len(z) != 1:
            raise ValueError(f"{path}: expected one per-keypoint depth mean, found {len(z)}")
        sd["z_mean"] = torch.from_numpy(z[0][:, 0].copy())  # the shipped training data's, not the template's
    missing = [n for n, _, _ in pairs if n not in done]
    if missing:
        raise ValueError(f"{path}: the ONNX model has no weights for {missing}")
    net.load_state_dict(sd)
    return net


def _unfold_head(model: onnx.ModelProto, W: dict, cfg: NetConfig, sd: dict) -> None:
    """Undo ``graph_rewrite._fold_keypoint_maps``: keypoint maps (1x1 conv) and the MLP's first Linear.

    The fold keeps ``A`` (the 1x1 weights), ``W0`` per map and one bias per keypoint and hidden unit,
    ``bias[k] = bc[k] @ W0.sum(pixels) + b0``; (bc, b0) is recovered exactly (the fold made it), with the
    maps' biases of zero mean over the keypoints (any other choice gives the same function)."""
    base = "keypoint_maps_Conv"
    A, W0c, bias = W[f"{base}_A"], W[f"{base}_W0_per_map"], W[f"{base}_bias"]
    m, c = cfg.n_points, 2
    C = A.shape[1] // c
    sd["keypoint_maps.weight"] = torch.from_numpy(A.reshape(m * c, C)[:, :, None, None].copy())
    S = W0c.sum(1)  # (c, H)
    H = S.shape[1]
    b0 = bias.mean(0)  # the freedom fixed by a zero mean of the maps' biases over the keypoints
    bc, *_ = np.linalg.lstsq(S.T.astype(np.float64), (bias - b0).T.astype(np.float64), rcond=None)  # (c, m)
    x = np.concatenate([bc.T.reshape(-1), b0])
    sd["keypoint_maps.bias"] = torch.from_numpy(x[:m * c].astype(np.float32))
    sd["mlp.0.weight"] = torch.from_numpy(W0c.reshape(-1, H).T.copy())
    sd["mlp.0.bias"] = torch.from_numpy(x[m * c:].astype(np.float32))


@torch.no_grad()
def restore_batch_statistics(net: nn.Module, images: torch.Tensor) -> None:
    """Give every BatchNorm over a folded convolution the mean and spread of its input on ``images`` (N, 3, S,
    S, the training's normalization), with weight and bias set so its output is unchanged: in training mode
    (batch statistics) the network then computes what the shipped one does, up to batch-to-batch variation."""
    stats = {}

    def hook(mod, inp, out):
        x = inp[0].float()
        stats[mod] = (x.mean((0, 2, 3)), x.var((0, 2, 3), unbiased=False))

    bns = [m for m in net.modules() if isinstance(m, nn.BatchNorm2d)]
    hs = [m.register_forward_hook(hook) for m in bns]
    try:
        net.eval()(images)  # eval: each BatchNorm is the identity-plus-bias the fold left
    finally:
        for h in hs:
            h.remove()
    for bn in bns:
        mean, var = stats[bn]
        scale = bn.weight / torch.sqrt(bn.running_var + bn.eps)  # today's affine map: y * scale + shift
        shift = bn.bias - bn.running_mean * scale
        std = torch.sqrt(var + bn.eps)
        bn.weight.copy_(scale * std)
        bn.bias.copy_(shift + scale * mean)
        bn.running_mean.copy_(mean)
        bn.running_var.copy_(var)
