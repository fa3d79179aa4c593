"""Actors whose acceleration and lateral motion follow scripted commands instead of their driver's choice.

A look-alike scene (:mod:`~torchrl_riskworld.data.scenarios.lookalike`) needs an actor that starts a
manoeuvre the same way in its two branches and parts smoothly after the decision time. highway-env's
drivers change lanes and speeds in steps (a new target lane, a new target speed); here the commands are
piecewise linear in time (:class:`Ramp`), so a cue (lateral drift, deceleration) grows over the frames
given, and two branches whose ramps share their knots up to a frame move identically up to it.

The actor is still a driver of :func:`~torchrl_riskworld.data.scenarios.roads.driver_class`: its IDM
keeps it from driving into a leader (the scripted acceleration never exceeds IDM's), physics collides
with it, and once a lateral manoeuvre is released it keeps its lane as any driver does.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from torchrl_riskworld.data.scenarios.roads import driver_class
from torchrl_riskworld.data.scenarios.script import FRAME_PERIOD


@dataclass(frozen=True)
class Ramp:
    """A command piecewise linear in frames between its knots, held at the first and last knot's values.

    Args:
        knots: ``((frame, value), ...)`` with increasing frames.

    Examples:
        >>> ramp = Ramp(((10, 0.0), (20, 1.0)))
        >>> ramp(0), ramp(15), ramp(30)
        (0.0, 0.5, 1.0)
    """

    knots: tuple[tuple[float, float], ...]

    def __post_init__(self) -> None:
        frames = [frame for frame, _ in self.knots]
        if not frames or any(b < a for a, b in zip(frames, frames[1:], strict=False)):
            raise ValueError(f"a ramp needs knots in increasing frame order, got {self.knots}")

    def __call__(self, frame: float) -> float:
        frames, values = zip(*self.knots, strict=True)
        return float(np.interp(frame, frames, values))

    def then(self, *knots: tuple[float, float]) -> Ramp:
        """This ramp followed by more knots (at later frames)."""
        return Ramp((*self.knots, *knots))


@dataclass
class LateralManoeuvre:
    """A lateral motion relative to a lane: the reference offset integrates ``speed`` [m/s] frame by frame.

    Offsets are highway-env's lateral coordinate of ``lane`` (positive to the right of its direction);
    ``offset`` is where the reference starts. Once the reference offset has passed ``release_offset`` (in the
    direction it moves when it gets there), the manoeuvre ends and the actor keeps lane ``release_lane`` as
    its driver does. With ``release_after`` (a frame) it ends no earlier than that frame, and from it also at
    once when the reference moves away from ``release_offset``. With ``release_offset`` None it never ends:
    the actor keeps the reference offset where its speed leaves it.
    """

    lane: tuple
    speed: Ramp
    release_offset: float | None
    release_lane: tuple
    offset: float = 0.0
    release_after: int | None = None
    released: bool = False


def scripted_driver_class() -> type:
    """The :func:`~roads.driver_class` vehicle with scripted commands (``scripted_acceleration``,
    ``scripted_lateral``).

    ``scripted_acceleration`` (a :class:`Ramp` [m/s²] or None) caps the IDM's command: the actor brakes or
    speeds up as scripted, but never faster than IDM allows behind a leader; it never reverses.
    ``scripted_lateral`` (a :class:`LateralManoeuvre` or None) replaces the lane keeping's steering until
    released. ``frame`` counts the simulated frames (the env steps the actor once per frame).
    """
    if _SCRIPTED:
        return _SCRIPTED[0]
    base = driver_class()

    class ScriptedDriver(base):
        scripted_acceleration: Ramp | None = None
        scripted_lateral: LateralManoeuvre | None = None
        frame: int = 0

        def act(self, action=None):
            self.frame += 1  # the frame this step simulates
            super().act(action)
            if self.crashed or not isinstance(getattr(self, "action", None), dict):
                return
            if self.scripted_acceleration is not None:
                command = min(self.action["acceleration"], self.scripted_acceleration(self.frame))
                # Never reverse: a scripted stop ends at zero speed.
                self.action["acceleration"] = max(command, -self.speed / FRAME_PERIOD)
            if self.scripted_lateral is not None and not self.scripted_lateral.released:
                self.action["steering"] = self._steer(self.scripted_lateral)

        def _steer(self, manoeuvre: LateralManoeuvre) -> float:
            # highway-env's lane-keeping controller (ControlledVehicle.steering_control), aimed at the
            # reference offset with its speed as feed-forward.
            speed = manoeuvre.speed(self.frame)
            before, release = manoeuvre.offset, manoeuvre.release_offset
            manoeuvre.offset += speed * FRAME_PERIOD
            moving = np.sign(speed)
            # Released when the reference reaches the release offset moving towards it (not when it
            # starts there, as a correction back to the lane centre does), never before release_after; from
            # it also when it moves away from the release offset.
            if release is None:  # held for good
                reached = False
            elif manoeuvre.release_after is None:
                reached = moving * (release - before) > 0 and moving * (manoeuvre.offset - release) >= 0
            else:
                reached = self.frame >= manoeuvre.release_after and moving * (manoeuvre.offset - release) >= 0
            if reached:
                manoeuvre.released = True
                self.target_lane_index = manoeuvre.release_lane
                return float(self.steering_control(self.target_lane_index))
            lane = self.road.network.get_lane(manoeuvre.lane)
            s, lateral = lane.local_coordinates(self.position)
            ahead = max(self.speed, 1e-3)
            lane_heading = lane.heading_at(s + ahead * self.TAU_PURSUIT)
            lateral_speed = speed + self.KP_LATERAL * (manoeuvre.offset - lateral)
            heading_command = np.arcsin(np.clip(lateral_speed / ahead, -1.0, 1.0))
            heading_ref = lane_heading + np.clip(heading_command, -np.pi / 4, np.pi / 4)
            error = (heading_ref - self.heading + np.pi) % (2 * np.pi) - np.pi
            heading_rate = self.KP_HEADING * error
            slip = np.arcsin(np.clip(self.LENGTH / 2 / ahead * heading_rate, -1.0, 1.0))
            steering = np.arctan(2 * np.tan(slip))
            return float(np.clip(steering, -self.MAX_STEERING_ANGLE, self.MAX_STEERING_ANGLE))

    _SCRIPTED.append(ScriptedDriver)
    return ScriptedDriver


_SCRIPTED: list[type] = []
