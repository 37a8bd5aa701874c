"""sensor_msgs/Image fields -> an RGB uint8 array, with clear errors for bad input.

Pure numpy + OpenCV, no rclpy: the node hands over the message's fields
(``encoding``, ``width``, ``height``, ``step``, ``is_bigendian``, ``data``), or
any object that has them.  Rows may be padded (``step`` > ``width`` x bytes
per pixel); the padding is skipped.  All supported encodings have one byte per
channel, so ``is_bigendian`` does not change how they are read (it is checked to
be 0 or 1 and otherwise ignored, as the ROS image_encodings say for 8-bit data).
"""
from __future__ import annotations

import array

import numpy as np

#: encoding -> channels, for the encodings the estimator accepts
CHANNELS = {"rgb8": 3, "bgr8": 3, "rgba8": 4, "bgra8": 4, "mono8": 1}
SUPPORTED_ENCODINGS = tuple(CHANNELS)


class ImageDecodeError(ValueError):
    """An image that cannot be used; ``reason`` is a short machine-readable tag."""

    def __init__(self, reason: str, message: str):
        super().__init__(message)
        self.reason = reason


def decode_image(encoding: str, width: int, height: int, step: int, is_bigendian: int, data,
                 expected_size: tuple[int, int] | None = None) -> np.ndarray:
    """Image fields -> (height, width, 3) uint8 RGB, C-contiguous.

    ``expected_size`` (width, height) is the camera calibration's image size; an
    image of another size is rejected (the model and the projection assume it).
    The result may share memory with ``data`` (rgb8 without row padding); it is
    read-only in that case.
    """
    enc = str(encoding).strip()
    ch = CHANNELS.get(enc.lower())
    if ch is None:
        raise ImageDecodeError("unsupported_encoding",
                               f"unsupported image encoding '{enc}' (supported: {', '.join(SUPPORTED_ENCODINGS)})")
    enc = enc.lower()
    width, height, step = int(width), int(height), int(step)
    if width <= 0 or height <= 0:
        raise ImageDecodeError("bad_size", f"image size {width}x{height} is empty")
    if expected_size is not None and (width, height) != tuple(int(v) for v in expected_size):
        raise ImageDecodeError("size_mismatch", f"image is {width}x{height}, but the camera calibration is "
                                                f"{int(expected_size[0])}x{int(expected_size[1])}")
    if int(is_bigendian) not in (0, 1):
        raise ImageDecodeError("bad_endianness", f"is_bigendian must be 0 or 1, got {is_bigendian}")
    row = width * ch
    if step < row:
        raise ImageDecodeError("bad_step", f"step {step} is less than width x {ch} bytes = {row} for {enc}")
    buf = np.frombuffer(data, dtype=np.uint8) if len(data) else np.empty(0, np.uint8)
    if buf.size < step * height:
        raise ImageDecodeError("short_data", f"image data has {buf.size} bytes, but step x height = "
                                             f"{step} x {height} = {step * height} are needed")
    if buf.size > step * height:  # fields that do not describe the data: trust neither
        raise ImageDecodeError("long_data", f"image data has {buf.size} bytes, but step x height = "
                                            f"{step} x {height} = {step * height}: the fields do not describe it")
    # rows of `step` bytes; a view, no copy
    rows = np.lib.stride_tricks.as_strided(buf, shape=(height, width, ch), strides=(step, ch, 1), writeable=False)
    if enc == "rgb8":
        return rows if step == row else np.ascontiguousarray(rows)
    import cv2

    code = {"bgr8": cv2.COLOR_BGR2RGB, "rgba8": cv2.COLOR_RGBA2RGB, "bgra8": cv2.COLOR_BGRA2RGB,
            "mono8": cv2.COLOR_GRAY2RGB}[enc]
    src = np.ascontiguousarray(rows)
    return cv2.cvtColor(src[..., 0] if ch == 1 else src, code)


def decode_msg(msg, expected_size: tuple[int, int] | None = None) -> np.ndarray:
    """Any object with sensor_msgs/Image's fields (a message, a namespace) -> RGB uint8."""
    return decode_image(msg.encoding, msg.width, msg.height, msg.step, msg.is_bigendian, msg.data, expected_size)


def byte_array(a: np.ndarray) -> array.array:
    """A numpy array's bytes as ``array.array('B')``: the fastest value for a message's uint8[] field.

    (A ``bytes`` value is checked element by element when ``ROS_PYTHON_CHECK_FIELDS`` is set.)
    """
    out = array.array("B")
    out.frombytes(np.ascontiguousarray(a).data.cast("B"))
    return out


def encode_rgb(image_rgb: np.ndarray, encoding: str = "rgb8", step: int | None = None) -> tuple[array.array, int]:
    """RGB uint8 (H, W, 3) -> (data, step) in ``encoding``, optionally with padded rows.

    Used for the debug image and by tests and benchmarks to build messages.
    """
    import cv2

    enc = encoding.lower()
    if enc not in CHANNELS:
        raise ImageDecodeError("unsupported_encoding", f"cannot encode '{encoding}'")
    img = np.ascontiguousarray(image_rgb, dtype=np.uint8)
    if enc != "rgb8":
        code = {"bgr8": cv2.COLOR_RGB2BGR, "rgba8": cv2.COLOR_RGB2RGBA, "bgra8": cv2.COLOR_RGB2BGRA,
                "mono8": cv2.COLOR_RGB2GRAY}[enc]
        img = cv2.cvtColor(img, code)
    img = img.reshape(img.shape[0], img.shape[1], -1)
    row = img.shape[1] * img.shape[2]
    step = row if step is None else int(step)
    if step < row:
        raise ValueError(f"step {step} < row size {row}")
    if step == row:
        return byte_array(img), step
    out = np.zeros((img.shape[0], step), np.uint8)
    out[:, :row] = img.reshape(img.shape[0], row)
    return byte_array(out), step
