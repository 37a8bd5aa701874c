"""Image decoding from sensor_msgs/Image fields: encodings, row padding, endianness, clear errors."""
import array

import numpy as np
import pytest

from armpose_ros.image_decode import SUPPORTED_ENCODINGS, ImageDecodeError, decode_image, encode_rgb


@pytest.fixture(scope="module")
def rgb():
    return np.random.default_rng(3).integers(0, 256, size=(6, 5, 3), dtype=np.uint8)


def _gray(rgb):
    import cv2
    return cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY)


@pytest.mark.parametrize("encoding", SUPPORTED_ENCODINGS)
@pytest.mark.parametrize("pad", [0, 7])
def test_every_supported_encoding_decodes_to_rgb(rgb, encoding, pad):
    ch = {"rgb8": 3, "bgr8": 3, "rgba8": 4, "bgra8": 4, "mono8": 1}[encoding]
    data, step = encode_rgb(rgb, encoding, step=rgb.shape[1] * ch + pad)
    out = decode_image(encoding, rgb.shape[1], rgb.shape[0], step, 0, data)
    assert out.shape == rgb.shape and out.dtype == np.uint8 and out.flags.c_contiguous
    expected = np.repeat(_gray(rgb)[..., None], 3, axis=2) if encoding == "mono8" else rgb
    np.testing.assert_array_equal(out, expected)


def test_bgr_channels_are_swapped():
    px = np.array([[[10, 20, 30]]], np.uint8)  # B, G, R in the buffer
    out = decode_image("bgr8", 1, 1, 3, 0, px.tobytes())
    assert out[0, 0].tolist() == [30, 20, 10]


def test_big_endian_flag_does_not_change_8_bit_data(rgb):
    data, step = encode_rgb(rgb, "bgra8", step=rgb.shape[1] * 4 + 3)
    little = decode_image("bgra8", rgb.shape[1], rgb.shape[0], step, 0, data)
    big = decode_image("bgra8", rgb.shape[1], rgb.shape[0], step, 1, data)
    np.testing.assert_array_equal(little, big)
    np.testing.assert_array_equal(big, rgb)
    with pytest.raises(ImageDecodeError, match="is_bigendian"):
        decode_image("rgb8", rgb.shape[1], rgb.shape[0], step, 2, data)


@pytest.mark.parametrize("data_type", [bytes, bytearray, memoryview, "array"])
def test_message_data_types(rgb, data_type):
    raw = rgb.tobytes()
    data = array.array("B", raw) if data_type == "array" else data_type(raw)
    np.testing.assert_array_equal(decode_image("rgb8", 5, 6, 15, 0, data), rgb)


@pytest.mark.parametrize("encoding", ["yuv422", "16UC1", "mono16", "rgb16", "32FC1", "bayer_rggb8", ""])
def test_unsupported_encodings_are_rejected_clearly(encoding):
    with pytest.raises(ImageDecodeError, match="unsupported image encoding") as e:
        decode_image(encoding, 4, 4, 16, 0, bytes(64))
    assert e.value.reason == "unsupported_encoding"
    assert "rgb8" in str(e.value) and "mono8" in str(e.value)


def test_size_that_does_not_match_the_calibration(rgb):
    data, step = encode_rgb(rgb)
    with pytest.raises(ImageDecodeError, match=r"image is 5x6, but the camera calibration is 640x480") as e:
        decode_image("rgb8", 5, 6, step, 0, data, expected_size=(640, 480))
    assert e.value.reason == "size_mismatch"
    decode_image("rgb8", 5, 6, step, 0, data, expected_size=(5, 6))


def test_data_shorter_than_step_times_height(rgb):
    data, step = encode_rgb(rgb, step=20)
    with pytest.raises(ImageDecodeError, match=r"120 are needed") as e:
        decode_image("rgb8", 5, 6, step, 0, data[:-1])
    assert e.value.reason == "short_data"
    with pytest.raises(ImageDecodeError, match="short|needed"):
        decode_image("rgb8", 5, 6, step, 0, b"")


def test_step_smaller_than_a_row_and_empty_sizes(rgb):
    with pytest.raises(ImageDecodeError, match="step 14 is less than") as e:
        decode_image("rgb8", 5, 6, 14, 0, bytes(200))
    assert e.value.reason == "bad_step"
    with pytest.raises(ImageDecodeError, match="empty"):
        decode_image("rgb8", 0, 6, 0, 0, b"")


def test_unpadded_rgb_is_a_view_padded_is_copied(rgb):
    data, step = encode_rgb(rgb)
    out = decode_image("rgb8", 5, 6, step, 0, data)
    assert not out.flags.writeable  # zero-copy view of the message buffer
    data, step = encode_rgb(rgb, step=16)
    out = decode_image("rgb8", 5, 6, step, 0, data)
    assert out.flags.c_contiguous
    np.testing.assert_array_equal(out, rgb)
