"""The perspective generator (paper III.A): a fully convolutional network, image -> n x m x 3 clouds.

Three heads share one small residual encoder:

``heatmap`` (run v1)
    A feature pyramid brings the encoder back to 1/8 of the input; per viewpoint
    and keypoint a 1x1 convolution gives a heatmap logit and a depth map.  A
    soft-argmax reads the keypoint's pixel and depth (integral regression), which
    the fixed, calibrated camera lifts to 3-D and the viewpoint transform ``T_V``
    carries into that viewpoint's frame.  Each viewpoint has its own head, so the n
    clouds are n independent predictions, as in the paper; the geometry is a fixed
    layer inside the graph and the ONNX model returns metres in each viewpoint frame.
    Pixels are learned far faster than free 3-D coordinates: the paper's network
    regresses them directly, which on a CPU budget stays at ~100 mm (run v0).

``coord`` (the default; coordinate classification, SimCC / RTMPose style; run v2)
    The same pyramid feature map (1/8); per keypoint a 1x1 convolution gives a small
    map, flattened into one feature vector; a shared MLP turns it into a
    distribution over the image columns and one over the rows (``coord_bins_per_px``
    bins per input pixel) and one depth per viewpoint.  The 1-D soft-argmaxes read
    sub-pixel positions without a full-resolution heatmap for every keypoint: a stride-4
    heatmap is 3-5x the training time here.  The pixel is shared by the n viewpoints
    (it is one point seen by one camera: separate heatmaps per view only repeat it,
    measured on run v1: the four views' errors agree to 0.1 mm); each viewpoint keeps
    its own depth, then the same fixed lifting as the heatmap head.

``regression`` (the paper's literal form, run v0)
    The encoder's 4x4 map, a 1x1 convolution and a final convolution whose kernel
    covers the whole map produce the n*m*3 outputs, de-normalized inside the
    network (per-coordinate mean and std of the training targets).
"""
from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn


@dataclass(frozen=True)
class NetConfig:
    input_size: int = 128
    n_views: int = 4
    n_points: int = 200
    widths: tuple[int, ...] = (32, 48, 96, 160, 256)  # one stage per halving after the stem
    blocks: tuple[int, ...] = (1, 2, 2, 2, 1)
    head_channels: int = 48
    head: str = "coord"  # "coord", "heatmap" or "regression"
    decoder_channels: int = 64
    heatmap_stride: int = 8  # 4 is 4x the softmax work for the n*m heatmaps, too slow to train here
    coord_bins_per_px: int = 2  # coord head: bins per input pixel along each image axis
    coord_hidden: int = 256  # coord head: width of the shared per-keypoint MLP
    # coord head: also a logit for which of the shoulder's near-twins the image shows (``twin_side``), read from
    # the deepest encoder map.  The clouds' loss hardly tells the twins apart (their keypoints lie 50-133 mm from
    # each other, about the network's mean error), so the half turns of joint 1 get their own signal.
    twin_head: bool = False
    twin_hidden: int = 128

    def to_dict(self) -> dict:
        return asdict(self)

    @staticmethod
    def from_dict(d: dict) -> NetConfig:
        """``to_dict``'s output, also after a JSON round trip (its lists back to the config's tuples)."""
        return NetConfig(**{k: tuple(v) if isinstance(v, list) else v for k, v in d.items()})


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


def _encoder_stages(cfg: NetConfig) -> tuple[nn.Module, nn.ModuleList, list[int]]:
    c0 = cfg.widths[0]
    stem = nn.Sequential(nn.Conv2d(3, c0, 3, 2, 1, bias=False), nn.BatchNorm2d(c0), nn.ReLU(inplace=True))
    stages, cin = [], c0
    for i, (w, b) in enumerate(zip(cfg.widths, cfg.blocks, strict=True)):
        blocks = []
        for k in range(b):
            blocks.append(ResBlock(cin, w, 2 if (k == 0 and i > 0) else 1))
            cin = w
        stages.append(nn.Sequential(*blocks))
    return stem, nn.ModuleList(stages), list(cfg.widths)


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

    @property
    def output_shape(self) -> tuple[int, int, int]:
        return tuple(self.out_mean.shape)


@dataclass
class LiftGeometry:
    """The fixed geometry the heatmap head lifts pixels with: the network-input camera and the viewpoints.

    ``K``: intrinsics of the network input (the crop, resized); ``T_base_camera``: the
    calibrated camera pose; ``T_V``: (n, 4, 4) base -> viewpoint; ``z_mean``: (m,) mean
    camera depth of each keypoint over the training set (the depth maps regress around it).
    """
    K: np.ndarray
    T_base_camera: np.ndarray
    T_V: np.ndarray
    z_mean: np.ndarray

    @staticmethod
    def placeholder(n_views: int, n_points: int) -> LiftGeometry:
        """Shapes only; a checkpoint's state dict fills the values."""
        return LiftGeometry(np.eye(3), np.eye(4), np.tile(np.eye(4), (n_views, 1, 1)), np.full(n_points, 2.5))


class _Pyramid(nn.Module):
    """Encoder + feature pyramid back to 1/heatmap_stride of the input: what every pixel head starts from."""

    def __init__(self, cfg: NetConfig):
        super().__init__()
        self.cfg = cfg
        if cfg.input_size % 2 ** len(cfg.widths):
            raise ValueError(f"input_size {cfg.input_size} must be a multiple of {2 ** len(cfg.widths)}")
        self.stem, self.stages, widths = _encoder_stages(cfg)
        D = cfg.decoder_channels
        s = cfg.heatmap_stride
        self.first = {4: 1, 8: 2, 16: 3}.get(s)  # stage i of the encoder has stride 2 ** (i + 1)
        if self.first is None or self.first >= len(widths):
            raise ValueError(f"heatmap_stride {s} must be 4, 8 or 16 and above the encoder's depth")
        # laterals from the heatmap stride to the deepest stage
        self.lateral = nn.ModuleList(
            nn.Sequential(nn.Conv2d(w, D, 1, bias=False), nn.BatchNorm2d(D)) for w in widths[self.first:])
        self.smooth = nn.ModuleList(ResBlock(D, D, 1) for _ in widths[self.first:-1])

    def features(self, x: torch.Tensor) -> torch.Tensor:
        return self.features_and_deepest(x)[0]

    def features_and_deepest(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """The pyramid's map at the heatmap stride, and the encoder's deepest map (what a global head reads)."""
        f, feats = self.stem(x), []
        for st in self.stages:
            f = st(f)
            feats.append(f)
        feats = feats[self.first:]
        p = self.lateral[-1](feats[-1])
        for i in range(len(feats) - 2, -1, -1):
            p = F.interpolate(p, scale_factor=2.0, mode="nearest") + self.lateral[i](feats[i])
            p = self.smooth[i](p)
        return p, feats[-1]


class _PyramidLifter(_Pyramid):
    """What the heatmap and coord heads share: the pyramid, and the fixed camera -> viewpoint lifting."""

    depth_scale = 0.5  # metres per unit of the depth output

    def __init__(self, cfg: NetConfig, geometry: LiftGeometry):
        super().__init__(cfg)
        n, m = cfg.n_views, cfg.n_points
        g = geometry
        K = torch.as_tensor(np.asarray(g.K), dtype=torch.float32)
        self.register_buffer("K_input", K)
        M = np.asarray(g.T_V, dtype=np.float64) @ np.asarray(g.T_base_camera, dtype=np.float64)  # camera -> view
        self.register_buffer("R_view_camera", torch.as_tensor(M[:, :3, :3], dtype=torch.float32))
        self.register_buffer("t_view_camera", torch.as_tensor(M[:, :3, 3], dtype=torch.float32))
        self.register_buffer("z_mean", torch.as_tensor(np.asarray(g.z_mean), dtype=torch.float32))
        if self.R_view_camera.shape[0] != n or self.z_mean.shape[0] != m:
            raise ValueError(f"geometry for {self.R_view_camera.shape[0]} views / {self.z_mean.shape[0]} points, "
                             f"network for {n} / {m}")

    @property
    def output_shape(self) -> tuple[int, int, int]:
        return (self.cfg.n_views, self.cfg.n_points, 3)

    def _to_views(self, uv: torch.Tensor, z: torch.Tensor) -> torch.Tensor:
        """Input pixels (B, n, m, 2) and camera depths (B, n, m), float32 -> points (B, n, m, 3) in each view frame."""
        K = self.K_input
        X = torch.stack(((uv[..., 0] - K[0, 2]) / K[0, 0] * z, (uv[..., 1] - K[1, 2]) / K[1, 1] * z, z), dim=-1)
        return X @ self.R_view_camera.transpose(1, 2) + self.t_view_camera[:, None, :]


class HeatmapPerspectiveGenerator(_PyramidLifter):
    """Encoder + feature pyramid -> per-viewpoint keypoint heatmaps and depths -> n x m x 3 clouds (metres)."""

    def __init__(self, cfg: NetConfig, geometry: LiftGeometry):
        super().__init__(cfg, geometry)
        n, m, s = cfg.n_views, cfg.n_points, cfg.heatmap_stride
        self.head = nn.Conv2d(cfg.decoder_channels, n * m * 2, 1)
        nn.init.normal_(self.head.weight, std=1e-3)
        nn.init.zeros_(self.head.bias)
        H = cfg.input_size // s
        c = torch.arange(H, dtype=torch.float32) * s + (s - 1) / 2  # centre of each cell, in input pixels
        self.register_buffer("grid_uv", torch.stack((c.repeat(H), c.repeat_interleave(H)), 1))  # (H*H, 2) row-major

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """Normalized NCHW RGB image -> clouds (B, n, m, 3) in metres, in each viewpoint frame."""
        return self.lift(self.head(self.features(x)))

    def forward_with_logits(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Clouds and the heatmap logits (B, H*W, n, m), float32, for the training's heatmap loss."""
        return self._lift(self.head(self.features(x)))

    def lift(self, out: torch.Tensor) -> torch.Tensor:
        """Head output (B, n*m*2, H, W): heatmap logit and depth map per view and keypoint -> clouds (B, n, m, 3)."""
        return self._lift(out)[0]

    def _lift(self, out: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        B, _, H, W = out.shape
        n, m = self.cfg.n_views, self.cfg.n_points
        with torch.autocast("cpu", enabled=False):  # the geometry needs float32 (bf16 = 1 cm at 2.5 m)
            # (B, H*W, n*m, 2): a view of a channels_last tensor, no copy
            out = out.permute(0, 2, 3, 1).reshape(B, H * W, n * m, 2).float()
            p = torch.softmax(out[..., 0], dim=1)
            uv = torch.einsum("bkc,kd->bcd", p, self.grid_uv).reshape(B, n, m, 2)
            z = self.z_mean + self.depth_scale * (p * out[..., 1]).sum(1).reshape(B, n, m)
            return self._to_views(uv, z), out[..., 0].reshape(B, H * W, n, m)

    def heatmap_loss(self, logits: torch.Tensor, uv: torch.Tensor) -> torch.Tensor:
        """Cross-entropy of each view's heatmap (``forward_with_logits`` logits) against the true pixels (B, m, 2)."""
        t = self.heatmap_targets(uv)[:, :, None, :]  # the same pixel in each view's heatmap
        return -(t * torch.log_softmax(logits, dim=1)).sum(1).mean()

    def heatmap_targets(self, uv: torch.Tensor) -> torch.Tensor:
        """True pixels (B, m, 2) -> (B, H*W, m) distributions whose expectation over the cell centres is ``uv``.

        Bilinear splat onto the four nearest cell centres (clamped at the border).
        """
        s = self.cfg.heatmap_stride
        H = self.cfg.input_size // s
        tx, ty = _splat_1d(uv[..., 0], H, 1 / s), _splat_1d(uv[..., 1], H, 1 / s)  # (B, m, H) each
        B, m, _ = uv.shape
        return (ty[..., :, None] * tx[..., None, :]).reshape(B, m, H * H).transpose(1, 2)  # row-major cells


def _splat_1d(x: torch.Tensor, n_bins: int, per_px: float) -> torch.Tensor:
    """Coordinates (...,) in input pixels -> (..., n_bins) two-bin distributions whose expectation is ``x``.

    Bin j is centred at ``(j + 0.5) / per_px - 0.5`` px (``per_px`` < 1: cells of 1 / per_px pixels, the
    heatmap's); clamped at the border.
    """
    g = ((x + 0.5) * per_px - 0.5).clamp(0, n_bins - 1 - 1e-4)
    i0 = g.floor()
    f = g - i0
    t = torch.zeros(*x.shape, n_bins)
    i0 = i0.long()[..., None]
    t.scatter_add_(-1, i0, (1 - f)[..., None])
    t.scatter_add_(-1, (i0 + 1).clamp(max=n_bins - 1), f[..., None])
    return t


def _build_coord_head(net: nn.Module, cfg: NetConfig, n_depths: int) -> None:
    """The coordinate-classification head on ``net``: per keypoint a small map, a shared MLP, column / row
    logits (``coord_bins_per_px`` bins per input pixel) and ``n_depths`` depth outputs."""
    m, D, c = cfg.n_points, cfg.decoder_channels, 2
    H = cfg.input_size // cfg.heatmap_stride
    net.n_bins = cfg.input_size * cfg.coord_bins_per_px
    net.keypoint_maps = nn.Conv2d(D, m * c, 1)
    net.mlp = nn.Sequential(nn.Linear(c * H * H, cfg.coord_hidden), nn.LayerNorm(cfg.coord_hidden), nn.GELU())
    net.out_x = nn.Linear(cfg.coord_hidden, net.n_bins)
    net.out_y = nn.Linear(cfg.coord_hidden, net.n_bins)
    net.out_z = nn.Linear(cfg.coord_hidden, n_depths)
    for lin in (net.out_x, net.out_y, net.out_z):
        nn.init.normal_(lin.weight, std=1e-3)
        nn.init.zeros_(lin.bias)
    k = cfg.coord_bins_per_px
    net.register_buffer("bin_px", (torch.arange(net.n_bins, dtype=torch.float32) + 0.5) / k - 0.5)


def _build_twin_head(net: nn.Module, cfg: NetConfig) -> None:
    """``cfg.twin_head``: an MLP from the deepest encoder map (flattened: where things are matters) to one logit,
    the image's shoulder-twin side (:func:`twin_side_target`)."""
    S = cfg.input_size // 2 ** len(cfg.widths)
    net.twin = nn.Sequential(nn.Flatten(), nn.Linear(cfg.widths[-1] * S * S, cfg.twin_hidden), nn.GELU(),
                             nn.Linear(cfg.twin_hidden, 1))


def twin_side_target(q2: torch.Tensor, width_deg: float = 3.0) -> torch.Tensor:
    """Joint 2 (rad, any shape) -> the twin-side label in [0, 1]: 1 when joint 2 leans forward of vertical
    (q2 > -90 deg), 0 behind it.  The shoulder's near-twin (``RobotModel.shoulder_twin``: q2 -> -180 deg - q2)
    always lands on the other side; soft over a few degrees at vertical, where the two are told apart by joint 1
    and 3 anyway."""
    return torch.sigmoid((q2 + torch.pi / 2) / np.radians(width_deg))


class _CoordHeadMixin:
    """Forward pieces of the coordinate-classification head (built by :func:`_build_coord_head`)."""

    def _heads(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        return self._heads_twin(x)[:3]

    def _heads_twin(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor | None]:
        """Column and row logits, depths, and the twin-side logit (B,) (None without ``cfg.twin_head``)."""
        f, deep = self.features_and_deepest(x)
        f = self.keypoint_maps(f)  # (B, m*c, H, W)
        B = f.shape[0]
        h = self.mlp(f.reshape(B, self.cfg.n_points, -1))  # (B, m, hidden)
        t = self.twin(deep)[:, 0] if getattr(self, "twin", None) is not None else None
        return self.out_x(h), self.out_y(h), self.out_z(h), t

    def _pixels(self, lx: torch.Tensor, ly: torch.Tensor) -> torch.Tensor:
        """1-D soft-argmaxes -> (B, m, 2) input pixels, float32."""
        u = torch.softmax(lx.float(), -1) @ self.bin_px
        v = torch.softmax(ly.float(), -1) @ self.bin_px
        return torch.stack((u, v), -1)

    def heatmap_loss(self, logits: tuple[torch.Tensor, torch.Tensor], uv: torch.Tensor) -> torch.Tensor:
        """Cross-entropy of the column and row distributions against the true pixels (B, m, 2)."""
        k, nb = self.cfg.coord_bins_per_px, self.n_bins
        lx, ly = logits[:2]
        return -(_splat_1d(uv[..., 0], nb, k) * torch.log_softmax(lx, -1)).sum(-1).mean() \
            - (_splat_1d(uv[..., 1], nb, k) * torch.log_softmax(ly, -1)).sum(-1).mean()


class CoordPerspectiveGenerator(_CoordHeadMixin, _PyramidLifter):
    """Encoder + feature pyramid -> per-keypoint column/row distributions and per-view depths -> clouds (metres)."""

    def __init__(self, cfg: NetConfig, geometry: LiftGeometry):
        super().__init__(cfg, geometry)
        _build_coord_head(self, cfg, cfg.n_views)
        self.twin = None
        if cfg.twin_head:
            _build_twin_head(self, cfg)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self._lift_coord(*self._heads(x))

    def forward_with_logits(self, x: torch.Tensor) -> tuple[torch.Tensor, tuple[torch.Tensor, ...]]:
        """Clouds and the logits the training's losses read: (columns, rows), and the twin side's with
        ``cfg.twin_head``."""
        lx, ly, dz, t = self._heads_twin(x)
        logits = (lx.float(), ly.float()) if t is None else (lx.float(), ly.float(), t.float())
        return self._lift_coord(lx, ly, dz), logits

    def forward_with_twin(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Clouds and the twin-side probability (B,) (``cfg.twin_head``)."""
        if self.twin is None:
            raise ValueError("this network has no twin head (NetConfig.twin_head)")
        lx, ly, dz, t = self._heads_twin(x)
        return self._lift_coord(lx, ly, dz), torch.sigmoid(t.float())

    def _lift_coord(self, lx: torch.Tensor, ly: torch.Tensor, dz: torch.Tensor) -> torch.Tensor:
        with torch.autocast("cpu", enabled=False):  # the geometry needs float32
            z = self.z_mean + self.depth_scale * dz.float().transpose(1, 2)  # (B, n, m)
            uv = self._pixels(lx, ly)[:, None].expand(-1, z.shape[1], -1, -1)  # one pixel for every view
            return self._to_views(uv, z)


class FoveaNet(_CoordHeadMixin, _Pyramid):
    """The wrist fovea's network (:mod:`armpose_ros.fovea`): fovea image -> per wrist keypoint its fovea
    pixel (u, v) and depth offset dz from the anchor (m), (B, m, 3).

    The coord head of the perspective generator on the fovea; no lifting inside the graph, because
    the fovea's rotation and scale change with every image (the runtime lifts, in numpy).
    """

    depth_scale = 0.1  # metres per unit of the depth output: the wrist spans +-0.2 m about its anchor

    def __init__(self, cfg: NetConfig):
        super().__init__(cfg)
        _build_coord_head(self, cfg, 1)

    @property
    def output_shape(self) -> tuple[int, int]:
        return (self.cfg.n_points, 3)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self._uvdz(*self._heads(x))

    def forward_with_logits(self, x: torch.Tensor) -> tuple[torch.Tensor, tuple[torch.Tensor, torch.Tensor]]:
        lx, ly, dz = self._heads(x)
        return self._uvdz(lx, ly, dz), (lx.float(), ly.float())

    def _uvdz(self, lx, ly, dz) -> torch.Tensor:
        with torch.autocast("cpu", enabled=False):
            return torch.cat((self._pixels(lx, ly), self.depth_scale * dz.float()), -1)


HEADS = ("coord", "heatmap", "regression")


def build_network(cfg: NetConfig, geometry: LiftGeometry | None = None, out_mean=None, out_std=None) -> nn.Module:
    """The network ``cfg.head`` names; without ``geometry`` (loading a checkpoint) its buffers are placeholders."""
    if cfg.twin_head and cfg.head != "coord":
        raise ValueError(f"the twin head is built on the coord head only, not {cfg.head!r}")
    if cfg.head == "heatmap":
        return HeatmapPerspectiveGenerator(cfg, geometry or LiftGeometry.placeholder(cfg.n_views, cfg.n_points))
    if cfg.head == "coord":
        return CoordPerspectiveGenerator(cfg, geometry or LiftGeometry.placeholder(cfg.n_views, cfg.n_points))
    if cfg.head == "regression":
        return PerspectiveGenerator(cfg, out_mean, out_std)
    raise ValueError(f"unknown head {cfg.head!r}: one of {', '.join(HEADS)}")


def camera_depths(P_base: np.ndarray, T_base_camera: np.ndarray) -> np.ndarray:
    """Depth (camera z, m) of base-frame points (..., 3)."""
    T = np.linalg.inv(np.asarray(T_base_camera, dtype=np.float64))
    return P_base @ T[2, :3] + T[2, 3]


def count_parameters(model: nn.Module) -> int:
    return sum(p.numel() for p in model.parameters())
