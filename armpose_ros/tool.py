"""End effector on the flange, made of primitives, rigidly part of link 6.

The bare KR6 flange is a nearly symmetric disc, so joint 6 is almost invisible
(the paper's worst joint).  The default tool is a small gripper whose features
are asymmetric about the flange axis in every direction, so a rotation of joint
6 changes what the camera sees.  Primitives are given in the frame of the link
they attach to (``link_6``: +x points out of the flange face at x = 0).
"""
from __future__ import annotations

from dataclasses import dataclass, field


@dataclass(frozen=True)
class Primitive:
    kind: str  # "box" (size = full extents xyz) or "cylinder" (size = radius, length; axis = local x)
    size: tuple[float, ...]
    xyz: tuple[float, float, float] = (0.0, 0.0, 0.0)
    rgba: tuple[float, float, float, float] = (0.3, 0.3, 0.32, 1.0)

    def __post_init__(self):
        n = {"box": 3, "cylinder": 2}.get(self.kind)
        if n is None:
            raise ValueError(f"tool primitive kind must be 'box' or 'cylinder', got '{self.kind}'")
        if len(self.size) != n or min(self.size) <= 0:
            raise ValueError(f"tool {self.kind} needs {n} positive sizes, got {self.size}")


@dataclass(frozen=True)
class Tool:
    name: str
    link: str = "link_6"
    primitives: tuple[Primitive, ...] = field(default_factory=tuple)

    def to_dict(self) -> dict:
        return {"name": self.name, "link": self.link,
                "primitives": [{"kind": p.kind, "size": list(p.size), "xyz": list(p.xyz), "rgba": list(p.rgba)}
                               for p in self.primitives]}

    @staticmethod
    def from_dict(d: dict) -> Tool:
        prims = tuple(Primitive(p["kind"], tuple(p["size"]), tuple(p["xyz"]), tuple(p.get("rgba", _DARK)))
                      for p in d.get("primitives", []))
        return Tool(d["name"], d.get("link", "link_6"), prims)


_DARK = (0.22, 0.22, 0.24, 1.0)
_STEEL = (0.72, 0.74, 0.78, 1.0)
_BLUE = (0.10, 0.35, 0.80, 1.0)

TOOLS: dict[str, Tool] = {
    "none": Tool("none"),
    "gripper": Tool("gripper", primitives=(
        Primitive("cylinder", (0.035, 0.070), (0.035, 0.0, 0.0), _DARK),        # adapter body
        Primitive("box", (0.020, 0.120, 0.050), (0.080, 0.0, 0.0), _DARK),      # palm
        Primitive("box", (0.070, 0.016, 0.030), (0.125, 0.045, 0.0), _STEEL),   # long finger (+y)
        Primitive("box", (0.040, 0.016, 0.030), (0.110, -0.045, 0.0), _STEEL),  # short finger (-y)
        Primitive("box", (0.030, 0.030, 0.040), (0.035, 0.0, 0.050), _BLUE),    # marker block (+z)
    )),
}
DEFAULT_TOOL = "gripper"


def get_tool(name_or_dict) -> Tool:
    """A preset by name (``none``, ``gripper``) or a tool given as a dict."""
    if isinstance(name_or_dict, Tool):
        return name_or_dict
    if isinstance(name_or_dict, dict):
        return Tool.from_dict(name_or_dict)
    if name_or_dict not in TOOLS:
        raise ValueError(f"unknown tool '{name_or_dict}'; choose one of {sorted(TOOLS)} or give a dict")
    return TOOLS[name_or_dict]
