"""Conflict labels for the conflict loss (paper Sec. 3.3): which vocabulary trajectories collide
with other agents' ground-truth future boxes, or leave the road.

numpy only, vectorised over the whole vocabulary, so the same check serves as the service-side
rule-based filter of top-K proposals against *predicted* agents and lanes.
"""

from __future__ import annotations

import numpy as np

EGO_LENGTH, EGO_WIDTH = 5.0, 2.0  # highway-env's vehicle box, metres
LANE_HALF_WIDTH = 2.0  # highway-env lanes are 4 m; "on road" = within half a lane of a centreline
# m: how far ahead lanes are recorded (data/highway.py) and so predicted; a lane reaching it goes on
MAP_AHEAD = 80.0


def trajectory_headings(trajectories: np.ndarray) -> np.ndarray:
    """(..., T, 2) waypoints from the origin -> (..., T) heading of each step's displacement.
    A near-zero step (standing still) keeps heading 0, the ego's current heading."""
    prev = np.concatenate([np.zeros_like(trajectories[..., :1, :]), trajectories[..., :-1, :]], axis=-2)
    d = trajectories - prev
    moving = np.linalg.norm(d, axis=-1) > 1e-3
    return np.where(moving, np.arctan2(d[..., 1], d[..., 0]), 0.0)


def boxes_overlap(
    c1: np.ndarray, h1: np.ndarray, size1: np.ndarray, c2: np.ndarray, h2: np.ndarray, size2: np.ndarray
) -> np.ndarray:
    """Separating-axis test for oriented rectangles, broadcast over leading dims.

    c: (..., 2) centres; h: (...) headings; size: (..., 2) full length and width."""
    d = c2 - c1
    axes1 = np.stack([np.cos(h1), np.sin(h1)], -1), np.stack([-np.sin(h1), np.cos(h1)], -1)
    axes2 = np.stack([np.cos(h2), np.sin(h2)], -1), np.stack([-np.sin(h2), np.cos(h2)], -1)
    half1, half2 = size1 / 2, size2 / 2
    overlap = np.ones(np.broadcast_shapes(d.shape[:-1], h1.shape, h2.shape), dtype=bool)
    for u in (*axes1, *axes2):
        r1 = half1[..., 0] * np.abs(np.sum(u * axes1[0], -1)) + half1[..., 1] * np.abs(
            np.sum(u * axes1[1], -1)
        )
        r2 = half2[..., 0] * np.abs(np.sum(u * axes2[0], -1)) + half2[..., 1] * np.abs(
            np.sum(u * axes2[1], -1)
        )
        overlap &= np.abs(np.sum(d * u, -1)) <= r1 + r2
    return overlap


def _contacts(
    trajectories: np.ndarray,
    agent_boxes: np.ndarray,
    agent_future: np.ndarray,
    agent_future_valid: np.ndarray,
    ego_headings: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The (trajectory, waypoint, agent) index triples, three (C,) arrays, where the ego box
    overlaps an agent's box at the same time. Shapes as in `collides`; `ego_headings` (N, T)
    default to the trajectories' own."""
    none = (np.zeros(0, int),) * 3
    if len(agent_boxes) == 0:
        return none
    agent_pos = (agent_boxes[:, None, :2] + agent_future).transpose(1, 0, 2)  # (T, A, 2)
    # Boxes whose centres are further apart than their half-diagonals sum cannot touch: only the
    # few close (trajectory, time, agent) triples go through the exact test.
    reach = np.hypot(EGO_LENGTH, EGO_WIDTH) / 2 + np.hypot(agent_boxes[:, 2], agent_boxes[:, 3]) / 2  # (A,)
    d2 = ((trajectories[:, :, None, :] - agent_pos[None]) ** 2).sum(-1)  # (N, T, A)
    n, t, a = np.nonzero((d2 <= reach**2) & agent_future_valid.T[None])
    if len(n) == 0:
        return none
    ego_h = trajectory_headings(trajectories) if ego_headings is None else ego_headings  # (N, T)
    agent_h = np.arctan2(agent_boxes[:, 5], agent_boxes[:, 4])  # (A,)
    hit = boxes_overlap(
        trajectories[n, t],
        ego_h[n, t],
        np.array([EGO_LENGTH, EGO_WIDTH]),
        agent_pos[t, a],
        agent_h[a],
        agent_boxes[a, 2:4],
    )
    return n[hit], t[hit], a[hit]


def collides(
    trajectories: np.ndarray,
    agent_boxes: np.ndarray,
    agent_future: np.ndarray,
    agent_future_valid: np.ndarray,
) -> np.ndarray:
    """(N, T, 2) ego trajectories vs agents -> (N,) bool, True if the ego box at any waypoint
    overlaps an agent's box at the same time.

    agent_boxes (A, 6): x, y, length, width, cos, sin (ego frame, now); agent_future (A, T, 2)
    offsets from the agent's current position; agent_future_valid (A, T). Agents keep their
    current heading over the 3 s horizon (highway-env agents barely turn in that time)."""
    out = np.zeros(len(trajectories), dtype=bool)
    out[_contacts(trajectories, agent_boxes, agent_future, agent_future_valid)[0]] = True
    return out


HEADWAY_S = (0.5, 1.0)  # s: how far ahead both cars are projected at their current velocities
LANE_CHANGE_Y = 1.0  # m of sideways travel from now beyond which the ego counts as changing lanes


def closes_too_fast(
    trajectories: np.ndarray,
    agent_boxes: np.ndarray,
    agent_future: np.ndarray,
    agent_future_valid: np.ndarray,
    dt: float,
    headway: tuple[float, ...] = HEADWAY_S,
) -> np.ndarray:
    """(N,) bool: trajectories that reach a state from which, at every waypoint's own velocity
    (the ego's and the agents'), the boxes would touch within `headway` seconds. This is the
    time-to-collision check of NAVSIM's PDM score: a plan that stops a metre behind a braking
    car, or cuts into a gap its follower closes in half a second, is as unsafe as one that
    touches it, though no box overlaps inside the horizon.

    As in NAVSIM, an agent behind the ego only counts while the ego changes lanes (more than
    LANE_CHANGE_Y sideways from now): a car that closes on us from behind in our own lane is its
    driver's to avoid. Shapes as in `collides`; dt is the waypoint spacing in seconds."""
    out = np.zeros(len(trajectories), dtype=bool)
    if len(agent_boxes) == 0:
        return out
    ego_v = np.diff(trajectories, axis=1, prepend=0.0) / dt  # (N, T, 2), from the origin (now)
    agent_v = np.diff(agent_future, axis=1, prepend=0.0) / dt  # (A, T, 2)
    ego_h = trajectory_headings(trajectories)  # (N, T)
    for tau in headway:
        # The boxes keep their headings at each waypoint while projected.
        n, t, a = _contacts(
            trajectories + ego_v * tau, agent_boxes, agent_future + agent_v * tau, agent_future_valid, ego_h
        )
        if len(n) == 0:
            continue
        gap = agent_boxes[a, :2] + agent_future[a, t] - trajectories[n, t]  # (C, 2) agent - ego, at t
        ahead = gap[:, 0] * np.cos(ego_h[n, t]) + gap[:, 1] * np.sin(ego_h[n, t]) > 0
        changing = np.abs(trajectories[n, t, 1]) > LANE_CHANGE_Y
        out[n[ahead | changing]] = True
    return out


def cannot_stop_behind(
    trajectories: np.ndarray,
    agent_boxes: np.ndarray,
    agent_future: np.ndarray,
    agent_future_valid: np.ndarray,
    dt: float,
    brake: float,
) -> np.ndarray:
    """(N,) bool: trajectories that end the horizon closing on an agent in their path faster than
    braking at `brake` m/s^2 can absorb in the gap left, while the agent drives on at its own
    last velocity (the free gap < closing speed^2 / (2 brake)).

    This is the "too fast for the gap" that a box overlap within the horizon misses: a plan that
    arrives at 3 s at 20 m/s four metres behind a car doing 10 m/s touches nothing inside the
    horizon and is unsafe all the same (a Responsibility-Sensitive-Safety distance with a leader
    that does not brake). "In its path": ahead along the ego's last heading, the boxes overlapping
    sideways. Shapes as in `collides`; dt is the waypoint spacing in seconds."""
    out = np.zeros(len(trajectories), dtype=bool)
    both = agent_future_valid[:, -1] & agent_future_valid[:, -2]  # a last velocity exists
    if len(agent_boxes) == 0 or not both.any():
        return out
    boxes, future = agent_boxes[both], agent_future[both]
    ego_end = trajectories[:, -1]  # (N, 2)
    ego_v = (trajectories[:, -1] - trajectories[:, -2]) / dt  # (N, 2)
    heading = trajectory_headings(trajectories)[:, -1]  # (N,)
    forward = np.stack([np.cos(heading), np.sin(heading)], -1)  # (N, 2)
    left = np.stack([-forward[:, 1], forward[:, 0]], -1)  # (N, 2)
    agent_end = boxes[:, :2] + future[:, -1]  # (A, 2)
    agent_v = (future[:, -1] - future[:, -2]) / dt  # (A, 2)
    d = agent_end[None] - ego_end[:, None]  # (N, A, 2)
    along = (d * forward[:, None]).sum(-1)  # (N, A)
    side = (d * left[:, None]).sum(-1)  # (N, A)
    gap = along - (EGO_LENGTH + boxes[:, 2]) / 2  # (N, A) bumper to bumper
    closing = ((ego_v[:, None] - agent_v[None]) * forward[:, None]).sum(-1)  # (N, A) m/s
    in_path = (along > 0) & (np.abs(side) < (EGO_WIDTH + boxes[:, 3]) / 2)
    short = (closing > 0) & (gap < closing**2 / (2 * brake))
    return (in_path & short).any(axis=1)


def off_road(trajectories: np.ndarray, centrelines: np.ndarray, reach: float) -> np.ndarray:
    """(N, T, 2) trajectories vs lane centrelines (L, P, 2) -> (N,) bool, True if any waypoint
    is more than LANE_HALF_WIDTH from every lane, highway-env's own on-road rule.

    Assumes lanes run roughly along the ego's x axis (highway and merge): a lane's lateral
    position at a waypoint's x is interpolated along its polyline. A lane that reaches the end of
    the recorded stretch (`reach`, metres ahead) is extended beyond it; one that ends earlier
    (a merge lane) is not. With no lane known, nothing is flagged."""
    if len(centrelines) == 0:
        return np.zeros(len(trajectories), dtype=bool)
    x, y = trajectories[..., 0], trajectories[..., 1]  # (N, T)
    on = np.zeros(x.shape, dtype=bool)
    for line in centrelines:
        order = np.argsort(line[:, 0])
        lx, ly = line[order, 0], line[order, 1]
        x_max = np.inf if lx[-1] >= reach - 2.0 else lx[-1] + 1.0
        within = (x >= lx[0] - 1.0) & (x <= x_max)
        on |= within & (np.abs(y - np.interp(x, lx, ly)) <= LANE_HALF_WIDTH)
    return ~on.all(axis=1)


def conflict_labels(
    vocabulary: np.ndarray,
    agent_boxes: np.ndarray,
    agent_future: np.ndarray,
    agent_future_valid: np.ndarray,
    agent_valid: np.ndarray,
    map_points: np.ndarray,
    map_classes: np.ndarray,
    map_valid: np.ndarray,
    reach: float,
    dt: float = 0.5,
    headway: tuple[float, ...] = (),
    brake: float = 0.0,
) -> np.ndarray:
    """One sample's labels: (N,) bool over the vocabulary (collision or off-road; with
    `headway`, also closing on an agent too fast, `closes_too_fast`; with `brake` > 0, also
    ending the horizon too fast for the gap, `cannot_stop_behind`; waypoints `dt` apart)."""
    agents = agent_boxes[agent_valid], agent_future[agent_valid], agent_future_valid[agent_valid]
    hit = collides(vocabulary, *agents)
    if headway:
        hit |= closes_too_fast(vocabulary, *agents, dt, headway)
    if brake > 0:
        hit |= cannot_stop_behind(vocabulary, *agents, dt, brake)
    lanes = map_points[map_valid & (map_classes == 0)]
    return hit | off_road(vocabulary, lanes, reach)


def perceived_conflicts(
    trajectories: np.ndarray, perception: dict[str, np.ndarray], reach: float, threshold: float = 0.5
) -> np.ndarray:
    """The rule-based wrapper's check: (N, T, 2) trajectories vs the scene encoder's *predicted*
    agents and lanes for one sample (the encoder graph's agent_* / map_* outputs, batch row) ->
    (N,) bool conflict flags.

    An agent or lane counts when its existence probability (sigmoid of the logit) exceeds
    `threshold`; each agent moves along its most likely motion mode."""
    exists = 1.0 / (1.0 + np.exp(-perception["agent_logits"])) > threshold  # (Q,)
    boxes = perception["agent_boxes"][exists].copy()  # (A, 6)
    boxes[:, 2:4] = np.maximum(boxes[:, 2:4], 0.0)
    modes = perception["agent_mode_logits"][exists].argmax(-1)  # (A,)
    future = perception["agent_motion"][exists][np.arange(len(modes)), modes]  # (A, T, 2)
    hit = collides(trajectories, boxes, future, np.ones(future.shape[:2], dtype=bool))
    lane = 1.0 / (1.0 + np.exp(-perception["map_logits"][:, 0])) > threshold  # class 0: lane centreline
    return hit | off_road(trajectories, perception["map_points"][lane], reach)


# The conflict signal checks this many of the most probable trajectories, not all N: they hold
# nearly all the mass, and checking 4,096 costs up to ~14 ms on the event loop.
CONFLICT_TOP = 256


def conflict_mass(
    probs: np.ndarray,
    trajectories: np.ndarray,
    perception: dict[str, np.ndarray],
    flags: np.ndarray | None = None,
) -> float:
    """probs: (N,) over trajectories (N, T, 2) -> the mass of the CONFLICT_TOP most probable that
    conflict with the perceived scene. flags: (N,) the same check already run on all N."""
    likely = np.argpartition(-probs, min(CONFLICT_TOP, len(probs)) - 1)[:CONFLICT_TOP]  # (M,)
    hit = (
        flags[likely]
        if flags is not None
        else perceived_conflicts(trajectories[likely], perception, MAP_AHEAD)
    )
    # float32 sums of a whole distribution can land a few ulps above 1, and a conflict threshold of
    # 1 means "never fall back".
    return min(float(probs[likely][hit].sum()), 1.0)
