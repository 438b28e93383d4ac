"""One AccelStepper-like motor in closed form: time-optimal moves under a speed and an acceleration limit.

A new target re-plans from the present position and speed, as AccelStepper does: brake to rest
first when moving away from the target or too fast to stop before it, then accelerate towards it,
cruise at the top speed if the distance allows, and decelerate to rest on it. The motion is a
list of constant-acceleration segments, so a position at any time is exact (no integration).
"""

from __future__ import annotations

import math
from dataclasses import dataclass


@dataclass(frozen=True, slots=True)
class Segment:
    """Constant acceleration from ``start_s`` for ``duration_s``: position, speed and acceleration
    at its start (steps, steps/s, steps/s^2)."""

    start_s: float
    duration_s: float
    position: float
    speed: float
    accel: float

    def at(self, t_s: float) -> tuple[float, float]:
        """Position (steps) and speed (steps/s) at ``t_s`` (clamped to the segment)."""
        dt = min(max(t_s - self.start_s, 0.0), self.duration_s)
        return self.position + self.speed * dt + 0.5 * self.accel * dt * dt, self.speed + self.accel * dt


def plan(position: float, speed: float, target: float, t0_s: float, max_speed: float,
         accel: float) -> list[Segment]:
    """The segments of the fastest move from ``position`` at ``speed`` (at ``t0_s``) to rest on ``target``.

    Args:
        position, target: steps; speed: steps/s (its magnitude at most ``max_speed``).
        max_speed: steps/s; accel: steps/s^2 (both positive).
    Returns:
        Segments in time order (empty when already at rest on the target).
    """
    segments: list[Segment] = []
    t = t0_s
    distance = target - position
    stop_distance = speed * speed / (2.0 * accel)
    if speed != 0.0 and (math.copysign(1.0, speed) != math.copysign(1.0, distance) or stop_distance > abs(distance)):
        brake = abs(speed) / accel  # moving away, or too fast to stop in time: come to rest first
        segments.append(Segment(t, brake, position, speed, -math.copysign(accel, speed)))
        position, speed = segments[-1].at(t + brake)[0], 0.0
        t += brake
        distance = target - position
    if distance == 0.0:
        return segments
    sign = math.copysign(1.0, distance)
    length, start = abs(distance), min(abs(speed), max_speed)
    peak = math.sqrt(accel * length + 0.5 * start * start)  # the triangle's top speed
    cruise = 0.0
    if peak > max_speed:
        peak = max_speed
        cruise = (length - (2.0 * peak * peak - start * start) / (2.0 * accel)) / peak
    speeding, slowing = (peak - start) / accel, peak / accel
    at, velocity = position, sign * start
    for duration, acc in ((speeding, sign * accel), (cruise, 0.0), (slowing, -sign * accel)):
        if duration > 0.0:
            segments.append(Segment(t, duration, at, velocity, acc))
            t += duration
            at, velocity = segments[-1].at(t)
    return segments


class Stepper:
    """One motor's position over time; :meth:`move_to` re-plans from wherever it is now.

    Args:
        max_speed: steps/s; accel: steps/s^2.
    """

    def __init__(self, max_speed: float, accel: float) -> None:
        self.max_speed, self.accel = max_speed, accel
        self.target = 0.0
        self._rest = 0.0  # where the last segment ends
        self._rest_at = 0.0  # when it ends (the time of the last move_to when there is none), s
        self._segments: list[Segment] = []

    def state(self, t_s: float) -> tuple[float, float]:
        """Position (steps) and speed (steps/s) at ``t_s`` (not before the last :meth:`move_to`)."""
        for segment in self._segments:
            if t_s < segment.start_s + segment.duration_s:
                return segment.at(t_s)
        return self._rest, 0.0

    def move_to(self, target: float, t_s: float) -> None:
        """Head for ``target`` (steps) from the position and speed at ``t_s``."""
        position, speed = self.state(t_s)
        self.target = float(target)
        self._segments = plan(position, speed, self.target, t_s, self.max_speed, self.accel)
        self._rest = self.target
        last = self._segments[-1] if self._segments else None
        self._rest_at = t_s if last is None else last.start_s + last.duration_s

    def rest_at(self) -> float:
        """When the motor comes to rest on its target, s (a time past if it is at rest already)."""
        return self._rest_at

    def zero(self) -> None:
        """At rest at 0 with target 0 (the firmware's counters after a reboot)."""
        self.target, self._rest, self._rest_at, self._segments = 0.0, 0.0, 0.0, []
