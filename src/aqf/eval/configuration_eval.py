"""Config of the evaluation stage (``aqf.eval``): closed-loop runs and fixed-instruction probes."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal

from aqf.errors import require as _check

INSTRUCTION_MODES = ("generated", "given")


@dataclass
class ClosedLoopConfig:
    """Closed-loop ObjectNav runs (paper §4.2).

    Per control step the policy sees one frame, produces an instruction (``generated``) or gets the
    oracle's (``given``), samples ``num_samples`` trajectories, the medoid is chosen and the
    controller executes its first ``execute_steps`` waypoints (``waypoint_dt`` each) before the next
    observation. An episode ends when the agent calls stop — the conditioning instruction's longest
    parsing prefix is ``stop``, or (``stop_on_still``) the chosen trajectory moves less than the
    labeler's stop threshold — or after ``max_control_steps`` control steps or ``max_episode_s``
    simulated seconds. ``score`` labels every state with the oracle (the reference of the direction
    metrics, and the given instruction); off, a generated-mode run skips it and measures what a
    deployed robot runs (its steps then have no reference directions). ``baselines`` also runs the
    oracle, an always-"turn left" agent and the visible-goal rule on the same episodes, so every
    table shows its floor and ceiling.
    """

    scenarios: list[str] = field(
        default_factory=lambda: ["fridge_far_target", "door_obstacle", "chair_turn_around", "table_sharp_turn"]
    )
    episodes: int = 32  # per scenario
    domain: str = "shifted"
    instructions: Literal["generated", "given"] = "generated"
    episode_seed: int = 500  # generator seed of the evaluation episodes (apart from training's)
    envs: int = 8  # environments stepped together (one batched policy call)
    execute_steps: int = 4  # waypoints executed per control step (2 s at waypoint_dt 0.5 s)
    max_control_steps: int = 40
    max_episode_s: float = 120.0
    stop_on_still: bool = True
    score: bool = True
    baselines: bool = True
    num_samples: int = 8
    sampling_steps: int | None = None  # None: policy.head.inference_steps
    max_new_tokens: int = 24
    do_sample: bool = False  # greedy instruction decoding by default
    temperature: float = 1.0
    gif_episodes: int = 1  # rollout GIFs per scenario (the first episodes)
    overlay_steps: int = 3  # trajectory-overlay figures per scenario (steps of the first episode)

    def __post_init__(self) -> None:
        _check(len(self.scenarios) >= 1, "eval.closed_loop.scenarios must name at least one scenario")
        from aqf.sim.domains import DOMAIN_NAMES

        _check(
            self.domain in DOMAIN_NAMES,
            f"eval.closed_loop.domain must be one of {', '.join(DOMAIN_NAMES)}, got '{self.domain}'",
        )
        _check(self.episodes >= 1, f"eval.closed_loop.episodes must be >= 1, got {self.episodes}")
        _check(
            self.instructions in INSTRUCTION_MODES,
            f"eval.closed_loop.instructions must be generated or given, got {self.instructions!r}",
        )
        _check(
            self.score or self.instructions == "generated",
            "eval.closed_loop.score=false needs instructions=generated (the given instruction is the oracle's)",
        )
        _check(self.envs >= 1, f"eval.closed_loop.envs must be >= 1, got {self.envs}")
        _check(self.execute_steps >= 1, f"eval.closed_loop.execute_steps must be >= 1, got {self.execute_steps}")
        _check(
            self.max_control_steps >= 1,
            f"eval.closed_loop.max_control_steps must be >= 1, got {self.max_control_steps}",
        )
        _check(self.max_episode_s > 0, f"eval.closed_loop.max_episode_s must be > 0, got {self.max_episode_s}")
        _check(self.num_samples >= 1, f"eval.closed_loop.num_samples must be >= 1, got {self.num_samples}")
        _check(
            self.sampling_steps is None or self.sampling_steps >= 1,
            f"eval.closed_loop.sampling_steps must be >= 1 or null, got {self.sampling_steps}",
        )
        _check(self.max_new_tokens >= 2, f"eval.closed_loop.max_new_tokens must be >= 2, got {self.max_new_tokens}")
        _check(self.temperature > 0, f"eval.closed_loop.temperature must be > 0, got {self.temperature}")
        _check(
            self.gif_episodes >= 0 and self.overlay_steps >= 0,
            "eval.closed_loop.gif_episodes and overlay_steps must be >= 0",
        )


@dataclass
class ProbeConfig:
    """Fixed-instruction probes (paper §4.3, Supplement B.1): every (scene, view, instruction) pair
    is sampled ``num_samples`` times."""

    families: list[str] = field(
        default_factory=lambda: ["directional_control", "object_grounding", "motion_templates", "object_located"]
    )
    domains: list[str] = field(default_factory=lambda: ["train", "shifted"])
    scene_seeds: list[int] = field(default_factory=lambda: [0, 1])
    views: int = 4  # start poses per probe scene
    num_samples: int = 8
    sampling_steps: int | None = None
    min_forward_m: float = 0.5  # motion templates: a forward traversal advances at least this
    ray_length_m: float = 12.0  # object grounding: how far a trajectory's heading is extended
    overlays: int = 2  # overlay figures per family

    def __post_init__(self) -> None:
        _check(len(self.families) >= 1, "eval.probes.families must name at least one family")
        _check(len(self.domains) >= 1, "eval.probes.domains must name at least one domain")
        from aqf.sim.domains import DOMAIN_NAMES

        bad = [d for d in self.domains if d not in DOMAIN_NAMES]
        _check(not bad, f"eval.probes.domains: unknown domain(s) {bad} (choose from {', '.join(DOMAIN_NAMES)})")
        _check(len(self.scene_seeds) >= 1, "eval.probes.scene_seeds must hold at least one seed")
        _check(self.views >= 1, f"eval.probes.views must be >= 1, got {self.views}")
        _check(self.num_samples >= 1, f"eval.probes.num_samples must be >= 1, got {self.num_samples}")
        _check(self.min_forward_m >= 0 and self.ray_length_m > 0, "eval.probes.min_forward_m >= 0 and ray_length_m > 0")


@dataclass
class EvalConfig:
    closed_loop: ClosedLoopConfig = field(default_factory=ClosedLoopConfig)
    probes: ProbeConfig = field(default_factory=ProbeConfig)
    bootstrap: int = 2000  # bootstrap resamples of interval estimates of means

    def __post_init__(self) -> None:
        _check(self.bootstrap >= 100, f"eval.bootstrap must be >= 100, got {self.bootstrap}")
