"""The operator overlay: level words and the reason in short, the stamp, grey where nothing was compared."""
import numpy as np

from armpose_ros.camera import CameraModel
from armpose_ros.monitor import Check, JointReport, Level, RaisedBy
from armpose_ros.overlay import GREEN, GREY, LEVEL_COLOUR, RED, bar_colour, draw_overlay, joint_label
from armpose_ros.paths import data_file

R = np.radians


def rep(**kw):
    base = dict(name="joint_a4", level=Level.OK, message="", discrepancy=R(130.0), warn=R(179.0), error=R(180.0),
                encoder=0.0, checked=True, check=Check.WARN_AND_ERROR)
    base.update(kw)
    return JointReport(**base)


def test_labels_say_the_level_and_why_in_short():
    assert joint_label(rep()) == "OK"
    assert joint_label(rep(checked=False, check=Check.THRESHOLDS_OFF)) == "OK not checked"
    assert joint_label(rep(checked=False, check=Check.LOW_CONFIDENCE)) == "OK low confidence"
    assert joint_label(rep(level=Level.ERROR, raised_by=RaisedBy.STEP)) == "ERROR step check"
    assert joint_label(rep(level=Level.WARN, raised_by=RaisedBy.ENCODER_JUMP)) == "WARN encoder jump"
    assert joint_label(rep(level=Level.ERROR, raised_by=RaisedBy.CAMERA, held=True, checked=False,
                           check=Check.LOW_CONFIDENCE)) == "ERROR held, low confidence"


def test_an_unchecked_joint_is_grey_not_green_and_a_raised_one_keeps_its_colour():
    """The occluded wrist: A4 at 130 deg whose thresholds cannot be exceeded is grey; a step ERROR is red however
    short its bar."""
    assert bar_colour(rep(checked=False, check=Check.THRESHOLDS_OFF)) == GREY
    assert bar_colour(rep()) == GREEN
    assert bar_colour(rep(level=Level.ERROR, raised_by=RaisedBy.STEP, checked=False)) == RED
    assert bar_colour(rep(level=Level.STALE, checked=False, check=Check.STALE)) == LEVEL_COLOUR[Level.STALE]


def test_the_overlay_draws_the_bars_and_the_stamp(kr6_model):
    cam = CameraModel.from_yaml(data_file("config", "camera.yaml"))
    img = np.zeros((cam.height, cam.width, 3), np.uint8)
    q = np.zeros(6)
    reports = [rep(name=f"joint_a{i}", checked=False, check=Check.THRESHOLDS_OFF) for i in range(1, 7)]
    out = draw_overlay(img, kr6_model, cam, q, q, reports)
    bar = out[8 + 3 * 18 + 8, 8 + 41:8 + 40 + 60]  # the 4th joint's bar
    assert (bar == GREY).all(axis=1).any() and not (bar == GREEN).all(axis=1).any()
    plain = draw_overlay(img, kr6_model, cam, q, q, reports)
    stamped = draw_overlay(img, kr6_model, cam, q, q, reports, stamp=1234.5)
    corner = (slice(0, 24), slice(cam.width - 200, cam.width))
    assert (stamped[corner] != plain[corner]).any()  # the stamp is written top right
