"""A trained policy as an agent: :class:`PolicyAgent` maps a batch of
:class:`~aqf.model.decision.Observation` to one :class:`~aqf.model.decision.Decision` each - the
conditioning instruction (generated or given), ``N`` sampled local-frame trajectories (N, H, 4) and
the index of the representative one. The representative is the **medoid** of the samples
(:func:`aqf.model.policy.representative_index`): the sample with the smallest summed L2 distance
to all others over the steps. Unlike the mean it is an actual sample, so a left and a right mode
never average into a trajectory straight into an obstacle. The closed-loop runner, the probes and
the policy server all drive it.
"""

from __future__ import annotations

import contextlib
import time

import torch

from aqf.data.grammar import normalize, parse
from aqf.model.compiled import language_model, warn_compile_failed
from aqf.model.decision import Decision, Observation
from aqf.model.vision_runner import FixedGridVisionEncoder, vision_tower

# Inductor's C++ wrapper calls the generated kernels from C++ instead of a Python function: the
# denoiser is ~50 small kernels per call, and its sampling loop ran 1.1x faster with it (20.4 vs
# 22-25 ms for DDIM 10 x 8 samples, one thread, interleaved repeats, 2026-12-17)
COMPILE_OPTIONS = {"cpp_wrapper": True}


def _mark_instruction_length_dynamic(pack) -> None:
    """The instruction's length changes from step to step, the image's does not. Marked dynamic,
    the compiled interface traces the length as a symbol at the first call, so that no later call
    stalls on a recompilation (a static first graph recompiles at the second length seen, 0.2-2 s
    in the middle of an episode). Only the length: ``dynamic=True`` would also make every other
    size symbolic and tie equal sizes together (an instruction as long as the image recompiles).
    Lengths 0 and 1 (a garbled generation) stay static: torch specialises them anyway."""
    for t in (pack.instruction, pack.instruction_mask):
        if t.shape[1] >= 2:
            torch._dynamo.mark_dynamic(t, 1)


class PolicyAgent:
    """A trained :class:`~aqf.model.modeling_vla.NavVLA` (from :func:`aqf.model.modeling_vla.load_policy`).

    Generated mode: one prefill over the prompt batch, greedy (or sampled) decoding to E_S, parse_pack
    from the generation's own hidden states. Given mode: one teacher-forced forward over prompt +
    given instruction. Then interface -> ``num_samples`` DDIM/DDPM samples per observation, each
    observation's initial noise drawn from its own seed (so a batch's composition does not change an
    environment's samples).

    ``compile``: calls with one observation (a robot; ``aqf serve``) run the vision tower (as a
    :class:`~aqf.model.vision_runner.FixedGridVisionEncoder` per image grid), the language model
    (prefill and decode forwards, dynamic shapes: the prompt's length and the KV cache's change),
    the interface and the denoiser through ``torch.compile`` (``aqf bench inference`` measures it
    against eager; the first calls compile, results agree with eager to ~1e-5).
    Batched calls stay eager: a compiled graph would recompile for every batch size. Where
    compilation fails (e.g. no C++ compiler) the agent warns once and stays eager."""

    def __init__(
        self,
        model,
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
        self.name = name or model.cfg.interface
        self.builder = SequenceBuilder(model.processor, model.backbone_cfg)
        self.num_samples = int(num_samples)
        self.sampling_steps = sampling_steps
        self.max_new_tokens = int(max_new_tokens)
        self.do_sample = bool(do_sample)
        self.temperature = float(temperature)
        self.device = next(model.parameters()).device
        self.compile = bool(compile)
        # mark the instruction's length dynamic for the compiled interface (see
        # _mark_instruction_length_dynamic); off only to time the static graph it replaced
        self.dynamic_instruction_length = True
        self._compiled: tuple | None = None  # (interface, denoiser), built on the first single call
        # image grid -> (compiled or None after a failure, eager) fixed-grid vision encoder
        self._vision_encoders: dict[tuple[int, ...], tuple] = {}
        # off only to time the tower's own forward against the compiled fixed-grid encoder
        self.compile_vision = True
        # on only to time the decode forward of the last token that the embedding layer skips
        self.feed_last_token = False
        # off only to time the language model's eager forward on the compiled path
        self.compile_language_model = True
        # the backbone's language model (found once: the lookup walks every module) and its compiled
        # forward (None after a failure), built on the first single call
        self._language_model = language_model(model.backbone)
        self._language_model_forward: tuple | None = None
        self._vision_s = 0.0
        vis = vision_tower(model.backbone)
        if vis is not None:  # time the vision encoder inside the prefill
            vis.register_forward_pre_hook(self._vision_start)
            vis.register_forward_hook(self._vision_end)

    @classmethod
    def for_closed_loop(cls, model, settings, name: str | None = None, compile: bool = False) -> "PolicyAgent":
        """The agent with the sampling and decoding settings of ``settings`` (a
        :class:`~aqf.eval.configuration_eval.ClosedLoopConfig`, ``eval.closed_loop``)."""
        return cls(
            model,
            name,
            settings.num_samples,
            settings.sampling_steps,
            settings.max_new_tokens,
            settings.do_sample,
            settings.temperature,
            compile,
        )

    def _interface_and_sampler(self, batch: int):
        """(interface, denoiser or None) for a call of ``batch`` observations: the compiled pair for a
        single observation when ``compile`` is on, else the model's own (None: the head's denoiser)."""
        if not (self.compile and batch == 1):
            return self.model.interface, None
        if self._compiled is None:
            self._compiled = (
                # the instruction's length is marked dynamic at every call (:meth:`_sample`)
                torch.compile(self.model.interface, dynamic=None, options=COMPILE_OPTIONS),
                # (B*N, H, A) is fixed by the settings: a static graph per shape (a change of
                # num_samples adds one), never a dynamic-shape graph that would replace it
                torch.compile(self.model.head.denoiser, dynamic=False, options=COMPILE_OPTIONS),
            )
        return self._compiled

    def _image_encoder(self, grid: torch.Tensor):
        """The image encoder for a call's ``image_grid_thw`` (B, 3) (see
        :func:`aqf.model.decoding.generate_instructions`), timed as the vision encoder's stage: for a
        single observation on the compiled path the compiled fixed-grid encoder (built at the first
        call with that grid), else the model's batched fixed-grid runner where it applies, else None
        (the tower's own forward)."""
        if not (self.compile and grid.shape[0] == 1):
            shared = self.model.shared_grid_encoder(grid, self.device)
            return None if shared is None else self._timed(shared)
        if not self.compile_vision:
            return None
        key = tuple(int(v) for v in grid.reshape(-1))
        if key not in self._vision_encoders:
            visual = vision_tower(self.model.backbone)
            if visual is None:
                return None
            eager = FixedGridVisionEncoder(visual, grid)
            self._vision_encoders[key] = (torch.compile(eager, dynamic=False, options=COMPILE_OPTIONS), eager)

        def encode(pixel_values: torch.Tensor) -> torch.Tensor:
            compiled, eager = self._vision_encoders[key]
            try:
                return (eager if compiled is None else compiled)(pixel_values)
            except Exception as exc:  # noqa: BLE001 — torch.compile errors surface at the first call
                if compiled is None:
                    raise
                warn_compile_failed("torch.compile of the vision tower", exc)
                self._vision_encoders[key] = (None, eager)
                return eager(pixel_values)

        return self._timed(encode)

    @contextlib.contextmanager
    def _language_model_for(self, batch: int):
        """Within the context, a call of ``batch`` observations runs the backbone's language model
        compiled where the compiled path applies (one observation, ``compile`` and
        ``compile_language_model`` on), else as it is; its own forward is back on exit, so batched
        calls, other agents and training never see the compiled one. Dynamic shapes: the prompt
        (image, task, a given instruction) and the KV cache change length from call to call, and a
        static graph would recompile at each new length. A failed compilation warns once, and the
        agent's language model runs eager from then on."""
        lm = self._language_model
        if lm is None or not (self.compile and self.compile_language_model and batch == 1):
            yield
            return
        if self._language_model_forward is None:  # the class's forward, whatever the instance runs now
            own = type(lm).forward.__get__(lm)
            self._language_model_forward = (torch.compile(own, dynamic=True, options=COMPILE_OPTIONS),)
        if self._language_model_forward[0] is None:
            yield
            return
        eager, before = lm.forward, vars(lm).get("forward")

        def forward(*args, **kwargs):
            (current,) = self._language_model_forward
            if current is None:
                return eager(*args, **kwargs)
            try:
                return current(*args, **kwargs)
            except Exception as exc:  # noqa: BLE001 - Inductor's errors surface at the first call of a shape
                warn_compile_failed("torch.compile of the language model", exc)
                self._language_model_forward = (None,)
                return eager(*args, **kwargs)

        lm.forward = forward
        try:
            yield
        finally:
            del lm.forward  # the class's forward again, or the instance's own before the call
            if before is not None:
                lm.forward = before

    def _timed(self, encoder):
        """``encoder`` with its wall time added to the vision encoder's stage."""

        def timed(pixel_values: torch.Tensor) -> torch.Tensor:
            t0 = time.perf_counter()
            try:
                return encoder(pixel_values)
            finally:
                self._vision_s += time.perf_counter() - t0

        return timed

    def _sample(self, pack, obs: list[Observation]):
        """(trajectories (B, N, H, 4) in metres, medoid indices (B,), interface seconds), on the
        compiled path when it applies; a compilation failure falls back to eager once and for all."""
        from aqf.model.policy import representative_index

        clock = time.perf_counter
        interface, denoiser = self._interface_and_sampler(len(obs))
        if denoiser is not None and self.dynamic_instruction_length:
            _mark_instruction_length_dynamic(pack)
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
            warn_compile_failed("torch.compile", exc)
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
            with self._language_model_for(B):
                g = generate_instructions(
                    self.model.backbone,
                    self.model.processor.tokenizer,
                    batch,
                    max_new_tokens=self.max_new_tokens,
                    do_sample=self.do_sample,
                    temperature=self.temperature,
                    seed=int(obs[0].seed),
                    layer=self.model.backbone_cfg.hidden_layer,
                    image_layer=self.model.backbone_cfg.image_latent_layer,
                    include_boundaries=self.model.backbone_cfg.include_boundaries,
                    timings=t,
                    image_encoder=self._image_encoder(batch["image_grid_thw"]),
                    feed_last_token=self.feed_last_token,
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
            with self._language_model_for(B):
                pack = self.model.encode(batch, self._image_encoder(batch["image_grid_thw"]))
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
