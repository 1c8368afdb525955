"""The true state around the ego, as numbers: what a privileged driver reads.

``("privileged", "ego")`` and ``("privileged", "vehicles")`` are observations of
:class:`~torchrl_stitch.envs.DrivingEnv` (``privileged=True``). They are read by the experts
(:mod:`~torchrl_stitch.envs.drivers`) and, in place of a learned latent, by the downstream stack
of the perception ladder (true kinematics of the nearest cars). No sensor is involved.

Both are in the ego's road frame: every road of our scenarios runs along ``+x`` with lanes
``LANE_WIDTH_M`` apart, so ``dx`` is the distance ahead along the road and ``dy`` the offset to
the right (highway-env's ``y`` grows to the right).
"""

from __future__ import annotations

import numpy as np
import torch
from torchrl.data import Composite, Unbounded

EGO_FEATURES = (
    "speed",
    "target_speed",
    "lane",
    "target_lane",
    "lateral_m",
    "heading",
    "lanes_left",
    "lanes_right",
)
"""Columns of ``("privileged", "ego")``: speed and the speed its controller tracks (m/s), the
main-road lane it is in (0 the leftmost) and the lane its controller steers to (the same
under continuous control), its offset from its lane's centre (m, positive to the right) and
heading (rad) relative to the road, and the main-road lanes left and right of it."""
VEHICLE_FEATURES = ("present", "dx", "dy", "vx", "vy")
"""Columns of a ``("privileged", "vehicles")`` row: 1 for a car (0 for padding), its
position relative to the ego (m) and its velocity (m/s)."""
NEIGHBOURS = 10
"""Rows of ``("privileged", "vehicles")``: the nearest cars first."""
SENSING_RANGE_M = 120.0
"""Cars farther than this (either way along the road) are not listed."""
LANE_WIDTH_M = 4.0
"""Lane spacing of every scenario's road (highway-env's default lane width)."""
EGO_SCALE = (30.0, 30.0, 1.0, 1.0, LANE_WIDTH_M, 0.2, 1.0, 1.0)
"""Typical magnitude of each ego feature (to normalise by)."""
VEHICLE_SCALE = (1.0, 50.0, 2 * LANE_WIDTH_M, 30.0, 5.0)
"""Typical magnitude of each vehicle feature (to normalise by)."""


def privileged_spec() -> Composite:
    return Composite(
        ego=Unbounded(shape=(len(EGO_FEATURES),), dtype=torch.float32),
        vehicles=Unbounded(shape=(NEIGHBOURS, len(VEHICLE_FEATURES)), dtype=torch.float32),
    )


def privileged_state(sim, lanes_count: int) -> dict[str, torch.Tensor]:
    """The ego's state and its ``NEIGHBOURS`` nearest cars in ``sim`` (a highway-env env
    whose main road has ``lanes_count`` lanes at ``y = 0, LANE_WIDTH_M, ...``)."""
    ego = sim.vehicle
    x, y = ego.position
    lane = int(np.clip(np.round(y / LANE_WIDTH_M), 0, lanes_count - 1))
    target = getattr(ego, "target_lane_index", None)
    ego_row = np.array(
        [
            ego.speed,
            getattr(ego, "target_speed", ego.speed),
            lane,
            lane if target is None else min(int(target[2]), lanes_count - 1),
            y - lane * LANE_WIDTH_M,
            (ego.heading + np.pi) % (2 * np.pi) - np.pi,
            lane,
            lanes_count - 1 - lane,
        ],
        dtype=np.float32,
    )
    rows = np.zeros((NEIGHBOURS, len(VEHICLE_FEATURES)), dtype=np.float32)
    others = [v for v in sim.road.vehicles if v is not ego]
    if others:
        pos = np.array([v.position for v in others]) - (x, y)
        near = np.abs(pos[:, 0]) <= SENSING_RANGE_M
        order = np.argsort(np.hypot(*pos.T))
        order = order[near[order]][:NEIGHBOURS]
        vel = np.array([v.velocity for v in others])
        rows[: len(order)] = np.column_stack([np.ones(len(order)), pos[order], vel[order]])
    return {"ego": torch.from_numpy(ego_row), "vehicles": torch.from_numpy(rows)}
