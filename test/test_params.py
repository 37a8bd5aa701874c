"""The node's one parameter schema (armpose_ros.params) and the monitor settings built from it."""
import dataclasses

import pytest

from armpose_ros import params
from armpose_ros.monitor import MonitorConfig

# MonitorConfig field <- node parameter, where the names differ
# fields that are None (the check off) in a bare MonitorConfig and the node's values from the parameters
OPTIONAL = ("step_warn_deg", "step_error_deg", "evidence_short_warn_deg", "evidence_long_warn_deg")
RENAMED = {"warn_deg": "warn_threshold_deg", "error_deg": "error_threshold_deg",
           "step_warn_deg": "step_warn_threshold_deg", "step_error_deg": "step_error_threshold_deg"}


def test_every_parameter_has_a_default_of_its_type_and_a_description():
    for name, p in params.PARAMETERS.items():
        assert isinstance(p.default, bool | int | float | str | list), name
        assert len(p.description) > 10, name
        if isinstance(p.default, list):
            assert p.default and len({type(v) for v in p.default}) == 1, name


def test_the_monitors_defaults_are_the_nodes():
    """A MonitorConfig built without settings behaves as the node with its defaults (they once disagreed on
    step_baseline_s, step_hold_s and step_jump_warn)."""
    d = params.defaults()
    bare = MonitorConfig(tuple(d["joint_names"]), tuple(d["warn_threshold_deg"]), tuple(d["error_threshold_deg"]))
    built = MonitorConfig.from_params(d)
    for f in dataclasses.fields(MonitorConfig):
        name = RENAMED.get(f.name, f.name)
        if name in params.PARAMETERS and f.name not in OPTIONAL:
            assert getattr(bare, f.name) == getattr(built, f.name), f.name
    assert built.step_warn_deg == tuple(d["step_warn_threshold_deg"])
    assert built.stale_after_s == max(d["encoder_timeout_s"], d["persistence_s"])


def test_from_params_maps_every_monitor_parameter():
    """Each monitor parameter changes the MonitorConfig: none is dropped on the way (the copy that once lived in
    the tuning tool left out confidence_tolerance_deg)."""
    base = MonitorConfig.from_params({}, confidence_tolerance_deg=2.0)
    assert base.confidence_tolerance_deg == 2.0
    assert MonitorConfig.from_params({}, confidence_tolerance_deg=3.0).confidence_tolerance_deg == 3.0
    changed = {"persistence_s": 0.9, "clear_fraction": 0.5, "clear_time_s": 2.5, "min_confidence": 0.9,
               "step_window_s": 0.7, "step_baseline_s": 3.0, "step_persistence_s": 0.2, "step_hold_s": 4.0,
               "step_encoder_fraction": 0.6, "step_jump_warn": False, "step_min_confidence": 0.1,
               "warn_threshold_deg": [5.0] * 6, "error_threshold_deg": [179.5] * 6,
               "step_warn_threshold_deg": [4.0] * 6, "step_error_threshold_deg": [190.0] * 6,
               "evidence_short_s": 5.0, "evidence_long_s": 40.0, "evidence_short_warn_deg": [9.0] * 6,
               "evidence_long_warn_deg": [4.0] * 6, "evidence_error_factor": 3.0, "evidence_min_fill": 0.5}
    inverse = {v: k for k, v in RENAMED.items()}
    for name, value in changed.items():
        cfg = MonitorConfig.from_params({name: value})
        field = inverse.get(name, name)
        got = getattr(cfg, field)
        assert (list(got) if isinstance(got, tuple) else got) == value, name
        assert got != getattr(base, field), name


def test_unknown_names_are_refused_with_the_list():
    with pytest.raises(params.ParameterError, match="warn_treshold_deg"):
        params.resolve({"warn_treshold_deg": [1.0] * 6})
    with pytest.raises(params.ParameterError):
        MonitorConfig.from_params({"pipelined": True})
    assert params.unknown(["fit_mode", "nope"]) == ["nope"]


def test_defaults_are_copies():
    d = params.defaults()
    d["joint_names"].append("x")
    assert params.defaults()["joint_names"] == list(params.JOINTS)


def test_the_node_docs_list_every_parameter_with_its_default():
    """docs/node.md's parameter table is the schema's (a renamed or added parameter must be documented)."""
    import json
    import re
    from pathlib import Path

    text = (Path(__file__).resolve().parent.parent / "docs" / "node.md").read_text()
    rows = dict(re.findall(r"^\| `(\w+)` \| `([^`]*)` \|", text, re.M))
    assert set(rows) == set(params.PARAMETERS)
    for name, p in params.PARAMETERS.items():
        d = p.default
        shown = rows[name]
        if isinstance(d, bool):
            assert shown == str(d).lower(), name
        elif isinstance(d, list) and d and isinstance(d[0], str):
            assert shown == "[" + ", ".join(d) + "]", name
        elif isinstance(d, str):
            assert shown == (d or '""'), name
        else:
            assert json.loads(shown) == d, name
