"""The ego and its controller: pure pursuit and a speed loop on a planned trajectory, and the
IDM + MOBIL vehicle that follows a plan when it has one and drives by itself otherwise."""

from __future__ import annotations

import functools
import math

import numpy as np

LOOKAHEAD_S = 1.0  # pure pursuit aims at where the plan is this far ahead in time
SPEED_LOOKAHEAD_S = 0.5  # the speed loop tracks the plan's speed this far ahead
SPEED_GAIN = 2.0  # 1/s: acceleration per m/s of speed error
MAX_ACCEL, MAX_STEER = 5.0, math.pi / 4  # highway-env's ContinuousAction ranges


def plan_to_world(trajectory: np.ndarray, position: np.ndarray, heading: float, dt: float) -> np.ndarray:
    """(T, 2) ego-frame waypoints (x forward, y left) -> (T + 1, 3) rows of (t, x, y) in
    highway-env's world frame (y to the right), starting at the current pose at t = 0."""
    c, s = math.cos(heading), math.sin(heading)
    x, y_right = trajectory[:, 0], -trajectory[:, 1]
    world = np.stack([position[0] + x * c - y_right * s, position[1] + x * s + y_right * c], -1)  # (T, 2)
    t = np.arange(len(trajectory) + 1) * dt
    return np.column_stack([t, np.vstack([position, world])])


def plan_point(plan: np.ndarray, t: float) -> np.ndarray:
    """Position on a (t, x, y) plan at time t; beyond the last waypoint, the last segment goes on."""
    if t <= plan[-1, 0]:
        return np.array([np.interp(t, plan[:, 0], plan[:, 1]), np.interp(t, plan[:, 0], plan[:, 2])])
    a, b = plan[-2], plan[-1]
    return b[1:] + (b[1:] - a[1:]) * (t - b[0]) / (b[0] - a[0])


def pursue(
    position: np.ndarray, heading: float, speed: float, length: float, plan: np.ndarray, t: float
) -> dict:
    """Pure pursuit on highway-env's centre-referenced kinematic bicycle, plus a P speed loop.

    The centre's path curvature is sin(beta) / (L/2) with beta = atan(tan(delta) / 2); pure pursuit
    asks for curvature 2 sin(alpha) / L_d towards the lookahead point."""
    target = plan_point(plan, t + LOOKAHEAD_S)
    d = target - position
    dist = float(np.hypot(*d))
    if dist < 1e-3:
        steering = 0.0
    else:
        alpha = math.atan2(d[1], d[0]) - heading
        curvature = 2.0 * math.sin(alpha) / dist
        beta = math.asin(float(np.clip(curvature * length / 2.0, -1.0, 1.0)))
        steering = math.atan(2.0 * math.tan(beta))
    ahead = t + SPEED_LOOKAHEAD_S
    plan_speed = float(np.hypot(*(plan_point(plan, ahead + 0.25) - plan_point(plan, ahead - 0.25)))) / 0.5
    accel = SPEED_GAIN * (plan_speed - speed)
    return {
        "steering": float(np.clip(steering, -MAX_STEER, MAX_STEER)),
        "acceleration": float(np.clip(accel, -MAX_ACCEL, MAX_ACCEL)),
    }


@functools.cache
def loop_ego_class():
    """LoopEgo subclasses highway-env's IDMVehicle, imported only where the simulator runs; the
    class is built once per process, not once per episode."""
    from highway_env.vehicle.behavior import IDMVehicle
    from highway_env.vehicle.kinematics import Vehicle

    class LoopEgo(IDMVehicle):
        """Drives by IDM + MOBIL (the rule-based planner) unless it holds a plan to follow, and
        records what the metrics need at every simulation step."""

        def __init__(self, *args, **kwargs):
            super().__init__(*args, **kwargs)
            self.plan: np.ndarray | None = None  # (T + 1, 3) (t, x, y) world frame, from plan_start
            self.plan_start = 0.0
            self.clock = 0.0
            self.scoring = False  # metrics count from the first planning step (after the warm-up)
            self.progress = 0.0  # m along the lanes, on the road
            self.offroad_s = 0.0
            self.offroad_events = 0  # separate excursions off the road (each is an infraction)
            self.offroad_starts: list[float] = []  # s, when each excursion began
            self.was_on_road = True
            self.trace: list[tuple[float, float, float]] = []  # (t, speed, heading) per step

        def follow(self, plan: np.ndarray | None) -> None:
            if plan is None and self.plan is not None:
                # Handing back to MOBIL: it must start from the lane we are in, not the one it
                # last chose.
                self.target_lane_index = self.lane_index
            self.plan, self.plan_start = plan, self.clock

        def act(self, action=None):
            if self.plan is None or self.crashed:
                return super().act()
            # MOBIL keeps deciding while a plan is followed, else its lane-change intent goes
            # stale and the oracle (a copy of this vehicle) would plan from an old decision.
            self.follow_road()
            if self.enable_lane_change:
                self.change_lane_policy()
            Vehicle.act(
                self,
                pursue(
                    self.position,
                    self.heading,
                    self.speed,
                    self.LENGTH,
                    self.plan,
                    self.clock - self.plan_start,
                ),
            )

        def step(self, dt: float) -> None:
            lane, before, was_crashed = self.lane, self.position.copy(), self.crashed
            super().step(dt)
            self.clock += dt
            if was_crashed or not self.scoring:
                return
            if self.on_road:
                self.progress += float(
                    lane.local_coordinates(self.position)[0] - lane.local_coordinates(before)[0]
                )
            else:
                if self.was_on_road:
                    self.offroad_events += 1
                    self.offroad_starts.append(round(self.clock, 2))
                self.offroad_s += dt
            self.was_on_road = bool(self.on_road)  # numpy bools would reach the JSON report
            self.trace.append((self.clock, float(self.speed), float(self.heading)))

    return LoopEgo


class Perturber:
    """DART-style noise on the oracle: now and then, for 1-3 planning steps, the car follows the
    oracle's plan shifted sideways and stretched in speed, so it visits off-centre, off-heading
    and off-speed states; the oracle's labels from those states teach the way back."""

    RATE = 0.2  # chance per planning step that a perturbation starts
    MAX_OFFSET = 2.5  # m, lateral shift reached at the last waypoint
    SPEED_SCALE = (0.8, 1.2)

    def __init__(self, rng: np.random.Generator):
        self.rng, self.left, self.offset, self.scale = rng, 0, 0.0, 1.0

    def __call__(self, trajectory: np.ndarray) -> np.ndarray:
        if self.left == 0 and self.rng.random() < self.RATE:
            self.left = int(self.rng.integers(1, 4))
            self.offset = float(self.rng.uniform(-self.MAX_OFFSET, self.MAX_OFFSET))
            self.scale = float(self.rng.uniform(*self.SPEED_SCALE))
        if self.left == 0:
            return trajectory
        self.left -= 1
        out = trajectory.copy()
        out[:, 1] += self.offset * np.linspace(1.0, len(out), len(out)) / len(out)  # (T,) ramp
        out[:, 0] *= self.scale
        return out
