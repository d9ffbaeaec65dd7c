"""Run inside a venv with ``lerobot`` (not this project's): opens an ``aqf data export-lerobot`` folder
with ``LeRobotDataset`` and compares it with what the exporter's side expects.

usage: python lerobot_check.py OUT EXPECTED.npz WAYPOINT_DT

EXPECTED.npz (written by the test from our dataset, in export order): ``images`` (N, H, W, 3) uint8,
``actions`` (N, H, 4) float32 chunks, ``poses`` (N, 3), ``expert`` (N,) bool, ``episode`` (N,) int.
Prints one JSON line with the checks it made; exits 1 on the first mismatch.
"""

from __future__ import annotations

import json
import sys

import numpy as np


def to_local(origin: np.ndarray, poses: np.ndarray) -> np.ndarray:
    c, s = np.cos(origin[2]), np.sin(origin[2])
    d = poses[:, :2] - origin[None, :2]
    dyaw = poses[:, 2] - origin[2]
    return np.stack([c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1], np.cos(dyaw), np.sin(dyaw)], axis=1)


def main(out: str, expected: str, waypoint_dt: float) -> int:
    from lerobot.datasets.lerobot_dataset import LeRobotDataset, LeRobotDatasetMetadata

    exp = np.load(expected)
    meta = LeRobotDatasetMetadata("local/aqf-export", root=out)
    fps = meta.fps
    ratio = round(1.0 / fps / waypoint_dt)  # chunk steps per frame
    horizon = exp["actions"].shape[1]
    ks = [k for k in range(1, horizon + 1) if k * ratio <= horizon]
    ds = LeRobotDataset(
        "local/aqf-export", root=out, delta_timestamps={"observation.state": [0.0] + [k / fps for k in ks]}
    )
    n = len(exp["images"])
    assert len(ds) == n == meta.total_frames, (len(ds), n, meta.total_frames)
    rebuilt = waypoints = 0
    worst = 0.0
    for i in range(n):
        item = ds[i]
        img = (item["observation.images.front"].numpy().transpose(1, 2, 0) * 255.0).round().astype(np.uint8)
        assert np.array_equal(img, exp["images"][i]), f"frame {i} differs"
        assert np.allclose(item["action"].numpy(), exp["actions"][i][0], atol=1e-6), f"action {i}"
        assert np.allclose(item["action_chunk"].numpy(), exp["actions"][i], atol=1e-6), f"chunk {i}"
        assert isinstance(item["task"], str) and item["task"], f"task {i}"
        states = item["observation.state"].numpy().astype(np.float64)  # (1 + len(ks), 3)
        assert np.allclose(states[0], exp["poses"][i], atol=1e-5), f"state {i}"
        pad = item["observation.state_is_pad"].numpy()[1:]
        # padding repeats the run's last frame: the chunk's own padding when that frame is the stop
        # sample, a dropped row otherwise (the exporter cuts runs at gaps), so only real frames count
        if exp["expert"][i] and not pad.all():
            local = to_local(states[0], states[1:])[~pad]
            want = exp["actions"][i][[k * ratio - 1 for k in ks]][~pad]
            err = float(np.abs(local - want).max())
            worst = max(worst, err)
            assert err < 1e-4, f"frame {i}: rebuilt chunk differs by {err}"
            rebuilt += 1
            waypoints += int((~pad).sum())
    print(
        json.dumps(
            {
                "frames": n,
                "episodes": meta.total_episodes,
                "fps": fps,
                "chunk_steps_per_frame": ratio,
                "rebuilt_chunks": rebuilt,
                "rebuilt_waypoints": waypoints,
                "max_error_m": worst,
            }
        )
    )
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1], sys.argv[2], float(sys.argv[3])))
