"""Messages <-> arrays for the agent (and the attacker, which reads and writes the same images).

Every check that a message is usable lives here, so the node callbacks only catch
:class:`ConversionError`, log it and go on.
"""

from __future__ import annotations

import array
import math

import numpy as np
import numpy.typing as npt

from agent_node.errors import AgentError
from rccmarl_common.contract import ImageError, decode_image, encode_image

#: order of the paper's 5 numeric features in VehicleState (docs/architecture.md)
NUMERIC_FIELDS = ("throttle", "velocity_mps", "steer", "center_offset_m", "heading_error_rad")


class ConversionError(AgentError):
    """A message could not be turned into model input (wrong size, encoding, NaN...)."""


def stamp_key(stamp: object) -> int:
    """A header stamp as integer nanoseconds (sim time is unique per tick)."""
    return int(stamp.sec) * 1_000_000_000 + int(stamp.nanosec)  # type: ignore[attr-defined]


def image_from_msg(msg: object, height: int, width: int) -> npt.NDArray[np.uint8]:
    """``sensor_msgs/Image`` rgb8 of the expected size -> uint8 (H, W, 3) array (a copy)."""
    try:
        return decode_image(msg, height, width)
    except ImageError as exc:
        raise ConversionError(str(exc)) from None


def fill_image_msg(msg: object, image: npt.NDArray[np.uint8]) -> object:
    """Write a uint8 (H, W, 3) RGB array into ``msg`` (sensor_msgs/Image rgb8); return it."""
    try:
        fields = encode_image(image)
    except ImageError as exc:
        raise ConversionError(str(exc)) from None
    msg.height, msg.width = fields.height, fields.width  # type: ignore[attr-defined]
    msg.encoding = fields.encoding  # type: ignore[attr-defined]
    msg.is_bigendian = fields.is_bigendian  # type: ignore[attr-defined]
    msg.step = fields.step  # type: ignore[attr-defined]
    # array('B') takes rclpy's fast path for uint8[] (a list would be checked per element)
    msg.data = array.array("B", fields.data)  # type: ignore[attr-defined]
    return msg


def numeric_from_state(msg: object) -> npt.NDArray[np.float32]:
    """The 5 numeric features of a VehicleState; ConversionError if any is not finite."""
    values = [float(getattr(msg, name)) for name in NUMERIC_FIELDS]
    bad = [n for n, v in zip(NUMERIC_FIELDS, values) if not math.isfinite(v)]
    if bad:
        raise ConversionError(f"state has non-finite {', '.join(bad)}")
    for name in ("x_m", "y_m"):
        if not math.isfinite(float(getattr(msg, name))):
            raise ConversionError(f"state has non-finite {name}")
    return np.asarray(values, dtype=np.float32)


def features_from_msg(msg: object, feature_dim: int) -> npt.NDArray[np.float32]:
    """Feature vector of an EncodedFeatures message, checked for length and finiteness."""
    vec = np.asarray(msg.features, dtype=np.float32)  # type: ignore[attr-defined]
    if vec.shape != (feature_dim,):
        raise ConversionError(f"features have length {vec.shape[0]}, expected {feature_dim}")
    if not np.all(np.isfinite(vec)):
        raise ConversionError("features contain non-finite values")
    return vec
