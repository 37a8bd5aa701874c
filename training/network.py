"""The perspective generator (paper III.A): a fully convolutional network, image -> n x m x 3 clouds.

A small residual encoder brings the h x v x 3 image down to a 4x4 feature map; a
1x1 convolution narrows it and a final convolution whose kernel covers the whole
map produces the n*m*3 outputs (a "fully connected" layer written as a
convolution, which keeps where in the image each feature was).  The output is
de-normalized inside the network (per-coordinate mean and std of the training
targets), so the exported ONNX model returns metres in each viewpoint frame.
"""
from __future__ import annotations

from dataclasses import asdict, dataclass

import torch
from torch import nn


@dataclass(frozen=True)
class NetConfig:
    input_size: int = 128
    n_views: int = 4
    n_points: int = 200
    widths: tuple[int, ...] = (32, 48, 96, 160, 256)  # one stage per halving after the stem
    blocks: tuple[int, ...] = (1, 2, 2, 2, 1)
    head_channels: int = 48

    def to_dict(self) -> dict:
        return asdict(self)


class ResBlock(nn.Module):
    def __init__(self, cin: int, cout: int, stride: int):
        super().__init__()
        self.conv1 = nn.Conv2d(cin, cout, 3, stride, 1, bias=False)
        self.bn1 = nn.BatchNorm2d(cout)
        self.conv2 = nn.Conv2d(cout, cout, 3, 1, 1, bias=False)
        self.bn2 = nn.BatchNorm2d(cout)
        self.skip = None
        if stride != 1 or cin != cout:
            self.skip = nn.Sequential(nn.Conv2d(cin, cout, 1, stride, bias=False), nn.BatchNorm2d(cout))
        self.act = nn.ReLU(inplace=True)

    def forward(self, x):
        y = self.act(self.bn1(self.conv1(x)))
        y = self.bn2(self.conv2(y))
        return self.act(y + (x if self.skip is None else self.skip(x)))


class PerspectiveGenerator(nn.Module):
    def __init__(self, cfg: NetConfig, out_mean: torch.Tensor | None = None, out_std: torch.Tensor | None = None):
        super().__init__()
        self.cfg = cfg
        c0 = cfg.widths[0]
        self.stem = nn.Sequential(nn.Conv2d(3, c0, 3, 2, 1, bias=False), nn.BatchNorm2d(c0), nn.ReLU(inplace=True))
        layers, cin = [], c0
        for i, (w, b) in enumerate(zip(cfg.widths, cfg.blocks, strict=True)):
            for k in range(b):
                layers.append(ResBlock(cin, w, 2 if (k == 0 and i > 0) else 1))
                cin = w
        self.encoder = nn.Sequential(*layers)
        feat = cfg.input_size // 2 ** len(cfg.widths)
        if feat < 1 or cfg.input_size % 2 ** len(cfg.widths):
            raise ValueError(f"input_size {cfg.input_size} must be a multiple of {2 ** len(cfg.widths)}")
        n_out = cfg.n_views * cfg.n_points * 3
        self.head = nn.Sequential(
            nn.Conv2d(cin, cfg.head_channels, 1, bias=False), nn.BatchNorm2d(cfg.head_channels), nn.ReLU(inplace=True),
            nn.Dropout(0.1),
            nn.Conv2d(cfg.head_channels, n_out, feat),  # kernel = the whole feature map
        )
        shape = (cfg.n_views, cfg.n_points, 3)
        self.register_buffer("out_mean", torch.zeros(shape) if out_mean is None else out_mean.reshape(shape).float())
        self.register_buffer("out_std", torch.ones(shape) if out_std is None else out_std.reshape(shape).float())

    def forward_normalized(self, x: torch.Tensor) -> torch.Tensor:
        y = self.head(self.encoder(self.stem(x)))
        return y.reshape(x.shape[0], self.cfg.n_views, self.cfg.n_points, 3)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """Normalized NCHW RGB image -> clouds (B, n, m, 3) in metres."""
        return self.forward_normalized(x) * self.out_std + self.out_mean


def count_parameters(model: nn.Module) -> int:
    return sum(p.numel() for p in model.parameters())
