"""From NatNet frames to tip poses: pick the tip's rigid body, map the axes, m -> mm, add the offset.

The arm frame has z along the straight arm (start pose at z = -L); Motive's frame may not (its
default is Y up). An axis mapping such as ``"x,-z,y"`` says where each arm axis comes from: arm x
= mocap x, arm y = -mocap z, arm z = mocap y. The calibration offset (mm) is added after the
mapping, so that the start pose reads (0, 0, -L).
"""

from __future__ import annotations

import logging
import re

import numpy as np

from shared.errors import InputError
from shared.hw.natnet import Frame
from shared.messages import TipPose, Vec3

log = logging.getLogger(__name__)

IDENTITY_AXES = "x,y,z"
_AXIS = re.compile(r"^([+-]?)([xyz])$")


def axis_map(text: str, field: str = "natnet_axes") -> np.ndarray:
    """The (3, 3) signed permutation matrix of an axis mapping like ``"x,-z,y"`` (arm = M @ mocap).

    Raises:
        InputError: naming ``field``, unless it is three comma-separated axes, each of x, y, z once,
            each with an optional sign.
    """
    parts = [part.strip().lower() for part in text.split(",")]
    if len(parts) != 3:
        raise InputError(field, f"{text!r}: give three axes separated by commas, e.g. x,-z,y")
    matrix = np.zeros((3, 3))
    for row, part in enumerate(parts):
        match = _AXIS.match(part)
        if match is None:
            raise InputError(field, f"{text!r}: {part!r} is not one of x, y, z with an optional sign")
        matrix[row, "xyz".index(match.group(2))] = -1.0 if match.group(1) == "-" else 1.0
    if not np.all(np.abs(matrix).sum(axis=0) == 1):
        raise InputError(field, f"{text!r}: each of x, y, z must appear exactly once")
    return matrix


class TipTracker:
    """Turns frames into tip poses of one rigid body; frames where it is untracked or missing give none.

    Such frames are counted (``untracked``, ``missing``), and a warning is logged once per stretch:
    at its first frame, and an info line with its length when the body is back.

    Args:
        rigid_body_id: streaming id of the tip's body.
        axes: axis mapping (see :func:`axis_map`).
        offset_mm: (3,) calibration offset added after the mapping, mm.
    """

    def __init__(self, rigid_body_id: int, axes: str = IDENTITY_AXES, offset_mm: Vec3 = (0.0, 0.0, 0.0)) -> None:
        self.rigid_body_id = rigid_body_id
        self.matrix = axis_map(axes)
        self.offset_mm = np.asarray(offset_mm, dtype=float).reshape(3)
        self.published = self.untracked = self.missing = 0
        self._stretch = 0  # frames without the body in the current stretch

    def tip_mm(self, position_m: np.ndarray) -> np.ndarray:
        """(3,) arm-frame tip in mm of a (3,) mocap position in m."""
        return self.matrix @ (np.asarray(position_m, dtype=float) * 1000.0) + self.offset_mm

    def pose(self, frame: Frame, episode: int, step: int | None) -> TipPose | None:
        """The tip pose of ``frame`` labelled with ``episode`` and ``step``, or None when the body is
        untracked or not in the frame."""
        body = frame.rigid_bodies.get(self.rigid_body_id)
        if body is None or not body.tracking_valid:
            if body is None:
                self.missing += 1
            else:
                self.untracked += 1
            if not self._stretch:
                what = "not in the frames" if body is None else "not tracked"
                log.warning("rigid body %d is %s (frame %d): no tip pose until it is back",
                            self.rigid_body_id, what, frame.number)
            self._stretch += 1
            return None
        if self._stretch:
            log.info("rigid body %d is back after %d frames without it", self.rigid_body_id, self._stretch)
            self._stretch = 0
        x, y, z = (float(v) for v in self.tip_mm(body.position_m))
        self.published += 1
        return TipPose(episode=episode, step=step, frame=frame.number, x_mm=x, y_mm=y, z_mm=z, source="natnet")
