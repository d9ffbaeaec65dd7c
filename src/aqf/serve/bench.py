"""``aqf bench all``'s serving part: what the websocket hop costs a robot.

For one policy (a checkpoint, or the untrained tiny AQF built here) and one camera frame: the
in-process inference latency (this thread), the loopback round trip through ``aqf serve`` with raw
and PNG frames (p50 / p95 ms, message sizes), the server's own inference time per request
(``server_inference_ms_p50``, on its worker thread at ``torch_threads``) and the hop
(``{raw,png}_overhead_ms_p50``: round trip minus the server's inference time for the same request:
transport, (de)serialisation, image decoding, queueing). Given-instruction requests, so the work per
request is fixed.
"""

from __future__ import annotations

import statistics
import time

import numpy as np

TARGETS: dict = {"raw_overhead_ms_p50": ("<=", 5.0)}  # the hop a robot pays over in-process inference


def _pct(xs: list[float], q: float) -> float:
    xs = sorted(xs)
    return xs[min(len(xs) - 1, int(round(q * (len(xs) - 1))))]


def _frame(cfg) -> np.ndarray:
    """A real simulator frame (a shifted-domain hallway probe view), so PNG sizes are realistic."""
    from aqf.sim.probes import build_probe
    from aqf.sim.render import SceneRenderer

    scene = build_probe("hallway", "shifted", 0, cfg.sim.robot.radius)
    x, y, yaw = scene.views[0]
    with SceneRenderer(scene, cfg.sim.camera, cfg.sim.render, seed=cfg.seed) as r:
        return r.rgb(x, y, yaw, rng=np.random.default_rng(0))


def run_bench(
    cfg, checkpoint: str | None = None, requests: int = 30, compile: bool = True, torch_threads: int = 1
) -> dict:
    from aqf.model.decision import Observation
    from aqf.serve.client import PolicyClient
    from aqf.serve.protocol import packb
    from aqf.serve.server import PolicyServer, ServerThread
    from aqf.serve.service import PolicyService

    if checkpoint:
        from aqf.eval.evaluate import load_for_eval

        lp, mcfg = load_for_eval(checkpoint, None, [])
    else:
        from aqf.model.modeling_vla import LoadedPolicy, NavVLA

        mcfg = cfg
        lp = LoadedPolicy(
            NavVLA.from_config(cfg.policy, cfg.backbone, cfg.train.policy.routing, cfg.seed).eval(),
            {"interface": cfg.policy.interface, "routing": cfg.train.policy.routing, "step": 0},
        )
    svc = PolicyService(lp, mcfg.eval.closed_loop, mcfg.sim, checkpoint or "untrained", compile=compile)
    rgb = _frame(mcfg)
    obs = Observation(rgb, "find the fridge", 0, "turn left")
    res: dict = {
        "requests": requests,
        "trained": bool(checkpoint),
        "compiled": compile,
        "torch_threads": torch_threads,
        "frame": f"{rgb.shape[1]}x{rgb.shape[0]}",
    }
    lat: dict[str, list[float]] = {"in_process": [], "raw": [], "png": []}
    # In-process first, then through the server: torch calls from two OS threads in turn (this one
    # and the server's worker) make each other's OpenMP teams spin-wait, which on 2 cores inflated
    # both figures about 4x when interleaved; a deployed server runs torch on its worker alone.
    for i in range(-3, requests):  # 3 warm-up calls (and compilation)
        t = time.perf_counter()
        svc.agent.act([Observation(rgb, obs.task, max(i, 0), obs.instruction)])
        if i >= 0:
            lat["in_process"].append(1e3 * (time.perf_counter() - t))
    hop: dict[str, list[float]] = {"raw": [], "png": []}
    with (
        ServerThread(PolicyServer(svc, port=0, torch_threads=torch_threads)) as st,
        PolicyClient(f"ws://127.0.0.1:{st.port}", image_encoding="raw") as raw,
        PolicyClient(f"ws://127.0.0.1:{st.port}", image_encoding="png") as png,
    ):
        clients = {"raw": raw, "png": png}
        for i in range(-3, requests):  # raw and PNG interleaved, so a load drift hits both alike
            for enc, c in clients.items():
                t = time.perf_counter()
                reply = c.infer(rgb, obs.task, obs.instruction, seed=max(i, 0))
                if i >= 0:
                    lat[enc].append(1e3 * (time.perf_counter() - t))
                    hop[enc].append(lat[enc][-1] - 1e3 * reply["timings"]["total_inference"])
                    lat.setdefault("server_inference", []).append(1e3 * reply["timings"]["total_inference"])
        for enc, c in clients.items():
            res[f"{enc}_request_bytes"] = len(
                packb(
                    {
                        "type": "infer",
                        "image": c._image(rgb),
                        "task": obs.task,
                        "instruction": obs.instruction,
                        "seed": 0,
                    }
                )
            )
    res["in_process_ms_p50"] = statistics.median(lat["in_process"])
    res["in_process_ms_p95"] = _pct(lat["in_process"], 0.95)
    for enc in clients:
        res[f"{enc}_round_trip_ms_p50"] = statistics.median(lat[enc])
        res[f"{enc}_round_trip_ms_p95"] = _pct(lat[enc], 0.95)
        res[f"{enc}_overhead_ms_p50"] = statistics.median(hop[enc])
    res["server_inference_ms_p50"] = statistics.median(lat["server_inference"])
    res["targets_met"] = {k: (res[k] >= v if op == ">=" else res[k] <= v) for k, (op, v) in TARGETS.items()}
    return res
