"""One inference per request, the same code path as the in-process evaluation
(:class:`aqf.eval.agents.PolicyAgent` with a batch of one), so a remote loop and a local loop give
the same trajectories for the same frames and seeds."""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np

from aqf.model.agent import PolicyAgent
from aqf.model.decision import Observation
from aqf.serve.protocol import PROTOCOL_VERSION, InferRequest, ServeLimits


def checkpoint_label(checkpoint: str) -> str:
    """``.../action_qformer-full_update/policy`` -> ``action_qformer-full_update/policy`` (no filesystem path)."""
    p = Path(checkpoint)
    return f"{p.parent.name}/{p.name}" if p.name == "policy" and p.parent.name else p.name


class PolicyService:
    """``lp``: a :class:`~aqf.model.modeling_vla.LoadedPolicy`; ``closed_loop`` (``eval.closed_loop``)
    gives the defaults (samples, DDIM steps, decoding); ``sim``, the simulator settings the policy was
    trained with, says what it expects (camera, waypoint spacing); ``compile``: the agent's
    single-observation ``torch.compile`` path (see :class:`~aqf.model.agent.PolicyAgent`). Not
    thread-safe: the server calls it from one worker thread."""

    def __init__(self, lp, closed_loop, sim, checkpoint: str = "", compile: bool = False) -> None:
        from aqf.eval.evaluate import model_name

        self.sim = sim
        self.head = lp.model.cfg.head
        self.meta = lp.meta
        self.name = model_name(lp.model.cfg, lp.meta["routing"])
        self.checkpoint = checkpoint
        self.default_samples = closed_loop.num_samples
        self.agent = PolicyAgent.for_closed_loop(lp.model, closed_loop, self.name, compile)

    def metadata(self, limits: ServeLimits, auth_required: bool) -> dict:
        h = self.head
        cam = self.sim.camera
        # the run's name only: metadata goes to every connection before it authenticates, so no path
        return {
            "type": "metadata",
            "protocol": PROTOCOL_VERSION,
            "model": self.name,
            "checkpoint": checkpoint_label(self.checkpoint),
            "interface": self.meta.get("interface"),
            "routing": self.meta.get("routing"),
            "checkpoint_step": self.meta.get("step"),
            "horizon": h.horizon,
            "action_dim": h.action_dim,
            "action_layout": "local frame (x forward, y left, cos yaw, sin yaw), metres, one step per "
            f"{self.sim.controller.waypoint_dt} s",
            "default_num_samples": self.default_samples,
            "compiled": self.agent.compile,
            "camera": {"width": cam.width, "height": cam.height, "hfov_deg": cam.hfov_deg},
            "auth_required": auth_required,
            "limits": limits.as_dict(),
        }

    def infer(self, req: InferRequest) -> dict:
        t0 = time.perf_counter()
        self.agent.num_samples = req.num_samples or self.default_samples
        d = self.agent.act(
            [Observation(rgb=req.image, task=req.task, seed=int(req.seed), instruction=req.instruction)]
        )[0]
        timings = {k: round(float(v), 6) for k, v in d.timings.items()}
        timings["total_inference"] = round(time.perf_counter() - t0, 6)
        return {
            "type": "result",
            "id": req.id,
            "instruction": d.instruction,
            "generated": d.generated,
            "ood": d.ood,
            "trajectory": d.trajectory.astype(np.float32),
            "samples": d.samples.astype(np.float32),
            "chosen": int(d.chosen),
            "timings": timings,
        }
