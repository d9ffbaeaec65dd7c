"""Action chunks: the future of an expert trajectory in the local frame of the current pose.

Convention (paper §3.1, DESIGN §4): one chunk is H = 8 steps of (x, y, yaw_dx, yaw_dy), where
(x, y) is the future position in metres in the frame of the current pose (x forward, y left) and
(yaw_dx, yaw_dy) = (cos dyaw, sin dyaw) the future heading relative to the current one. Step k is
the pose k * dt seconds after the current time, dt = ``sim.controller.waypoint_dt`` (0.5 s by
default, so a chunk spans 4 s). At the robot's limits (0.5 m/s, 90 deg/s) one step moves at most
0.25 m and turns at most 45 degrees, and a chunk at most 2 m. Steps after the end of the
trajectory repeat its last pose and get mask 0. ``progress`` is the remaining geodesic distance to
the goal at each step divided by the episode's start distance (clipped to [0, 1]; 0 = at a goal
view point), masked like the actions.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from aqf.errors import AQFError

# The chunk length H when nothing sets it. The one config field is ``policy.head.horizon``; the data
# side (``data.sampling.horizon``) and evaluation follow it (see AQFConfig).
DEFAULT_HORIZON = 8


@dataclass
class ActionChunk:
    """``actions`` (H, 4) float32; ``mask`` (H,) bool; ``progress`` (H,) float32; ``progress_now``
    the normalised remaining distance at the current pose."""

    actions: np.ndarray
    mask: np.ndarray
    progress: np.ndarray
    progress_now: float = 0.0

    @property
    def horizon(self) -> int:
        return int(self.actions.shape[0])


def to_local_frame(origin, poses) -> np.ndarray:
    """World poses (K, 3) of (x, y, yaw) -> (K, 4) of (x, y, yaw_dx, yaw_dy) in the frame of ``origin`` (3,)."""
    o = np.asarray(origin, dtype=np.float64).reshape(3)
    p = np.asarray(poses, dtype=np.float64).reshape(-1, 3)
    if not (np.isfinite(o).all() and np.isfinite(p).all()):
        raise AQFError("poses contain NaN or inf")
    c, s = np.cos(o[2]), np.sin(o[2])
    d = p[:, :2] - o[None, :2]
    dyaw = p[:, 2] - o[2]
    return np.stack([c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1], np.cos(dyaw), np.sin(dyaw)], axis=1)


def _chunk(
    origin: np.ndarray,
    future: np.ndarray,
    mask: np.ndarray,
    rem_now: float | None,
    rem_future: np.ndarray | None,
    norm: float | None,
) -> ActionChunk:
    """Assembles a chunk from the current pose, H future poses (padded ones repeat the last valid
    pose) and their remaining distances."""
    actions = to_local_frame(origin, future).astype(np.float32)
    horizon = len(future)
    if rem_future is None:
        progress, now = np.zeros(horizon, np.float32), 0.0
    else:
        n = float(norm if norm is not None else rem_now)
        n = n if np.isfinite(n) and n > 1e-6 else 1.0
        progress = np.clip(np.asarray(rem_future, dtype=np.float64) / n, 0.0, 1.0).astype(np.float32)
        now = float(np.clip(rem_now / n, 0.0, 1.0))
    progress[~mask] = progress[mask][-1] if mask.any() else np.float32(now)
    return ActionChunk(actions=actions, mask=mask, progress=progress, progress_now=now)


def chunk_at(
    poses: np.ndarray,
    t0: int,
    stride: int,
    horizon: int = DEFAULT_HORIZON,
    remaining: np.ndarray | None = None,
    start_distance: float | None = None,
) -> ActionChunk:
    """The chunk at index ``t0`` of a pose sequence sampled every ``dt / stride`` seconds.

    Args:
        poses: (T, 3) world poses (x, y, yaw) at a fixed time step.
        t0: index of the current pose.
        stride: pose-sequence steps per chunk step (``waypoint_dt / sim_dt``).
        horizon: chunk steps H.
        remaining: (T,) remaining geodesic distance to the goal at each pose (progress is 0 when None).
        start_distance: normaliser of ``remaining`` (the episode's start distance; default remaining[t0]).
    """
    poses = np.asarray(poses, dtype=np.float64)
    T = len(poses)
    if not 0 <= t0 < T:
        raise AQFError(f"chunk index {t0} outside a trajectory of {T} poses")
    if stride < 1 or horizon < 1:
        raise AQFError(f"stride and horizon must be >= 1, got {stride}, {horizon}")
    idx = t0 + stride * np.arange(1, horizon + 1)
    mask = idx <= T - 1
    idx = np.minimum(idx, T - 1)
    rem = None if remaining is None else np.asarray(remaining, dtype=np.float64)
    return _chunk(
        poses[t0], poses[idx], mask, None if rem is None else rem[t0], None if rem is None else rem[idx], start_distance
    )


def chunk_at_time(
    times: np.ndarray,
    poses: np.ndarray,
    t: float,
    dt: float,
    horizon: int = DEFAULT_HORIZON,
    remaining: np.ndarray | None = None,
    start_distance: float | None = None,
) -> ActionChunk:
    """The chunk at time ``t`` of poses recorded at arbitrary increasing ``times`` (seconds):
    future poses at t + k * dt are interpolated (positions linearly, headings along the shorter
    arc); steps after the last recorded time are padding."""
    times = np.asarray(times, dtype=np.float64)
    poses = np.asarray(poses, dtype=np.float64)
    if len(times) != len(poses) or len(times) == 0:
        raise AQFError(f"{len(times)} timestamps for {len(poses)} poses")
    if np.any(np.diff(times) <= 0):
        raise AQFError("timestamps must be strictly increasing")
    q = np.concatenate([[t], t + dt * np.arange(1, horizon + 1)])
    mask = q[1:] <= times[-1] + 1e-9
    q = np.minimum(q, times[-1])
    yaw = np.unwrap(poses[:, 2])
    at = np.stack(
        [np.interp(q, times, poses[:, 0]), np.interp(q, times, poses[:, 1]), np.interp(q, times, yaw)], axis=1
    )
    rem = None if remaining is None else np.interp(q, times, np.asarray(remaining, dtype=np.float64))
    return _chunk(
        at[0], at[1:], mask, None if rem is None else rem[0], None if rem is None else rem[1:], start_distance
    )
