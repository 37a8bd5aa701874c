"""MuJoCo offscreen renderer of the KR6 in a randomizable scene: RGB, link-id mask, metric depth.

One MuJoCo model holds everything that can appear in a frame; a frame only moves and
recolours it, so nothing is recompiled or re-uploaded per image:

- the robot links as mocap bodies, posed from :meth:`RobotModel.link_frames`, with the
  rtb-data visual meshes (decimated for small renders, see ``mesh_reduction``) and the
  tool primitives as native boxes / cylinders on ``link_6``;
- ``MAX_PLANES`` plane slots (floor and walls) and ``max_distractors`` primitive slots
  (box, sphere, cylinder, capsule), each a mocap body whose geom type, size, colour and
  material are set per frame; unused slots are moved to a hidden geom group;
- a bank of textured materials (built once from numpy images, see
  ``offline.sim.randomization.make_texture_bank``) that planes and distractors pick from;
- ``max_lights`` lights switched on/off and moved per frame; no headlight.

The camera is not a MuJoCo camera: after ``mjv_updateScene`` the OpenGL frustum of
the scene camera is set directly from the pinhole ``K`` (OpenCV convention, pixel
centres at integer coordinates) and the optical-frame pose ``T_base_camera``, which
sidesteps the sign conventions of ``model.cam_intrinsic``.  OpenGL frusta have square
pixels: ``fy`` sets the vertical field of view and ``fx`` is taken equal to it
(:func:`render_camera` returns the camera that was actually rendered).  Lens
distortion is not rendered; the camera used for labels has ``D = 0``.

Per frame: one shaded pass (RGB + depth buffer) and one segmentation pass
(``mjRND_SEGMENT`` + ``mjRND_IDCOLOR``; floor and walls, the last geoms of the scene, are
left out of it when every object is inside the room, see ``SceneParams.inside_room``).
Mask values: 0 background (floor, walls, nothing), 1 ``base_link``, 2..7
``link_1``..``link_6`` (the tool is part of link_6), 8 distractor.  Depth is the z
distance along the optical axis in metres (reverse-Z depth buffer converted with the
frustum's near / far), ``inf`` where nothing was hit.

Speed (rendering.md): MSAA off (``offsamples=0``), ``LP_NUM_THREADS=0`` (llvmpipe
single-threaded, one renderer per process), back-face culling, quadric decimation of the
robot meshes (~37k -> ~7k triangles at ``mesh_reduction=0.8``), coarse primitives below
256 px, no shadows unless asked.

Visibility labels (:func:`link_visibility`) come from the rendered depth and mask of the
same frame: no extra render.
"""
from __future__ import annotations

import os
from dataclasses import dataclass, field, replace

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("LP_NUM_THREADS", "0")

import mujoco  # noqa: E402
import numpy as np  # noqa: E402

from armpose_ros.camera import CameraModel  # noqa: E402

LINKS = ("base_link", "link_1", "link_2", "link_3", "link_4", "link_5", "link_6")
MASK_BACKGROUND = 0
MASK_DISTRACTOR = len(LINKS) + 1  # 8
MASK_NAMES = ("background",) + LINKS + ("distractor",)
SHAPES = ("box", "sphere", "cylinder", "capsule")
_GEOM_TYPE = {"box": mujoco.mjtGeom.mjGEOM_BOX, "sphere": mujoco.mjtGeom.mjGEOM_SPHERE,
              "cylinder": mujoco.mjtGeom.mjGEOM_CYLINDER, "capsule": mujoco.mjtGeom.mjGEOM_CAPSULE}
_HIDDEN_GROUP = 5  # geoms of unused slots go to this group, which the scene option does not draw
MAX_PLANES = 5
FLOOR_HALF = (15.0, 15.0)
WALL_HALF = (15.0, 5.0)


def mask_value(link: str) -> int:
    return LINKS.index(link) + 1


# --------------------------------------------------------------------------------------
# scene description (what one frame contains besides the robot pose and the camera)
# --------------------------------------------------------------------------------------
@dataclass
class Plane:
    """A plane (floor or wall); its local +z is the visible side.

    Plane sizes are fixed when the model is built (MuJoCo bakes planes into display lists):
    slot 0 (the floor) is ``FLOOR_HALF`` square, the other slots are walls of half size
    ``WALL_HALF`` (local x along the wall, local y up); :func:`wall` places a wall so that its
    top edge is at the wanted height, the rest hidden below the floor.
    """

    pos: np.ndarray
    R: np.ndarray
    rgba: tuple[float, float, float, float] = (0.6, 0.6, 0.6, 1.0)
    material: int = -1  # index into the texture bank, -1: plain colour


@dataclass
class Distractor:
    """``size``: box half extents (3); sphere (r,); cylinder / capsule (r, half length), axis local z."""

    shape: str
    size: tuple[float, ...]
    pos: np.ndarray
    R: np.ndarray = field(default_factory=lambda: np.eye(3))
    rgba: tuple[float, float, float, float] = (0.5, 0.5, 0.5, 1.0)
    material: int = -1
    occluder: bool = False  # placed between the camera and the arm (bookkeeping only)


@dataclass
class Light:
    pos: np.ndarray
    dir: np.ndarray
    diffuse: tuple[float, float, float] = (0.7, 0.7, 0.7)
    specular: tuple[float, float, float] = (0.2, 0.2, 0.2)
    directional: bool = False
    castshadow: bool = False


@dataclass
class SceneParams:
    planes: list[Plane]
    lights: list[Light]
    distractors: list[Distractor] = field(default_factory=list)
    ambient: tuple[float, float, float] = (0.25, 0.25, 0.25)
    robot_rgba: np.ndarray | None = None  # (n_robot_geoms, 4); None: nominal colours
    robot_specular: float = 0.3
    robot_shininess: float = 0.4
    shadows: bool = False
    robot_links: tuple[str, ...] | None = None  # links to draw (None: all)
    inside_room: bool = False  # every object is above the floor and inside the walls (faster masks)


def default_scene() -> SceneParams:
    """A plain grey room, two lights, no distractors (used when nothing is randomized)."""
    floor = Plane(np.zeros(3), np.eye(3), (0.55, 0.55, 0.55, 1.0))
    walls = [_wall(-2.5, 0.0, 0.0), _wall(0.0, -2.5, np.pi / 2)]
    lights = [Light(np.array([1.0, 1.5, 3.0]), np.array([-0.3, -0.5, -1.0])),
              Light(np.array([-1.5, 1.0, 2.5]), np.array([0.5, -0.3, -1.0]), (0.4, 0.4, 0.4))]
    return SceneParams([floor] + walls, lights)


def _wall(x: float, y: float, yaw: float, height: float = 3.0,
          rgba=(0.75, 0.75, 0.72, 1.0), material: int = -1) -> Plane:
    """A vertical wall through (x, y), ``height`` tall, whose visible side faces direction ``yaw`` (0: +x)."""
    n = np.array([np.cos(yaw), np.sin(yaw), 0.0])
    t = np.array([-np.sin(yaw), np.cos(yaw), 0.0])
    R = np.stack([t, np.array([0.0, 0.0, 1.0]), n], axis=1)  # local x along the wall, y up, z normal
    return Plane(np.array([x, y, height - WALL_HALF[1]]), R, rgba, material)


wall = _wall


@dataclass
class Frame:
    rgb: np.ndarray  # (H, W, 3) uint8
    mask: np.ndarray  # (H, W) uint8, see MASK_NAMES
    depth: np.ndarray  # (H, W) float32 metres, inf: nothing


# --------------------------------------------------------------------------------------
# helpers
# --------------------------------------------------------------------------------------
def mat2quat(R: np.ndarray) -> np.ndarray:
    """Rotation matrices (..., 3, 3) -> MuJoCo quaternions (..., 4) w, x, y, z."""
    R = np.asarray(R, dtype=float)
    flat = R.reshape(-1, 3, 3)
    q = np.empty((len(flat), 4))
    for i, m in enumerate(flat):
        mujoco.mju_mat2Quat(q[i], m.ravel())
    return q.reshape(R.shape[:-2] + (4,))


def decimate(mesh, reduction: float):
    """Quadric edge-collapse decimation (fast-simplification); the mesh itself if unavailable."""
    import trimesh

    if reduction <= 0 or len(mesh.faces) < 200:
        return mesh
    try:
        import fast_simplification
    except ImportError:  # pragma: no cover - only without the optional package
        return mesh
    v, f = fast_simplification.simplify(np.asarray(mesh.vertices, np.float32), np.asarray(mesh.faces, np.int32),
                                        target_reduction=float(reduction))
    return trimesh.Trimesh(v, f, process=True)


def _gl_context_class():
    """EGL unless MUJOCO_GL says otherwise, even if mujoco was imported before MUJOCO_GL was set
    (mujoco picks its default GL backend at import time)."""
    backend = os.environ.get("MUJOCO_GL", "egl").lower().strip() or "egl"
    if backend == "egl":
        from mujoco.egl import GLContext
    elif backend == "osmesa":
        from mujoco.osmesa import GLContext
    else:
        from mujoco.gl_context import GLContext
    return GLContext


def render_camera(camera: CameraModel) -> CameraModel:
    """The pinhole camera a render with ``camera`` actually shows: fx := fy, no distortion, no skew."""
    K = np.array(camera.K, dtype=float)
    K[0, 0] = K[1, 1]
    K[0, 1] = 0.0
    return replace(camera, K=K, D=np.zeros(0))


def outside_image_region(full: CameraModel, crop, out_size) -> np.ndarray | None:
    """(H, W) bool of crop pixels whose centre lies outside the real image (the runtime pads them
    with zeros), or None if the crop lies inside the image."""
    x0, y0, w, h = crop
    W, H = out_size
    u = x0 + (np.arange(W) + 0.5) * w / W
    v = y0 + (np.arange(H) + 0.5) * h / H
    out = (v[:, None] < 0) | (v[:, None] >= full.height) | (u[None, :] < 0) | (u[None, :] >= full.width)
    return out if out.any() else None


# --------------------------------------------------------------------------------------
# the renderer
# --------------------------------------------------------------------------------------
class SceneRenderer:
    """Offscreen renderer at a fixed resolution; camera and scene are given per frame.

    ``textures``: sequence of ``(image uint8 (h, w, 3), texrepeat (2,))`` making the
    material bank (texrepeat: repetitions per metre on planes); ``Plane.material`` and
    ``Distractor.material`` index into it.
    ``mesh_reduction``: fraction of robot mesh triangles removed for rendering (0 keeps the
    full visual meshes; 0.8 leaves ~7k triangles: link masks IoU 0.99 vs the full meshes at 128x128).
    ``plane_spacing``: grid spacing (m) of the quads MuJoCo draws floor and walls with.
    ``primitive_quality``: tessellation of spheres / cylinders / capsules ("low": 16 slices,
    8 stacks; "high": MuJoCo's 28 x 16; "auto": low up to 256 px, else high).
    """

    def __init__(self, width: int, height: int, tool="gripper", textures=(), max_distractors: int = 16,
                 max_lights: int = 4, mesh_reduction: float = 0.8, znear: float = 0.05, zfar: float = 30.0,
                 shadow_size: int = 1024, plane_spacing: float = 3.0, primitive_quality: str = "auto",
                 description=None):
        if width <= 0 or height <= 0:
            raise ValueError(f"render size must be positive, got {width}x{height}")
        import trimesh

        from armpose_ros.tool import get_tool
        from offline.sim.robot_mesh import _load_visual, kr6

        self.width, self.height = int(width), int(height)
        self.znear, self.zfar = float(znear), float(zfar)
        if description is None:
            desc, tool_obj, _ = kr6(tool if isinstance(tool, str) else "none")
            tool_obj = get_tool(tool)
        else:
            desc, tool_obj = description, get_tool(tool)
        self.desc, self.tool = desc, tool_obj
        self.robot_model = desc.model
        missing = [ln for ln in LINKS if ln not in self.robot_model.link_index]
        if missing:
            raise ValueError(f"robot description lacks links {missing}")
        self.max_distractors, self.max_lights = int(max_distractors), int(max_lights)
        if self.max_lights < 1:
            raise ValueError("the renderer needs at least one light slot")

        spec = mujoco.MjSpec()
        spec.modelname = "armpose_scene"
        vis = spec.visual
        vis.global_.offwidth = max(self.width, 16)
        vis.global_.offheight = max(self.height, 16)
        vis.quality.offsamples = 0  # MSAA costs speed and blurs depth (rendering.md)
        vis.quality.shadowsize = int(shadow_size)
        vis.headlight.active = 0
        if primitive_quality not in ("auto", "low", "high"):
            raise ValueError(f"primitive_quality must be auto, low or high, got {primitive_quality!r}")
        if primitive_quality == "low" or (primitive_quality == "auto" and max(self.width, self.height) <= 256):
            vis.quality.numslices, vis.quality.numstacks = 16, 8
        spec.stat.extent = 1.0

        # --- robot -------------------------------------------------------------------
        self._link_bodies = {ln: spec.worldbody.add_body(name=f"robot_{ln}", mocap=True) for ln in LINKS}
        robot_geoms = []  # (name, link, rgba)
        spec.add_material(name="robot_mat", specular=0.3, shininess=0.4)
        for k, v in enumerate(desc.visuals):
            if v.link not in self._link_bodies:
                continue
            # consistent winding: back faces are culled (MuJoCo's default), a flipped face would be a hole
            mesh = decimate(_load_visual(v.mesh, v.origin, v.scale), mesh_reduction)
            trimesh.repair.fix_winding(mesh)
            name = f"robot_mesh_{k}"
            m = spec.add_mesh(name=name, uservert=np.asarray(mesh.vertices, np.float32).ravel().tolist(),
                              userface=np.asarray(mesh.faces, np.int32).ravel().tolist())
            m.inertia = mujoco.mjtMeshInertia.mjMESH_INERTIA_SHELL
            rgba = np.asarray(v.rgba, float)
            self._link_bodies[v.link].add_geom(name=name, type=mujoco.mjtGeom.mjGEOM_MESH, meshname=name,
                                               rgba=rgba, material="robot_mat", contype=0, conaffinity=0)
            robot_geoms.append((name, v.link, rgba))
        for k, p in enumerate(tool_obj.primitives):
            name = f"tool_{k}"
            body = self._link_bodies[tool_obj.link]
            if p.kind == "box":
                body.add_geom(name=name, type=mujoco.mjtGeom.mjGEOM_BOX, size=np.asarray(p.size) / 2, pos=p.xyz,
                              rgba=p.rgba, material="robot_mat", contype=0, conaffinity=0)
            else:  # cylinder along local x: MuJoCo cylinders run along z
                r, length = p.size
                body.add_geom(name=name, type=mujoco.mjtGeom.mjGEOM_CYLINDER, size=[r, length / 2, 0], pos=p.xyz,
                              quat=[np.sqrt(0.5), 0, np.sqrt(0.5), 0], rgba=p.rgba, material="robot_mat",
                              contype=0, conaffinity=0)
            robot_geoms.append((name, tool_obj.link, np.asarray(p.rgba)))

        # --- texture bank ------------------------------------------------------------
        self.n_materials = 0
        for k, (img, repeat) in enumerate(textures):
            img = np.ascontiguousarray(np.asarray(img, dtype=np.uint8))
            if img.ndim != 3 or img.shape[2] != 3:
                raise ValueError(f"texture {k} must be (h, w, 3) uint8, got {img.shape}")
            tex = spec.add_texture(name=f"tex_{k}", type=mujoco.mjtTexture.mjTEXTURE_2D,
                                   width=img.shape[1], height=img.shape[0], nchannel=3)
            tex.data = img.tobytes()
            mat = spec.add_material(name=f"mat_{k}", texrepeat=[float(repeat[0]), float(repeat[1])],
                                    texuniform=True, specular=0.2, shininess=0.2)
            mat.textures[int(mujoco.mjtTextureRole.mjTEXROLE_RGB)] = f"tex_{k}"
            self.n_materials += 1

        # --- distractor and plane slots (planes last: see render()) ---------------------
        for i in range(self.max_distractors):
            b = spec.worldbody.add_body(name=f"distractor_{i}", mocap=True)
            b.add_geom(name=f"distractor_{i}", type=mujoco.mjtGeom.mjGEOM_BOX, size=[0.1, 0.1, 0.1],
                       rgba=[0.5, 0.5, 0.5, 1], contype=0, conaffinity=0)
        for i in range(MAX_PLANES):
            b = spec.worldbody.add_body(name=f"plane_{i}", mocap=True)
            half = FLOOR_HALF if i == 0 else WALL_HALF
            b.add_geom(name=f"plane_{i}", type=mujoco.mjtGeom.mjGEOM_PLANE, size=[half[0], half[1], plane_spacing],
                       rgba=[0.6, 0.6, 0.6, 1], contype=0, conaffinity=0)
        for i in range(self.max_lights):
            spec.worldbody.add_light(name=f"light_{i}", pos=[0, 0, 3], dir=[0, 0, -1],
                                     type=mujoco.mjtLightType.mjLIGHT_SPOT, cutoff=85.0, exponent=1.0,
                                     castshadow=False)

        self.model = m = spec.compile()
        self.data = mujoco.MjData(m)
        gid = lambda name: mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, name)  # noqa: E731
        bmocap = lambda name: int(m.body_mocapid[mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, name)])  # noqa: E731
        self._link_mocap = np.array([bmocap(f"robot_{ln}") for ln in LINKS])
        self._link_frame_index = np.array([self.robot_model.link_index[ln] for ln in LINKS])
        self.robot_geom_ids = np.array([gid(n) for n, _, _ in robot_geoms])
        self.robot_geom_links = [ln for _, ln, _ in robot_geoms]
        self.robot_base_rgba = np.stack([np.asarray(c, float) for _, _, c in robot_geoms])
        self._plane_geom = np.array([gid(f"plane_{i}") for i in range(MAX_PLANES)])
        self._plane_mocap = np.array([bmocap(f"plane_{i}") for i in range(MAX_PLANES)])
        self._plane_geom_set = {int(g) for g in self._plane_geom}
        self._dist_geom = np.array([gid(f"distractor_{i}") for i in range(self.max_distractors)], dtype=int)
        self._dist_mocap = np.array([bmocap(f"distractor_{i}") for i in range(self.max_distractors)], dtype=int)
        self._mat_bank = np.array([mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_MATERIAL, f"mat_{k}")
                                   for k in range(self.n_materials)], dtype=int)
        self._robot_mat = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_MATERIAL, "robot_mat")
        # geom id -> mask value
        self.geom_label = np.zeros(m.ngeom + 1, dtype=np.uint8)  # last entry: "no geom" (-1)
        for g, ln in zip(self.robot_geom_ids, self.robot_geom_links, strict=True):
            self.geom_label[g] = mask_value(ln)
        self.geom_label[self._dist_geom] = MASK_DISTRACTOR

        # --- GL -------------------------------------------------------------------------
        self._gl = _gl_context_class()(m.vis.global_.offwidth, m.vis.global_.offheight)
        self._gl.make_current()
        self._con = mujoco.MjrContext(m, mujoco.mjtFontScale.mjFONTSCALE_100)
        mujoco.mjr_setBuffer(mujoco.mjtFramebuffer.mjFB_OFFSCREEN, self._con)
        self._con.readDepthMap = mujoco.mjtDepthMap.mjDEPTH_ZEROFAR
        self._scn = mujoco.MjvScene(m, maxgeom=m.ngeom + 50)
        self._opt = mujoco.MjvOption()
        self._opt.geomgroup[:] = 1
        self._opt.geomgroup[_HIDDEN_GROUP] = 0
        self._freecam = mujoco.MjvCamera()
        self._rect = mujoco.MjrRect(0, 0, self.width, self.height)
        self._rgb = np.empty((self.height, self.width, 3), np.uint8)
        self._seg = np.empty((self.height, self.width, 3), np.uint8)
        self._zbuf = np.empty((self.height, self.width), np.float32)
        f = self._scn.flags
        for flag in (mujoco.mjtRndFlag.mjRND_SKYBOX, mujoco.mjtRndFlag.mjRND_REFLECTION, mujoco.mjtRndFlag.mjRND_FOG,
                     mujoco.mjtRndFlag.mjRND_HAZE, mujoco.mjtRndFlag.mjRND_SHADOW):
            f[flag] = 0
        f[mujoco.mjtRndFlag.mjRND_CULL_FACE] = 1
        self._closed = False

    # ------------------------------------------------------------------------------------
    def close(self):
        if getattr(self, "_closed", True):
            return
        self._closed = True
        try:
            self._gl.make_current()
            self._con.free()
        finally:
            self._gl.free()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    def __del__(self):  # pragma: no cover - best effort
        try:
            self.close()
        except Exception:
            pass

    # ------------------------------------------------------------------------------------
    def _apply_scene(self, scene: SceneParams):
        m, d = self.model, self.data
        if len(scene.planes) > MAX_PLANES:
            raise ValueError(f"at most {MAX_PLANES} planes, got {len(scene.planes)}")
        if len(scene.distractors) > self.max_distractors:
            raise ValueError(f"at most {self.max_distractors} distractors, got {len(scene.distractors)}")
        if len(scene.lights) > self.max_lights:
            raise ValueError(f"at most {self.max_lights} lights, got {len(scene.lights)}")
        # robot appearance
        rgba = self.robot_base_rgba if scene.robot_rgba is None else np.asarray(scene.robot_rgba, float)
        m.geom_rgba[self.robot_geom_ids] = rgba
        if scene.robot_links is None:
            m.geom_group[self.robot_geom_ids] = 0
        else:
            shown = set(scene.robot_links)
            m.geom_group[self.robot_geom_ids] = [0 if ln in shown else _HIDDEN_GROUP for ln in self.robot_geom_links]
        m.mat_specular[self._robot_mat] = scene.robot_specular
        m.mat_shininess[self._robot_mat] = scene.robot_shininess
        # planes
        for i in range(MAX_PLANES):
            g, mc = self._plane_geom[i], self._plane_mocap[i]
            if i < len(scene.planes):
                p = scene.planes[i]
                d.mocap_pos[mc] = p.pos
                d.mocap_quat[mc] = mat2quat(p.R)
                m.geom_rgba[g] = p.rgba
                m.geom_matid[g] = self._material(p.material)
                m.geom_group[g] = 0
            else:
                m.geom_group[g] = _HIDDEN_GROUP
        # distractors
        for i in range(self.max_distractors):
            g, mc = self._dist_geom[i], self._dist_mocap[i]
            if i < len(scene.distractors):
                o = scene.distractors[i]
                if o.shape not in _GEOM_TYPE:
                    raise ValueError(f"unknown distractor shape '{o.shape}'; known: {', '.join(SHAPES)}")
                size = np.zeros(3)
                size[:len(o.size)] = o.size
                m.geom_type[g] = _GEOM_TYPE[o.shape]
                m.geom_size[g] = size
                m.geom_rbound[g] = np.linalg.norm(size) if o.shape == "box" else size[0] + size[1]
                d.mocap_pos[mc] = o.pos
                d.mocap_quat[mc] = mat2quat(o.R)
                m.geom_rgba[g] = o.rgba
                m.geom_matid[g] = self._material(o.material)
                m.geom_group[g] = 0
            else:
                m.geom_group[g] = _HIDDEN_GROUP
        # lights
        for i in range(self.max_lights):
            if i < len(scene.lights):
                li = scene.lights[i]
                m.light_active[i] = 1
                m.light_pos[i] = li.pos
                dvec = np.asarray(li.dir, float)
                m.light_dir[i] = dvec / max(np.linalg.norm(dvec), 1e-9)
                m.light_type[i] = (mujoco.mjtLightType.mjLIGHT_DIRECTIONAL if li.directional
                                   else mujoco.mjtLightType.mjLIGHT_SPOT)
                m.light_diffuse[i] = li.diffuse
                m.light_specular[i] = li.specular
                m.light_ambient[i] = scene.ambient if i == 0 else (0.0, 0.0, 0.0)
                m.light_castshadow[i] = bool(li.castshadow and scene.shadows)
            else:
                m.light_active[i] = 0
        self._scn.flags[mujoco.mjtRndFlag.mjRND_SHADOW] = int(bool(scene.shadows))

    def _material(self, k: int) -> int:
        if k < 0 or self.n_materials == 0:
            return -1
        return int(self._mat_bank[k % self.n_materials])

    def _set_camera(self, camera: CameraModel):
        K, T = camera.K, camera.T_base_camera
        fy, cx, cy = float(K[1, 1]), float(K[0, 2]), float(K[1, 2])
        n, W, H = self.znear, self.width, self.height
        for i in range(2):  # mjr_render averages the two (stereo) cameras
            c = self._scn.camera[i]
            c.pos[:] = T[:3, 3]
            c.forward[:] = T[:3, 2]
            c.up[:] = -T[:3, 1]
            c.frustum_near = n
            c.frustum_far = self.zfar
            # image edges at u = -0.5 and W - 0.5 (pixel centres at integers, OpenCV)
            c.frustum_top = n * (cy + 0.5) / fy
            c.frustum_bottom = n * (cy + 0.5 - H) / fy
            c.frustum_center = n * (W / 2 - 0.5 - cx) / fy
            c.frustum_width = n * W / 2 / fy
            c.orthographic = 0

    def render(self, q, camera: CameraModel, scene: SceneParams | None = None, link_frames=None) -> Frame:
        """Render pose ``q`` (dof,) seen by ``camera`` (its width/height must be the renderer's).
        ``link_frames``: ``RobotModel.link_frames(q)`` if already computed."""
        if (camera.width, camera.height) != (self.width, self.height):
            raise ValueError(f"camera is {camera.width}x{camera.height} but the renderer renders "
                             f"{self.width}x{self.height}")
        if self._closed:
            raise RuntimeError("renderer is closed")
        m, d = self.model, self.data
        self._apply_scene(scene if scene is not None else default_scene())
        T = (self.robot_model.link_frames(np.asarray(q, float)) if link_frames is None
             else np.asarray(link_frames))[self._link_frame_index]
        d.mocap_pos[self._link_mocap] = T[:, :3, 3]
        d.mocap_quat[self._link_mocap] = mat2quat(T[:, :3, :3])
        mujoco.mj_kinematics(m, d)
        mujoco.mj_camlight(m, d)
        self._gl.make_current()
        scn, con, rect = self._scn, self._con, self._rect
        mujoco.mjv_updateScene(m, d, self._opt, None, self._freecam, mujoco.mjtCatBit.mjCAT_ALL, scn)
        self._set_camera(camera)
        scn.flags[mujoco.mjtRndFlag.mjRND_SEGMENT] = 0
        scn.flags[mujoco.mjtRndFlag.mjRND_IDCOLOR] = 0
        mujoco.mjr_render(rect, scn, con)
        mujoco.mjr_readPixels(self._rgb, self._zbuf, rect, con)
        scn.flags[mujoco.mjtRndFlag.mjRND_SEGMENT] = 1
        scn.flags[mujoco.mjtRndFlag.mjRND_IDCOLOR] = 1
        shadow = scn.flags[mujoco.mjtRndFlag.mjRND_SHADOW]
        scn.flags[mujoco.mjtRndFlag.mjRND_SHADOW] = 0
        # Floor and walls are background (0) in the mask. They are the last geoms of the scene, so
        # the segmentation pass can leave them out (saves filling the whole image once more) when
        # nothing is hidden behind them: everything above the floor and inside the walls
        # (``scene.inside_room``, which offline.sim.randomization guarantees).
        ngeom = scn.ngeom
        if scene is not None and scene.inside_room:
            k = ngeom
            while k > 0 and scn.geoms[k - 1].objid in self._plane_geom_set:
                k -= 1
            scn.ngeom = k
        mujoco.mjr_render(rect, scn, con)
        mujoco.mjr_readPixels(self._seg, None, rect, con)
        scn.ngeom = ngeom
        scn.flags[mujoco.mjtRndFlag.mjRND_SHADOW] = shadow
        # segid + 1 is encoded in the colour; map it to the geom, then to the mask value
        lut = np.zeros(scn.ngeom + 1, dtype=np.uint8)
        for k in range(scn.ngeom):
            g = scn.geoms[k]
            if g.segid >= 0 and g.objtype == mujoco.mjtObj.mjOBJ_GEOM:
                lut[g.segid + 1] = self.geom_label[g.objid]
        seg = self._seg[::-1]
        ids = seg[..., 0].astype(np.int32) | (seg[..., 1].astype(np.int32) << 8) | (seg[..., 2].astype(np.int32) << 16)
        mask = lut[np.minimum(ids, scn.ngeom)]
        # reverse-Z depth buffer (1 at near, 0 at far) -> metres along the optical axis
        z = self._zbuf[::-1].astype(np.float64)
        n, f = self.znear, self.zfar
        with np.errstate(divide="ignore"):
            depth = (f * n / ((f - n) * z + n)).astype(np.float32)
        depth[z <= 0] = np.inf
        return Frame(self._rgb[::-1].copy(), mask, depth)


# --------------------------------------------------------------------------------------
# visibility labels
# --------------------------------------------------------------------------------------
@dataclass
class SurfaceSamples:
    """Area-uniform samples of each link's surface (link frame) with their face normals."""

    points: np.ndarray  # (S, 3) in the frame of their link
    normals: np.ndarray  # (S, 3)
    link: np.ndarray  # (S,) index into LINKS
    frame_index: np.ndarray  # (S,) index into RobotModel.links


def surface_samples(desc, tool, per_link: int = 300, seed: int = 0) -> SurfaceSamples:
    """``per_link`` samples per link, spread over its meshes (tool primitives included in
    link_6) in proportion to area, each with the normal of the face it lies on."""
    import trimesh

    from offline.sim.robot_mesh import link_meshes

    rng = np.random.default_rng(seed)
    by_link: dict[str, list] = {}
    for lm in link_meshes(desc, tool):
        by_link.setdefault(lm.link, []).append(lm.mesh)
    pts, nrm, lab, fi = [], [], [], []
    for li, ln in enumerate(LINKS):
        mesh = trimesh.util.concatenate(by_link[ln])
        # sample_surface with an explicit generator is deterministic
        p, face = trimesh.sample.sample_surface(mesh, per_link, seed=rng)
        pts.append(p)
        nrm.append(mesh.face_normals[face])
        lab.append(np.full(per_link, li))
        fi.append(np.full(per_link, desc.model.link_index[ln]))
    return SurfaceSamples(np.concatenate(pts), np.concatenate(nrm), np.concatenate(lab), np.concatenate(fi))


def point_visibility(points: np.ndarray, normals: np.ndarray, camera: CameraModel, depth: np.ndarray,
                     tol: float = 0.012, slope_px: float = 0.75, min_cos: float = 0.1,
                     mask: np.ndarray | None = None, mask_values: np.ndarray | None = None, mask_radius: int = 1,
                     self_occlusion_visible: bool = True):
    """Which base-frame surface points the camera sees in a rendered ``depth`` image.

    Returns ``(facing, visible)`` bool arrays.  ``facing``: the surface faces the camera
    (cosine between normal and the direction to the camera > ``min_cos``).  ``visible``:
    facing, projects into the image, and nothing in the rendered depth at its pixel lies in
    front of it by more than ``tol`` plus a slope term (``slope_px`` pixels' footprint times
    the tangent of the viewing angle, capped at 3) that absorbs rasterization of oblique
    surfaces.  The test is one-sided: a pixel that sees something farther (e.g. the
    background next to a silhouette) does not hide the point.  With ``mask`` and
    ``mask_values`` (the mask value of each point's link) a visible point must also have
    its own link in the mask within ``mask_radius`` pixels: this rejects points hidden by
    another link by less than the depth tolerance (e.g. the A5 hub inside the forearm fork).
    With ``self_occlusion_visible`` (and a mask) a point whose own pixel shows its own link
    also counts as visible even if a nearer part of the same link covers it: a link is not
    occluded by itself, so an unoccluded link scores ~1.
    """
    T = camera.T_base_camera
    cam_centre = T[:3, 3]
    to_cam = cam_centre - points
    dist = np.sqrt(np.einsum("...i,...i->...", to_cam, to_cam))
    cos = np.einsum("...i,...i->...", normals, to_cam) / np.maximum(dist, 1e-9)
    facing = cos > min_cos
    if camera.D.size and np.any(camera.D):
        pr = camera.project(points)
        uv, zc, in_image = pr.uv, pr.depth, pr.in_image
    else:  # pinhole (render cameras): the same projection without the distortion machinery
        pc = (points - cam_centre) @ T[:3, :3]
        zc = pc[..., 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            zs = np.where(zc > 1e-3, zc, np.nan)
            K = camera.K
            uv = np.stack([K[0, 0] * pc[..., 0] / zs + K[0, 1] * pc[..., 1] / zs + K[0, 2],
                           K[1, 1] * pc[..., 1] / zs + K[1, 2]], axis=-1)
            in_image = ((zc > 1e-3) & (uv[..., 0] >= 0) & (uv[..., 0] < camera.width)
                        & (uv[..., 1] >= 0) & (uv[..., 1] < camera.height))
    ok = facing & in_image
    visible = np.zeros(points.shape[:-1], dtype=bool)
    if ok.any():
        u = np.minimum(np.rint(uv[ok, 0]).astype(int), camera.width - 1)
        v = np.minimum(np.rint(uv[ok, 1]).astype(int), camera.height - 1)
        z = zc[ok]
        c = np.clip(cos[ok], 1e-3, 1.0)
        tan = np.minimum(np.sqrt(1.0 - c * c) / c, 3.0)
        footprint = z / camera.K[1, 1]
        seen = depth[v, u] > z - (tol + slope_px * footprint * tan)
        if mask is not None:
            own = np.asarray(mask_values)[ok]
            H, W = mask.shape
            r = int(mask_radius)
            pad = np.pad(mask, r, mode="edge") if r else mask
            offs = np.arange(-r, r + 1)
            # (n, k, k) neighbourhood of each point's pixel in the padded mask
            nb = pad[(v + r)[:, None, None] + offs[None, :, None], (u + r)[:, None, None] + offs[None, None, :]]
            seen &= (nb == own[:, None, None]).any(axis=(1, 2))
            if self_occlusion_visible:
                seen |= mask[v, u] == own
        visible[ok] = seen
    return facing, visible


def link_visibility(samples: SurfaceSamples, link_frames: np.ndarray, camera: CameraModel, depth: np.ndarray,
                    mask: np.ndarray | None = None, **kw) -> np.ndarray:
    """(7,) fraction of each link's camera-facing surface samples that are visible in ``depth``.

    ``link_frames``: (L, 4, 4) from ``RobotModel.link_frames(q)``.  Occlusion by other links,
    by distractors, by the link itself and leaving the image all count as not visible.  Give
    the rendered ``mask`` to also require the link's own mask value near each visible sample
    and to count self-occlusion as seen (see :func:`point_visibility`).  The denominator is
    the camera-facing samples, so an unoccluded link scores ~1.
    """
    T = link_frames[samples.frame_index]
    P = np.einsum("sij,sj->si", T[:, :3, :3], samples.points) + T[:, :3, 3]
    N = np.einsum("sij,sj->si", T[:, :3, :3], samples.normals)
    facing, visible = point_visibility(P, N, camera, depth, mask=mask,
                                       mask_values=None if mask is None else samples.link + 1, **kw)
    nf = np.bincount(samples.link, weights=facing, minlength=len(LINKS))
    nv = np.bincount(samples.link, weights=visible, minlength=len(LINKS))
    return np.where(nf > 0, nv / np.maximum(nf, 1), 0.0).astype(np.float32)
