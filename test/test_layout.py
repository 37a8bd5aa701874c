"""The layout's rules, read from the source (AST, nothing imported): the runtime never imports offline code, rclpy
stays in ``armpose_ros/ros/``, there are no import cycles, offline tools read the node's settings from
``armpose_ros.params`` (not from the node module), and the runtime tests need only the runtime's requirements."""
import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
PACKAGES = ("armpose_ros", "offline", "benchmarks")
OFFLINE_LIBS = {"torch", "mujoco", "trimesh", "onnx", "matplotlib", "xacro", "yourdfpy", "rtbdata", "tqdm"}
ROS_LIBS = {"rclpy", "launch", "launch_ros"}
NODE_MODULE = "armpose_ros.ros.estimator_node"
# the two tools that run the node itself (the replay harness, in this process or as a child, and the latency
# benchmark): they may import the node class, and nothing else of its module
NODE_HOSTS = {"offline.bags.bagrun": {"EstimatorNode", "spin"}, "benchmarks.node_latency": {"EstimatorNode"},
              "benchmarks.fuzz": {"EstimatorNode"}}


def module_name(path: Path) -> str:
    rel = path.relative_to(ROOT).with_suffix("")
    parts = rel.parts[:-1] if rel.name == "__init__" else rel.parts
    return ".".join(parts)


def modules() -> dict[str, Path]:
    out = {}
    for pkg in PACKAGES:
        for f in sorted((ROOT / pkg).rglob("*.py")):
            if "__pycache__" not in f.parts:
                out[module_name(f)] = f
    return out


def imports(name: str, path: Path, top_level_only: bool = False) -> list[tuple[str, tuple[str, ...]]]:
    """(imported module, names taken from it) for every import in the file (in functions too, unless
    ``top_level_only``), relative imports resolved."""
    tree = ast.parse(path.read_text(), str(path))
    nodes = tree.body if top_level_only else ast.walk(tree)
    package = name if path.name == "__init__.py" else name.rpartition(".")[0]
    out = []
    for n in nodes:
        if isinstance(n, ast.Import):
            out += [(a.name, ()) for a in n.names]
        elif isinstance(n, ast.ImportFrom):
            base = n.module or ""
            if n.level:
                anchor = package.split(".")[: len(package.split(".")) - (n.level - 1)]
                base = ".".join(anchor + ([n.module] if n.module else []))
            names = tuple(a.name for a in n.names)
            out.append((base, names))
            # ``from pkg import mod``: the submodule is imported too
            out += [(f"{base}.{a}", ()) for a in names if f"{base}.{a}" in MODULES]
    return out


MODULES = modules()


def project_edges() -> dict[str, set[str]]:
    """Module -> the project modules it imports (a package's import counts as its ``__init__``'s)."""
    edges = {m: set() for m in MODULES}
    for m, f in MODULES.items():
        for target, _names in imports(m, f):
            if target in MODULES and target != m:
                edges[m].add(target)
    return edges


def test_the_graph_reads_the_tree():
    """The checks below see the modules they are about (a broken walk would make them pass vacuously)."""
    assert {"armpose_ros.monitor", "armpose_ros.params", NODE_MODULE, "offline.bags.score",
            "offline.learn.train", "offline.sim.render", "offline.evaluation.evaluate"} <= set(MODULES)
    edges = project_edges()
    assert "armpose_ros.params" in edges["armpose_ros.monitor"]
    assert "armpose_ros.fit_kernels" in edges["armpose_ros.fitting"]  # ``from . import fit_kernels``
    assert "offline.bags.score" in edges["offline.bags.tune_monitor"]


def test_the_runtime_imports_no_offline_code_and_rclpy_only_in_its_ros_layer():
    bad = []
    for m, f in MODULES.items():
        if not m.startswith("armpose_ros"):
            continue
        for target, _ in imports(m, f):
            top = target.split(".")[0]
            if top in ("offline", "benchmarks", "training") or top in OFFLINE_LIBS:
                bad.append(f"{m} imports {target}")
            if top in ROS_LIBS and not m.startswith("armpose_ros.ros"):
                bad.append(f"{m} imports {target} outside armpose_ros/ros/")
    assert not bad, bad


def test_no_import_cycles():
    """No cycle among the project's modules, counting imports inside functions too (a deferred import hides a
    cycle from Python, not from the reader)."""
    edges = project_edges()
    index, low, stack, on, cycles = {}, {}, [], set(), []

    def connect(v):  # Tarjan's strongly connected components
        index[v] = low[v] = len(index)
        stack.append(v)
        on.add(v)
        for w in sorted(edges[v]):
            if w not in index:
                connect(w)
                low[v] = min(low[v], low[w])
            elif w in on:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                cycles.append(sorted(comp))

    for v in sorted(edges):
        if v not in index:
            connect(v)
    assert not cycles, cycles


def test_offline_tools_read_the_settings_from_params_not_from_the_node():
    bad = []
    for m, f in MODULES.items():
        if m.startswith("armpose_ros"):
            continue
        for target, names in imports(m, f):
            if target == NODE_MODULE or target.startswith(NODE_MODULE + "."):
                allowed = NODE_HOSTS.get(m, set())
                if not names or set(names) - allowed:
                    bad.append(f"{m} imports {sorted(set(names) - allowed) or 'the module'} from the node module")
            if target == "armpose_ros.ros" and "estimator_node" in names:
                bad.append(f"{m} imports the node module")
    assert not bad, bad


def test_runtime_tests_import_no_offline_code_at_module_level():
    """test/*.py (not test/offline/) import only the runtime at module level; what a single test needs beyond it is
    imported in that test and marks it ``offline`` (conftest)."""
    bad = []
    for f in sorted((ROOT / "test").glob("*.py")):
        for target, _ in imports(f.stem, f, top_level_only=True):
            if target.split(".")[0] in {"offline", "training"} | OFFLINE_LIBS:
                bad.append(f"{f.name} imports {target}")
    assert not bad, bad


@pytest.mark.parametrize("source, offline", [
    ("def f():\n    from offline.sim.robot_mesh import kr6\n", True),
    ("def f():\n    import torch\n", True),
    ("def f():\n    import onnxruntime\n    from armpose_ros.fitting import PoseFitter\n", False),
])
def test_the_offline_marker_reads_a_tests_imports(source, offline, tmp_path):
    from conftest import OFFLINE_IMPORT

    assert bool(OFFLINE_IMPORT.search(source)) == offline


def test_the_marker_marks_what_needs_offline_code(request):
    """A runtime test that uses an offline fixture is marked; one that does not is not."""
    items = {i.nodeid.split("::", 1)[1]: i for i in request.session.items
             if i.nodeid.startswith("test/test_kinematics")}
    if not items:
        pytest.skip("run with test/test_kinematics.py collected")
    marked = {k for k, i in items.items() if i.get_closest_marker("offline")}
    assert marked != set(items)  # the facts tests run on the metadata's kinematics alone
    assert all(k in marked for k, i in items.items() if "kr6_cloud" in i.fixturenames)  # the mesh: offline
    if not request.config.getoption("-m"):  # nothing deselected: the mesh tests are there, and marked
        assert "test_home_pose_leaves_cloud_unchanged[none]" in marked
