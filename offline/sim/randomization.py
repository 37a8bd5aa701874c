"""Domain randomization for the synthetic data: configuration, validation and per-frame sampling.

Everything random about a training image except the robot pose is drawn here from the
ranges in ``config/datagen.yaml`` (paper section IV: distractor objects, colour intensity
of the robot and of the scene, textures of walls and floor, number / position / intensity
of lights; plus calibration jitter and image noise and blur).  Every section has an
``enabled`` switch; a disabled section falls back to a fixed nominal value (nominal
colours, plain grey room, two fixed lights, no distractors, the calibrated camera, a
clean image).

Ranges are ``[low, high]`` pairs, sampled uniformly.  :func:`load_config` refuses unknown
keys and :func:`validate_config` checks every value (unknown texture kinds or shapes,
negative or reversed ranges, probabilities outside [0, 1], an image size <= 0), each
error naming the offending key, so that a bad file fails before anything is rendered.
"""
from __future__ import annotations

import colorsys
import dataclasses
from dataclasses import dataclass, field, fields
from pathlib import Path

import numpy as np
import yaml

from armpose_ros.camera import CameraModel
from offline.sim.render import MAX_PLANES, SHAPES, Distractor, Light, Plane, SceneParams, default_scene, wall

TEXTURE_KINDS = ("noise", "checker", "gradient", "stripes")


class ConfigError(ValueError):
    """A datagen configuration value is invalid; the message names the key."""


# --------------------------------------------------------------------------------------
# configuration
# --------------------------------------------------------------------------------------
@dataclass
class RenderConfig:
    width: int = 128  # network input size: training images are rendered at this size directly
    height: int = 128
    camera: str = "config/camera.yaml"  # calibrated camera (intrinsics + extrinsics)
    crop: str = "workspace"  # "workspace": the square workspace crop resized to width x height; "full": whole image
    tool: str = "gripper"
    mesh_reduction: float = 0.8  # fraction of robot mesh triangles removed for rendering (0: full meshes)
    store_depth: bool = False  # also store depth (uint16 millimetres) in the shards
    shard_size: int = 1000
    visibility_samples: int = 200  # surface samples per link for the visibility labels
    max_distractors: int = 16
    supersample: int = 1  # render at this multiple of width x height, then area-average down (anti-aliasing,
    # as the runtime's area resize of a real 640x480 frame); masks and depth take the centre sample


@dataclass
class PosesConfig:
    check_self_collision: bool = True
    check_floor: bool = True
    floor_clearance: float = 0.01  # metres above the floor every link (except the base) must stay
    self_clearance: float = 0.0  # metres between non-adjacent links (convex hulls)
    limit_margin_deg: float = 0.0
    ranges_deg: list | None = None  # optional per-joint [lo, hi] (deg), intersected with the limits


@dataclass
class CameraJitterConfig:
    enabled: bool = True
    translation: float = 0.01  # metres, uniform in [-t, t] per axis
    rotation_deg: float = 0.5  # degrees, uniform per axis of a small rotation in the camera frame
    focal_rel: float = 0.01  # relative, one factor for fx and fy (square pixels)
    principal_px: float = 2.0  # pixels of the calibrated image, per coordinate


@dataclass
class DistractorConfig:
    enabled: bool = True
    count: list = field(default_factory=lambda: [2, 9])  # background objects
    shapes: list = field(default_factory=lambda: list(SHAPES))
    size: list = field(default_factory=lambda: [0.04, 0.35])  # half extent / radius (m)
    region_radius: list = field(default_factory=lambda: [0.45, 2.6])  # distance from the base (m)
    floating_prob: float = 0.3  # else resting on the floor
    occluders: list = field(default_factory=lambda: [1, 2])  # objects between the camera and the arm
    occluder_prob: float = 0.5  # probability that a frame has any occluders
    occluder_size: list = field(default_factory=lambda: [0.03, 0.12])
    occluder_position: list = field(default_factory=lambda: [0.3, 0.85])  # fraction of the camera-to-link ray
    textured_prob: float = 0.4


@dataclass
class RobotColorConfig:
    enabled: bool = True
    intensity: list = field(default_factory=lambda: [0.55, 1.3])  # factor on the nominal colours
    hue_shift_deg: float = 8.0
    saturation: list = field(default_factory=lambda: [0.75, 1.1])
    per_link_intensity: float = 0.08  # extra relative variation per link
    specular: list = field(default_factory=lambda: [0.05, 0.6])
    shininess: list = field(default_factory=lambda: [0.1, 0.8])


@dataclass
class SceneColorConfig:
    enabled: bool = True
    intensity: list = field(default_factory=lambda: [0.35, 1.25])  # factor on floor / wall / object colours
    saturation: list = field(default_factory=lambda: [0.0, 0.7])
    tint: float = 0.5  # how far a texture's tint may move from white


@dataclass
class TextureConfig:
    enabled: bool = True
    kinds: list = field(default_factory=lambda: list(TEXTURE_KINDS))
    bank_size: int = 48  # textures made once per process (from the dataset seed) and reassigned per frame
    resolution: int = 128
    prob: float = 0.85  # probability that the floor / a wall is textured (else plain)
    repeat: list = field(default_factory=lambda: [0.4, 3.0])  # texture repetitions per metre


@dataclass
class RoomConfig:
    enabled: bool = True
    wall_distance: list = field(default_factory=lambda: [1.4, 4.0])  # from the base (m)
    wall_height: list = field(default_factory=lambda: [2.2, 4.0])
    walls: list = field(default_factory=lambda: [2, 4])  # how many of the four walls exist


@dataclass
class LightConfig:
    enabled: bool = True
    count: list = field(default_factory=lambda: [1, 4])
    radius: list = field(default_factory=lambda: [0.5, 4.0])  # horizontal distance from the base (m)
    height: list = field(default_factory=lambda: [1.0, 3.5])
    total_intensity: list = field(default_factory=lambda: [0.7, 1.8])  # diffuse, shared by the lights
    ambient: list = field(default_factory=lambda: [0.15, 0.5])
    specular: list = field(default_factory=lambda: [0.0, 0.4])
    directional_prob: float = 0.3
    color_temperature: float = 0.15  # max tint of a light away from white
    shadow_prob: float = 0.0  # shadows cost an extra pass per light; off by default
    shadow_size: int = 1024  # shadow map resolution (texels per side): lower renders faster, with coarser edges


@dataclass
class NoiseConfig:
    enabled: bool = True
    prob: float = 0.8
    sigma: list = field(default_factory=lambda: [1.0, 8.0])  # gaussian, in 8-bit levels


@dataclass
class BlurConfig:
    enabled: bool = True
    prob: float = 0.35
    sigma: list = field(default_factory=lambda: [0.3, 1.2])  # gaussian, in pixels


@dataclass
class FoveaConfig:
    """The wrist fovea's data (:mod:`armpose_ros.fovea`): render it instead of the workspace crop."""
    enabled: bool = False
    size: int = 96  # fovea pixels per side; render.width and render.height must equal it
    half_width_m: float = 0.32  # metres the fovea spans either side of its anchor
    links: list = field(default_factory=lambda: ["link_5", "link_6"])  # the links the fovea refines
    anchor_noise_m: list = field(default_factory=lambda: [0.03, 0.03, 0.06])  # std of the anchor's error (x, y,
    # depth in the camera frame): the first stage's error on the wrist centroid, which the run-time anchor has
    outlier_prob: float = 0.2  # fraction of anchors with the larger error below (the first stage's tail)
    outlier_noise_m: list = field(default_factory=lambda: [0.08, 0.08, 0.15])


@dataclass
class DatagenConfig:
    render: RenderConfig = field(default_factory=RenderConfig)
    poses: PosesConfig = field(default_factory=PosesConfig)
    camera_jitter: CameraJitterConfig = field(default_factory=CameraJitterConfig)
    distractors: DistractorConfig = field(default_factory=DistractorConfig)
    robot_color: RobotColorConfig = field(default_factory=RobotColorConfig)
    scene_color: SceneColorConfig = field(default_factory=SceneColorConfig)
    textures: TextureConfig = field(default_factory=TextureConfig)
    room: RoomConfig = field(default_factory=RoomConfig)
    lights: LightConfig = field(default_factory=LightConfig)
    noise: NoiseConfig = field(default_factory=NoiseConfig)
    blur: BlurConfig = field(default_factory=BlurConfig)
    fovea: FoveaConfig = field(default_factory=FoveaConfig)

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)


def _from_dict(cls, d, path: str):
    if d is None:
        return cls()
    if not isinstance(d, dict):
        raise ConfigError(f"{path}: expected a mapping, got {type(d).__name__}")
    known = {f.name: f for f in fields(cls)}
    unknown = sorted(set(d) - set(known))
    if unknown:
        raise ConfigError(f"{path}: unknown key(s) {unknown}; known: {sorted(known)}")
    kw = {}
    for k, v in d.items():
        default = known[k].default_factory() if known[k].default_factory is not dataclasses.MISSING \
            else known[k].default
        if dataclasses.is_dataclass(default):
            kw[k] = _from_dict(type(default), v, f"{path}.{k}")
        else:
            kw[k] = v
    return cls(**kw)


def config_from_dict(d: dict | None) -> DatagenConfig:
    cfg = _from_dict(DatagenConfig, d or {}, "datagen")
    validate_config(cfg)
    return cfg


def load_config(path=None, overrides: dict | None = None) -> DatagenConfig:
    """Read and validate a datagen YAML (``None``: the built-in defaults); ``overrides`` is a
    nested dict merged over the file."""
    d = {}
    if path is not None:
        path = Path(path)
        if not path.is_file():
            raise FileNotFoundError(f"datagen config not found: {path}")
        try:
            d = yaml.safe_load(path.read_text()) or {}
        except yaml.YAMLError as e:
            raise ConfigError(f"datagen config {path} is not valid YAML: {e}") from e
    if overrides:
        d = _merge(d, overrides)
    try:
        return config_from_dict(d)
    except ConfigError as e:
        raise ConfigError(f"{path or 'datagen config'}: {e}") from None


def _merge(a: dict, b: dict) -> dict:
    out = dict(a)
    for k, v in b.items():
        out[k] = _merge(out[k], v) if isinstance(v, dict) and isinstance(out.get(k), dict) else v
    return out


# --- validation ---------------------------------------------------------------------------
def _num(v, key, *, positive=False, nonneg=False, integer=False):
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not np.isfinite(v):
        raise ConfigError(f"{key}: expected a number, got {v!r}")
    if integer and int(v) != v:
        raise ConfigError(f"{key}: expected an integer, got {v!r}")
    if (positive or nonneg) and v < 0:
        raise ConfigError(f"{key}: negative value {v!r} is not allowed (must be {'>' if positive else '>='} 0)")
    if positive and v == 0:
        raise ConfigError(f"{key}: must be > 0, got {v!r}")
    return v


def _range(v, key, *, positive=False, nonneg=True, integer=False, lo=None, hi=None):
    if not isinstance(v, (list, tuple)) or len(v) != 2:
        raise ConfigError(f"{key}: expected a [low, high] pair, got {v!r}")
    a, b = (_num(x, key, positive=positive, nonneg=nonneg, integer=integer) for x in v)
    if a > b:
        raise ConfigError(f"{key}: low {a} is greater than high {b}")
    if lo is not None and a < lo:
        raise ConfigError(f"{key}: low {a} is below the minimum {lo}")
    if hi is not None and b > hi:
        raise ConfigError(f"{key}: high {b} is above the maximum {hi}")
    return a, b


def _prob(v, key):
    _num(v, key)
    if not 0.0 <= v <= 1.0:
        raise ConfigError(f"{key}: a probability must be in [0, 1], got {v!r}")


def _bool(v, key):
    if not isinstance(v, bool):
        raise ConfigError(f"{key}: expected true or false, got {v!r}")


def validate_config(cfg: DatagenConfig) -> DatagenConfig:
    """Check every value; raise :class:`ConfigError` naming the first bad key."""
    r = cfg.render
    _num(r.width, "render.width", positive=True, integer=True)
    _num(r.height, "render.height", positive=True, integer=True)
    if r.width > 4096 or r.height > 4096:
        raise ConfigError(f"render: image size {r.width}x{r.height} is larger than 4096")
    if r.crop not in ("workspace", "full"):
        raise ConfigError(f"render.crop: must be 'workspace' or 'full', got {r.crop!r}")
    if not isinstance(r.camera, str) or not r.camera:
        raise ConfigError(f"render.camera: expected a path, got {r.camera!r}")
    if not isinstance(r.tool, str):
        raise ConfigError(f"render.tool: expected a tool name, got {r.tool!r}")
    from armpose_ros.tool import TOOLS
    if r.tool not in TOOLS:
        raise ConfigError(f"render.tool: unknown tool {r.tool!r}; known: {', '.join(sorted(TOOLS))}")
    _num(r.mesh_reduction, "render.mesh_reduction", nonneg=True)
    if r.mesh_reduction >= 1:
        raise ConfigError(f"render.mesh_reduction: must be in [0, 1), got {r.mesh_reduction}")
    _bool(r.store_depth, "render.store_depth")
    _num(r.shard_size, "render.shard_size", positive=True, integer=True)
    _num(r.visibility_samples, "render.visibility_samples", positive=True, integer=True)
    _num(r.max_distractors, "render.max_distractors", nonneg=True, integer=True)
    _num(r.supersample, "render.supersample", positive=True, integer=True)

    fv = cfg.fovea
    _bool(fv.enabled, "fovea.enabled")
    _num(fv.size, "fovea.size", positive=True, integer=True)
    _num(fv.half_width_m, "fovea.half_width_m", positive=True)
    _prob(fv.outlier_prob, "fovea.outlier_prob")
    for key in ("anchor_noise_m", "outlier_noise_m"):
        v = getattr(fv, key)
        if not isinstance(v, (list, tuple)) or len(v) != 3:
            raise ConfigError(f"fovea.{key}: expected [x, y, depth] in metres, got {v!r}")
        for k, x in enumerate(v):
            _num(x, f"fovea.{key}[{k}]", nonneg=True)
    if not isinstance(fv.links, (list, tuple)) or not fv.links:
        raise ConfigError(f"fovea.links: expected a list of link names, got {fv.links!r}")
    if fv.enabled and (r.width != fv.size or r.height != fv.size):
        raise ConfigError(f"fovea: render.width and render.height must equal fovea.size ({fv.size}) when the "
                          f"fovea is rendered, got {r.width}x{r.height}")

    p = cfg.poses
    _bool(p.check_self_collision, "poses.check_self_collision")
    _bool(p.check_floor, "poses.check_floor")
    _num(p.floor_clearance, "poses.floor_clearance")
    _num(p.self_clearance, "poses.self_clearance", nonneg=True)
    _num(p.limit_margin_deg, "poses.limit_margin_deg", nonneg=True)
    if p.ranges_deg is not None:
        if not isinstance(p.ranges_deg, (list, tuple)):
            raise ConfigError(f"poses.ranges_deg: expected a list of [lo, hi] per joint, got {p.ranges_deg!r}")
        for i, rg in enumerate(p.ranges_deg):
            if rg is not None:
                _range(rg, f"poses.ranges_deg[{i}]", nonneg=False)

    j = cfg.camera_jitter
    _bool(j.enabled, "camera_jitter.enabled")
    for k in ("translation", "rotation_deg", "focal_rel", "principal_px"):
        _num(getattr(j, k), f"camera_jitter.{k}", nonneg=True)
    if j.focal_rel >= 0.5:
        raise ConfigError(f"camera_jitter.focal_rel: {j.focal_rel} is not a small jitter (< 0.5)")

    dcfg = cfg.distractors
    _bool(dcfg.enabled, "distractors.enabled")
    _range(dcfg.count, "distractors.count", integer=True)
    _range(dcfg.occluders, "distractors.occluders", integer=True)
    if dcfg.count[1] + dcfg.occluders[1] > r.max_distractors and dcfg.enabled:
        raise ConfigError(f"distractors: count[1] + occluders[1] = {dcfg.count[1] + dcfg.occluders[1]} exceeds "
                          f"render.max_distractors = {r.max_distractors}")
    if not isinstance(dcfg.shapes, (list, tuple)) or not dcfg.shapes:
        raise ConfigError(f"distractors.shapes: expected a non-empty list, got {dcfg.shapes!r}")
    for s in dcfg.shapes:
        if s not in SHAPES:
            raise ConfigError(f"distractors.shapes: unknown shape {s!r}; known: {', '.join(SHAPES)}")
    _range(dcfg.size, "distractors.size", positive=True)
    _range(dcfg.occluder_size, "distractors.occluder_size", positive=True)
    _range(dcfg.region_radius, "distractors.region_radius")
    _range(dcfg.occluder_position, "distractors.occluder_position", lo=0.0, hi=1.0)
    for k in ("floating_prob", "occluder_prob", "textured_prob"):
        _prob(getattr(dcfg, k), f"distractors.{k}")

    rc = cfg.robot_color
    _bool(rc.enabled, "robot_color.enabled")
    _range(rc.intensity, "robot_color.intensity")
    _range(rc.saturation, "robot_color.saturation")
    _range(rc.specular, "robot_color.specular", hi=1.0)
    _range(rc.shininess, "robot_color.shininess", hi=1.0)
    _num(rc.hue_shift_deg, "robot_color.hue_shift_deg", nonneg=True)
    _num(rc.per_link_intensity, "robot_color.per_link_intensity", nonneg=True)

    sc = cfg.scene_color
    _bool(sc.enabled, "scene_color.enabled")
    _range(sc.intensity, "scene_color.intensity")
    _range(sc.saturation, "scene_color.saturation", hi=1.0)
    _prob(sc.tint, "scene_color.tint")

    t = cfg.textures
    _bool(t.enabled, "textures.enabled")
    if not isinstance(t.kinds, (list, tuple)) or not t.kinds:
        raise ConfigError(f"textures.kinds: expected a non-empty list, got {t.kinds!r}")
    for k in t.kinds:
        if k not in TEXTURE_KINDS:
            raise ConfigError(f"textures.kinds: unknown texture kind {k!r}; known: {', '.join(TEXTURE_KINDS)}")
    _num(t.bank_size, "textures.bank_size", positive=True, integer=True)
    _num(t.resolution, "textures.resolution", positive=True, integer=True)
    if t.resolution < 8:
        raise ConfigError(f"textures.resolution: must be >= 8, got {t.resolution}")
    _prob(t.prob, "textures.prob")
    _range(t.repeat, "textures.repeat", positive=True)

    rm = cfg.room
    _bool(rm.enabled, "room.enabled")
    _range(rm.wall_distance, "room.wall_distance", positive=True, lo=1.25)  # reach with the tool ~1.15 m
    _range(rm.wall_height, "room.wall_height", positive=True)
    _range(rm.walls, "room.walls", integer=True, hi=MAX_PLANES - 1)

    lc = cfg.lights
    _bool(lc.enabled, "lights.enabled")
    _range(lc.count, "lights.count", integer=True, lo=1, hi=4)
    _range(lc.radius, "lights.radius")
    _range(lc.height, "lights.height", nonneg=False)
    _range(lc.total_intensity, "lights.total_intensity")
    _range(lc.ambient, "lights.ambient")
    _range(lc.specular, "lights.specular")
    _prob(lc.directional_prob, "lights.directional_prob")
    _prob(lc.shadow_prob, "lights.shadow_prob")
    if not isinstance(lc.shadow_size, int) or isinstance(lc.shadow_size, bool) or lc.shadow_size < 16:
        raise ConfigError(f"lights.shadow_size: an integer of at least 16 texels, got {lc.shadow_size!r}")
    _prob(lc.color_temperature, "lights.color_temperature")

    _bool(cfg.noise.enabled, "noise.enabled")
    _prob(cfg.noise.prob, "noise.prob")
    _range(cfg.noise.sigma, "noise.sigma")
    _bool(cfg.blur.enabled, "blur.enabled")
    _prob(cfg.blur.prob, "blur.prob")
    _range(cfg.blur.sigma, "blur.sigma", positive=True)
    return cfg


# --------------------------------------------------------------------------------------
# procedural textures
# --------------------------------------------------------------------------------------
def _rand_color(rng, sat=(0.0, 0.8), val=(0.2, 1.0)) -> np.ndarray:
    return np.array(colorsys.hsv_to_rgb(rng.uniform(), rng.uniform(*sat), rng.uniform(*val)))


def _smooth_noise(rng, n: int, octaves=(4, 8, 16, 32)) -> np.ndarray:
    import cv2

    out = np.zeros((n, n), np.float32)
    w = 1.0
    for o in octaves:
        g = rng.uniform(size=(o, o)).astype(np.float32)
        out += w * cv2.resize(g, (n, n), interpolation=cv2.INTER_CUBIC)
        w *= rng.uniform(0.35, 0.7)
    out -= out.min()
    return out / max(out.max(), 1e-6)


def make_texture(kind: str, rng: np.random.Generator, n: int = 128) -> np.ndarray:
    """One procedural (n, n, 3) uint8 texture of ``kind`` (noise, checker, gradient, stripes)."""
    if kind not in TEXTURE_KINDS:
        raise ConfigError(f"unknown texture kind {kind!r}; known: {', '.join(TEXTURE_KINDS)}")
    c1, c2 = _rand_color(rng), _rand_color(rng)
    y, x = np.mgrid[0:n, 0:n].astype(np.float32) / n
    a = rng.uniform(0, np.pi)
    if kind == "noise":
        t = _smooth_noise(rng, n)
        if rng.uniform() < 0.4:  # marble / wood-like bands
            t = 0.5 + 0.5 * np.sin(2 * np.pi * (rng.uniform(1, 6) * t + rng.uniform(2, 8) * x))
    elif kind == "checker":
        k = int(rng.integers(2, 12))  # cells per texture side: tiles seamlessly for even counts
        k += k % 2
        t = ((np.floor(x * k) + np.floor(y * k)) % 2).astype(np.float32)
    elif kind == "gradient":
        if rng.uniform() < 0.5:
            t = np.cos(a) * x + np.sin(a) * y
        else:
            cx, cy = rng.uniform(0.2, 0.8, 2)
            t = np.sqrt((x - cx) ** 2 + (y - cy) ** 2)
        t = (t - t.min()) / max(t.max() - t.min(), 1e-6)
        t = t ** rng.uniform(0.5, 2.0)
    else:  # stripes (integer frequency along x or y so that the texture tiles)
        f = int(rng.integers(2, 16))
        s = x if rng.uniform() < 0.5 else y
        if rng.uniform() < 0.3:
            s = (x + y) / 2
            f = 2 * f
        phase = f * s
        duty = rng.uniform(0.2, 0.8)
        t = ((phase % 1.0) < duty).astype(np.float32) if rng.uniform() < 0.6 else 0.5 + 0.5 * np.sin(2 * np.pi * phase)
    img = c1[None, None] * (1 - t[..., None]) + c2[None, None] * t[..., None]
    img *= 1.0 + 0.08 * (_smooth_noise(rng, n, (16, 32))[..., None] - 0.5)  # grain
    return np.clip(img * 255, 0, 255).astype(np.uint8)


def make_texture_bank(cfg: TextureConfig, seed: int) -> list[tuple[np.ndarray, tuple[float, float]]]:
    """The per-process bank: ``bank_size`` textures cycling through the enabled kinds, with a
    texture repeat each.  Made from ``seed`` only, so every worker has the same bank."""
    if not cfg.enabled:
        return []
    rng = np.random.default_rng(np.random.SeedSequence([int(seed), 0x7E47]))
    bank = []
    for i in range(cfg.bank_size):
        kind = cfg.kinds[i % len(cfg.kinds)]
        r = rng.uniform(*cfg.repeat)
        bank.append((make_texture(kind, rng, cfg.resolution), (r, r * rng.uniform(0.7, 1.4))))
    return bank


# --------------------------------------------------------------------------------------
# per-frame sampling
# --------------------------------------------------------------------------------------
def _quat_matrix(w, x, y, z) -> np.ndarray:
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
    ])


def _rotation(rng) -> np.ndarray:
    """Uniformly random rotation (normalized gaussian quaternion)."""
    q = rng.standard_normal(4)
    return _quat_matrix(*(q / np.linalg.norm(q)))


def _yaw(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]])


def _small_rotation(v) -> np.ndarray:
    """Rotation matrix of rotation vector ``v`` (Rodrigues)."""
    v = np.asarray(v, float)
    a = np.linalg.norm(v)
    if a < 1e-12:
        return np.eye(3)
    k = v / a
    Kx = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + np.sin(a) * Kx + (1 - np.cos(a)) * Kx @ Kx


def jitter_camera(camera: CameraModel, cfg: CameraJitterConfig, rng: np.random.Generator) -> CameraModel:
    """The calibrated camera with a small random calibration error (full-image pixels)."""
    if not cfg.enabled:
        return camera
    T = np.array(camera.T_base_camera, dtype=float)
    dR = _small_rotation(np.radians(rng.uniform(-cfg.rotation_deg, cfg.rotation_deg, 3)))
    T[:3, :3] = T[:3, :3] @ dR
    T[:3, 3] += rng.uniform(-cfg.translation, cfg.translation, 3)
    K = np.array(camera.K, dtype=float)
    f = 1.0 + rng.uniform(-cfg.focal_rel, cfg.focal_rel)
    K[0, 0] *= f
    K[1, 1] *= f
    K[:2, 2] += rng.uniform(-cfg.principal_px, cfg.principal_px, 2)
    return dataclasses.replace(camera, K=K, T_base_camera=T)


def _clip01(x: float) -> float:
    return 0.0 if x < 0.0 else 1.0 if x > 1.0 else float(x)


def robot_colors(base_rgba: np.ndarray, links: list[str], cfg: RobotColorConfig, rng) -> np.ndarray:
    """Nominal robot colours times a random intensity, with a small hue shift and saturation change."""
    if not cfg.enabled:
        return base_rgba.copy()
    gain = rng.uniform(*cfg.intensity)
    dh = np.radians(rng.uniform(-cfg.hue_shift_deg, cfg.hue_shift_deg)) / (2 * np.pi)
    sat = rng.uniform(*cfg.saturation)
    names = list(dict.fromkeys(links))
    f = 1.0 + rng.uniform(-cfg.per_link_intensity, cfg.per_link_intensity, len(names))
    per_link = dict(zip(names, f, strict=True))
    out = base_rgba.copy()
    for i, ln in enumerate(links):
        h, s, v = colorsys.rgb_to_hsv(*(_clip01(c) for c in base_rgba[i, :3]))
        g = gain * per_link[ln]
        out[i, :3] = [_clip01(c * g) for c in colorsys.hsv_to_rgb((h + dh) % 1.0, _clip01(s * sat), v)]
    return out


def _surface_rgba(rng, cfg: DatagenConfig, textured: bool) -> tuple:
    sc = cfg.scene_color
    gain = rng.uniform(*sc.intensity) if sc.enabled else 1.0
    if textured:  # tint near white so the texture shows
        tint = _rand_color(rng, (0.0, 1.0), (1.0, 1.0)) if sc.enabled else np.ones(3)
        rgb = 1.0 - sc.tint * rng.uniform() * (1.0 - tint) if sc.enabled else np.ones(3)
    elif sc.enabled:
        rgb = _rand_color(rng, sc.saturation, (0.25, 1.0))
    else:
        rgb = np.full(3, 0.6)
    return tuple(_clip01(c * gain) for c in rgb) + (1.0,)


def sample_room(cfg: DatagenConfig, rng, camera: CameraModel, n_materials: int) -> list[Plane]:
    """Floor plus 2-4 walls of a rectangular room around the base; the camera stays inside."""
    rm, tx = cfg.room, cfg.textures

    def material():
        return int(rng.integers(n_materials)) if (tx.enabled and n_materials and rng.uniform() < tx.prob) else -1

    if not rm.enabled:
        planes = default_scene().planes
        if tx.enabled and n_materials:
            planes = [dataclasses.replace(p, material=material()) for p in planes]
            planes = [dataclasses.replace(p, rgba=_surface_rgba(rng, cfg, p.material >= 0)) for p in planes]
        return planes
    m = material()
    floor = Plane(np.zeros(3), _yaw(rng.uniform(0, 2 * np.pi)), _surface_rgba(rng, cfg, m >= 0), m)
    planes = [floor]
    yaw0 = rng.uniform(0, 2 * np.pi)
    cam_xy = camera.T_base_camera[:2, 3]
    height = rng.uniform(*rm.wall_height)
    n_walls = int(rng.integers(rm.walls[0], rm.walls[1] + 1))
    # the walls behind the robot (as seen from the camera) matter most: order by facing
    order = []
    for k in range(4):
        out = yaw0 + k * np.pi / 2  # outward direction of wall k
        o = np.array([np.cos(out), np.sin(out)])
        order.append((float(o @ cam_xy), k, out, o))
    order.sort()
    for _, _k, out, o in order[:n_walls]:
        dist = rng.uniform(*rm.wall_distance)
        dist = max(dist, float(o @ cam_xy) + 0.4)  # keep the camera inside the room
        mk = material()
        planes.append(wall(o[0] * dist, o[1] * dist, out + np.pi, height,
                           _surface_rgba(rng, cfg, mk >= 0), mk))
    return planes


def _distractor(rng, shape: str, size_range) -> tuple[tuple, float]:
    lo, hi = size_range
    if shape == "box":
        size = tuple(rng.uniform(lo, hi, 3))
        return size, float(np.linalg.norm(size))
    if shape == "sphere":
        r = rng.uniform(lo, hi)
        return (r,), r
    r, h = rng.uniform(lo, hi), rng.uniform(lo, hi)
    r = min(r, 0.6 * hi)
    return (r, h), float(np.hypot(r, h) if shape == "cylinder" else r + h)


def sample_distractors(cfg: DatagenConfig, rng, camera: CameraModel, robot_points: np.ndarray,
                       n_materials: int, planes: list[Plane] | None = None) -> list[Distractor]:
    """Background objects around the robot and occluders on camera-to-link rays, none of them
    intersecting the robot (checked against the posed surface samples ``robot_points``) and,
    with ``planes`` (floor first, then walls facing inwards), all inside the room."""
    dc = cfg.distractors
    if not dc.enabled:
        return []
    cam = camera.T_base_camera[:3, 3]
    out: list[Distractor] = []
    walls = [(p.pos, p.R[:, 2]) for p in (planes or [])[1:]]

    def clear(pos, radius, margin=0.02, check_floor=True):
        if any(float((pos - wp) @ wn) < radius for wp, wn in walls):
            return False  # (partly) behind a wall
        if check_floor and pos[2] < radius:
            return False  # (partly) below the floor
        dmin = np.min(np.linalg.norm(robot_points - pos, axis=1)) if len(robot_points) else np.inf
        return dmin > radius + margin and np.linalg.norm(pos - cam) > radius + 0.25

    def appearance():
        textured = n_materials > 0 and cfg.textures.enabled and rng.uniform() < dc.textured_prob
        mat = int(rng.integers(n_materials)) if textured else -1
        if textured:
            rgba = _surface_rgba(rng, cfg, True)
        else:
            sat = (0.0, 1.0)
            gain = rng.uniform(*cfg.scene_color.intensity) if cfg.scene_color.enabled else 1.0
            rgba = tuple(_clip01(c * gain) for c in _rand_color(rng, sat, (0.15, 1.0))) + (1.0,)
        return rgba, mat

    n_bg = int(rng.integers(dc.count[0], dc.count[1] + 1))
    for _ in range(n_bg):
        shape = dc.shapes[int(rng.integers(len(dc.shapes)))]
        size, radius = _distractor(rng, shape, dc.size)
        rgba, mat = appearance()
        for _try in range(8):
            r = rng.uniform(*dc.region_radius)
            a = rng.uniform(0, 2 * np.pi)
            floating = rng.uniform() < dc.floating_prob
            if floating:
                R = _rotation(rng)
                z = rng.uniform(radius, max(radius, 2.0))  # clear of the floor
            else:
                R = _yaw(rng.uniform(0, 2 * np.pi))
                if shape in ("cylinder", "capsule") and rng.uniform() < 0.4:  # lying on its side
                    R = R @ np.array([[1, 0, 0], [0, 0, -1], [0, 1, 0.0]])
                    z = size[0]
                elif shape == "box":
                    z = size[2]
                elif shape == "sphere":
                    z = size[0]
                else:  # upright cylinder / capsule
                    z = size[1] + (size[0] if shape == "capsule" else 0.0)
            pos = np.array([r * np.cos(a), r * np.sin(a), z])
            if clear(pos, radius, check_floor=floating):  # resting objects touch the floor exactly
                out.append(Distractor(shape, size, pos, R, rgba, mat))
                break
    if len(robot_points) and rng.uniform() < dc.occluder_prob:
        n_occ = int(rng.integers(dc.occluders[0], dc.occluders[1] + 1))
        for _ in range(n_occ):
            shape = dc.shapes[int(rng.integers(len(dc.shapes)))]
            size, radius = _distractor(rng, shape, dc.occluder_size)
            rgba, mat = appearance()
            for _try in range(8):
                target = robot_points[int(rng.integers(len(robot_points)))]
                t = rng.uniform(*dc.occluder_position)
                pos = cam + t * (target - cam)
                if clear(pos, radius):
                    out.append(Distractor(shape, size, pos, _rotation(rng), rgba, mat, occluder=True))
                    break
    return out[:cfg.render.max_distractors]


def sample_lights(cfg: LightConfig, rng, center=(0.0, 0.0, 0.5)) -> tuple[list[Light], tuple]:
    if not cfg.enabled:
        sc = default_scene()
        return sc.lights, sc.ambient
    n = int(rng.integers(cfg.count[0], cfg.count[1] + 1))
    total = rng.uniform(*cfg.total_intensity)
    share = rng.dirichlet(np.full(n, 2.0)) * total
    shadows = rng.uniform() < cfg.shadow_prob
    lights = []
    for i in range(n):
        r, a = rng.uniform(*cfg.radius), rng.uniform(0, 2 * np.pi)
        pos = np.array([r * np.cos(a), r * np.sin(a), rng.uniform(*cfg.height)])
        target = np.asarray(center) + rng.uniform(-0.4, 0.4, 3)
        tint = 1.0 - cfg.color_temperature * rng.uniform() * (1.0 - np.array(
            [1.0, 0.85, 0.65] if rng.uniform() < 0.5 else [0.7, 0.85, 1.0]))
        diffuse = tuple(_clip01(c) for c in share[i] * tint)
        lights.append(Light(pos, target - pos, diffuse, tuple(np.full(3, rng.uniform(*cfg.specular))),
                            directional=bool(rng.uniform() < cfg.directional_prob), castshadow=shadows))
    amb = rng.uniform(*cfg.ambient)
    return lights, (amb, amb, amb)


def sample_scene(cfg: DatagenConfig, rng: np.random.Generator, camera: CameraModel, robot_points: np.ndarray,
                 robot_base_rgba: np.ndarray, robot_links: list[str], n_materials: int) -> SceneParams:
    """Everything random about one frame except the pose and the camera."""
    planes = sample_room(cfg, rng, camera, n_materials)
    lights, ambient = sample_lights(cfg.lights, rng)
    distractors = sample_distractors(cfg, rng, camera, robot_points, n_materials, planes)
    rc = cfg.robot_color
    rgba = robot_colors(robot_base_rgba, robot_links, rc, rng)
    spec = rng.uniform(*rc.specular) if rc.enabled else 0.3
    shin = rng.uniform(*rc.shininess) if rc.enabled else 0.4
    # occluders lie between the camera and the robot, both inside the room; floating objects clear the floor
    return SceneParams(planes, lights, distractors, ambient, rgba, spec, shin,
                       shadows=any(li.castshadow for li in lights), inside_room=True)


def degrade_image(rgb: np.ndarray, noise: NoiseConfig, blur: BlurConfig, rng: np.random.Generator) -> np.ndarray:
    """Image-level blur then gaussian noise (uint8 in, uint8 out)."""
    import cv2

    out = rgb
    if blur.enabled and rng.uniform() < blur.prob:
        s = rng.uniform(*blur.sigma)
        out = cv2.GaussianBlur(out, (0, 0), sigmaX=s, sigmaY=s)
    if noise.enabled and rng.uniform() < noise.prob:
        s = rng.uniform(*noise.sigma)
        # OpenCV's generator seeded from ours: as reproducible, 3x faster than numpy's normals
        cv2.setRNGSeed(int(rng.integers(2 ** 31)))
        n = np.empty(out.shape, np.float32)
        cv2.randn(n, 0.0, float(s))
        n += out
        out = np.clip(n, 0, 255, out=n).astype(np.uint8)
    return out
