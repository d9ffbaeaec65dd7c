"""Agents the evaluation drives: a trained policy, and scripted reference agents for the tests.

An agent maps a batch of :class:`Observation` to one :class:`Decision` each. Every decision holds
the conditioning instruction, ``N`` sampled local-frame trajectories (N, H, 4) and the index of the
representative one. The representative is the **medoid** of the samples
(:func:`aqf.model.policy.representative_index`): the sample with the smallest summed L2 distance
to all others over the steps. Unlike the mean it is an actual sample, so a left and a right mode
never average into a trajectory straight into an obstacle.
"""

from __future__ import annotations

import time
import warnings

import numpy as np
import torch

from aqf.data.chunks import DEFAULT_HORIZON
from aqf.data.grammar import normalize, parse
from aqf.eval.decision import Decision, Observation


def _vision_module(model: torch.nn.Module) -> torch.nn.Module | None:
    for name, m in model.named_modules():
        if name.endswith("visual") and not name.endswith(".visual.visual"):
            return m
    return None


class PolicyAgent:
    """A trained :class:`~aqf.model.modeling_vla.NavVLA` (from :func:`aqf.model.modeling_vla.load_policy`).

    Generated mode: one prefill over the prompt batch, greedy (or sampled) decoding to E_S, parse_pack
    from the generation's own hidden states. Given mode: one teacher-forced forward over prompt +
    given instruction. Then interface -> ``num_samples`` DDIM/DDPM samples per observation, each
    observation's initial noise drawn from its own seed (so a batch's composition does not change an
    environment's samples).

    ``compile``: calls with one observation (a robot; ``aqf serve``) run the interface and the
    denoiser through ``torch.compile`` (1.15-1.25x per control step over eager on a 2-core CPU,
    ``aqf bench inference``; the first calls compile, results agree with eager to ~1e-6).
    Batched calls stay eager: a compiled graph would recompile for every batch size. Where
    compilation fails (e.g. no C++ compiler) the agent warns once and stays eager."""

    def __init__(
        self,
        model,
        cfg,
        name: str | None = None,
        num_samples: int = 8,
        sampling_steps: int | None = None,
        max_new_tokens: int = 24,
        do_sample: bool = False,
        temperature: float = 1.0,
        compile: bool = False,
    ) -> None:
        from aqf.model.sequence import SequenceBuilder

        self.model = model.eval()
        self.cfg = cfg
        self.name = name or cfg.policy.interface
        self.builder = SequenceBuilder(model.processor, cfg.backbone)
        self.num_samples = int(num_samples)
        self.sampling_steps = sampling_steps
        self.max_new_tokens = int(max_new_tokens)
        self.do_sample = bool(do_sample)
        self.temperature = float(temperature)
        self.device = next(model.parameters()).device
        self.compile = bool(compile)
        self._compiled: tuple | None = None  # (interface, denoiser), built on the first single call
        self._vision_s = 0.0
        vis = _vision_module(model.backbone)
        if vis is not None:  # time the vision encoder inside the prefill
            vis.register_forward_pre_hook(self._vision_start)
            vis.register_forward_hook(self._vision_end)

    @classmethod
    def for_closed_loop(cls, model, cfg, name: str | None = None, compile: bool = False) -> "PolicyAgent":
        """The agent with ``cfg.eval.closed_loop``'s sampling and decoding settings."""
        cc = cfg.eval.closed_loop
        return cls(
            model,
            cfg,
            name,
            cc.num_samples,
            cc.sampling_steps,
            cc.max_new_tokens,
            cc.do_sample,
            cc.temperature,
            compile,
        )

    def _interface_and_sampler(self, batch: int):
        """(interface, denoiser or None) for a call of ``batch`` observations: the compiled pair for a
        single observation when ``compile`` is on, else the model's own (None: the head's denoiser)."""
        if not (self.compile and batch == 1):
            return self.model.interface, None
        if self._compiled is None:
            self._compiled = (
                torch.compile(self.model.interface, dynamic=None),
                torch.compile(self.model.head.denoiser, dynamic=None),
            )
        return self._compiled

    def _sample(self, pack, obs: list[Observation]):
        """(trajectories (B, N, H, 4) in metres, medoid indices (B,), interface seconds), on the
        compiled path when it applies; a compilation failure falls back to eager once and for all."""
        from aqf.model.policy import representative_index

        clock = time.perf_counter
        interface, denoiser = self._interface_and_sampler(len(obs))
        try:
            t1 = clock()
            z = interface(pack).z
            t_interface = clock() - t1
            gen_ddpm = torch.Generator(device=self.device).manual_seed(int(obs[0].seed))
            samples = self.model.sample_from_latent(
                z, self.num_samples, gen_ddpm, self.sampling_steps, self._noise(obs).to(self.device), denoiser
            )
        except Exception as exc:  # noqa: BLE001 — torch.compile errors surface at the first call
            if denoiser is None:
                raise
            warnings.warn(
                f"torch.compile failed ({type(exc).__name__}: {str(exc).splitlines()[0][:160]}); running eager",
                RuntimeWarning,
                stacklevel=2,
            )
            self.compile, self._compiled = False, None
            return self._sample(pack, obs)
        return samples, representative_index(samples), t_interface

    def _vision_start(self, *_):
        self._t_vis = time.perf_counter()

    def _vision_end(self, *_):
        self._vision_s += time.perf_counter() - self._t_vis

    def act(self, observations: list[Observation]) -> list[Decision]:
        out: list[Decision | None] = [None] * len(observations)
        given = [i for i, o in enumerate(observations) if o.instruction is not None]
        gen = [i for i, o in enumerate(observations) if o.instruction is None]
        for idx, mode in ((gen, "generated"), (given, "given")):
            if idx:
                for i, d in zip(idx, self._act(mode, [observations[i] for i in idx])):
                    out[i] = d
        return out

    def _noise(self, observations: list[Observation]) -> torch.Tensor:
        from aqf.model.policy import seeded_noise

        return seeded_noise([o.seed for o in observations], self.num_samples, self.model.cfg.head)

    @torch.no_grad()
    def _act(self, mode: str, obs: list[Observation]) -> list[Decision]:
        from aqf.model.decoding import generate_instructions

        clock = time.perf_counter
        B = len(obs)
        t: dict[str, float] = {}
        self._vision_s = 0.0
        t0 = clock()
        if mode == "generated":
            batch = self.builder.collate([self.builder.encode_prompt(o.rgb, o.task) for o in obs], "left")
            batch = {k: v.to(self.device) for k, v in batch.items()}
            t["processor"] = clock() - t0
            g = generate_instructions(
                self.model.backbone,
                self.model.processor.tokenizer,
                batch,
                max_new_tokens=self.max_new_tokens,
                do_sample=self.do_sample,
                temperature=self.temperature,
                seed=int(obs[0].seed),
                layer=self.cfg.backbone.hidden_layer,
                include_boundaries=self.cfg.backbone.include_boundaries,
                timings=t,
            )
            pack, texts, parsed, ood = g.pack, g.texts, g.instructions, g.ood
            t["lm_prefill"] = t.pop("prefill_s") - self._vision_s
            t["instruction_generation"] = t.pop("decode_s")
            t["parse_pack"] = t.pop("parse_pack_s")
            t.pop("decode_tokens", None)
        else:
            texts = [normalize(o.instruction) for o in obs]
            batch = self.builder.collate([self.builder.encode(o.rgb, o.task, o.instruction) for o in obs], "right")
            batch = {k: v.to(self.device) for k, v in batch.items()}
            t["processor"] = clock() - t0
            t1 = clock()
            pack = self.model.encode(batch)
            t["lm_prefill"] = clock() - t1 - self._vision_s
            parsed = [parse(x) for x in texts]
            ood = [p is None for p in parsed]
        t["vision_encoder"] = self._vision_s
        t1 = clock()
        samples, chosen, t["interface"] = self._sample(pack, obs)
        t["diffusion_sampling"] = clock() - t1 - t["interface"]
        samples = samples.float().cpu().numpy()
        share = {k: v / B for k, v in t.items()}
        return [
            Decision(texts[i], mode == "generated", bool(ood[i]), parsed[i], samples[i], int(chosen[i]), dict(share))
            for i in range(B)
        ]


# --------------------------------------------------------------------------- scripted reference agents
def unicycle_chunk(v: float, w_deg: float, horizon: int = DEFAULT_HORIZON, dt: float = 0.5) -> np.ndarray:
    """(H, 4) local-frame chunk of constant forward speed ``v`` (m/s) and turn rate ``w_deg`` (deg/s)."""
    w = np.deg2rad(w_deg)
    t = dt * np.arange(1, horizon + 1)
    yaw = w * t
    if abs(w) < 1e-9:
        x, y = v * t, np.zeros_like(t)
    else:
        x, y = v / w * np.sin(yaw), v / w * (1 - np.cos(yaw))
    return np.stack([x, y, np.cos(yaw), np.sin(yaw)], axis=1)


class OracleAgent:
    """Follows the oracle: its instruction and the expert's chunk (the upper reference of the runner)."""

    name = "oracle"

    def __init__(self, num_samples: int = 8, horizon: int = DEFAULT_HORIZON) -> None:
        self.num_samples, self.horizon = num_samples, horizon

    def act(self, observations: list[Observation]) -> list[Decision]:
        out = []
        for o in observations:
            lab = o.oracle
            if lab is None:  # no reachable goal: hold still
                chunk, text = np.tile([0.0, 0.0, 1.0, 0.0], (self.horizon, 1)), "stop"
            else:
                chunk, text = lab.chunk.actions.astype(np.float64), lab.text
            text = o.instruction or text
            out.append(
                Decision(
                    text,
                    o.instruction is None,
                    False,
                    parse(text),
                    np.repeat(chunk[None], self.num_samples, 0),
                    0,
                    mask=None if lab is None else lab.chunk.mask.astype(bool),
                )
            )
        return out


class ConstantAgent:
    """Always says ``instruction`` and drives ``chunk`` (by default: "turn left" on a left arc)."""

    def __init__(self, instruction: str = "turn left", chunk: np.ndarray | None = None, num_samples: int = 8) -> None:
        self.instruction = instruction
        self.chunk = unicycle_chunk(0.25, 30.0) if chunk is None else np.asarray(chunk, dtype=np.float64)
        self.num_samples = num_samples
        self.name = f"constant:{instruction}"

    def act(self, observations: list[Observation]) -> list[Decision]:
        return [
            Decision(
                o.instruction or self.instruction,
                o.instruction is None,
                parse(self.instruction) is None,
                parse(o.instruction or self.instruction),
                np.repeat(self.chunk[None], self.num_samples, 0),
                0,
            )
            for o in observations
        ]


class VisibleGoalAgent:
    """The visible-goal rule: when an instance of the task's goal category is segmented in view
    (privileged, from the oracle's segmentation), turn towards it ("move towards the {goal}", a unicycle
    arc whose turn rate closes the bearing in 2 s), and call stop once it is within ``stop_distance``
    metres; otherwise "move forward". A floor that reads the frame perfectly but plans nothing."""

    name = "visible-goal rule"

    def __init__(
        self,
        stop_distance: float = 0.9,
        straight_deg: float = 10.0,
        num_samples: int = 8,
        horizon: int = DEFAULT_HORIZON,
        dt: float = 0.5,
    ) -> None:
        self.stop_distance, self.straight_deg = float(stop_distance), float(straight_deg)
        self.num_samples, self.horizon, self.dt = num_samples, horizon, dt

    def decide(self, o: Observation) -> tuple[str, np.ndarray]:
        from aqf.data.grammar import OBJECT_NOUNS
        from aqf.data.tasks import parse_task

        category = parse_task(o.task)
        seen = [v for v in (getattr(o.oracle, "visible", None) or []) if v.category == category]
        if not seen:
            return "move forward", unicycle_chunk(0.5, 0.0, self.horizon, self.dt)
        goal = min(seen, key=lambda v: v.distance)
        if goal.distance <= self.stop_distance:
            return "stop", np.tile([0.0, 0.0, 1.0, 0.0], (self.horizon, 1))
        deg = float(np.rad2deg(goal.bearing))
        rate = 0.0 if abs(deg) <= self.straight_deg else float(np.clip(deg / 2.0, -90.0, 90.0))
        return f"move towards the {OBJECT_NOUNS[category][0]}", unicycle_chunk(0.4, rate, self.horizon, self.dt)

    def act(self, observations: list[Observation]) -> list[Decision]:
        out = []
        for o in observations:
            text, chunk = self.decide(o)
            text = o.instruction or text
            out.append(
                Decision(
                    text, o.instruction is None, False, parse(text), np.repeat(chunk[None], self.num_samples, 0), 0
                )
            )
        return out


def baseline_agents(num_samples: int = 8, horizon: int = DEFAULT_HORIZON, dt: float = 0.5) -> list:
    """The reference agents every closed-loop table shows beside the policies: the ceiling (the
    oracle), an image-blind floor (always "turn left" on a left arc) and the visible-goal rule."""
    left = ConstantAgent("turn left", unicycle_chunk(0.25, 30.0, horizon, dt), num_samples)
    left.name = "always turn left"
    return [OracleAgent(num_samples, horizon), left, VisibleGoalAgent(num_samples=num_samples, horizon=horizon, dt=dt)]
