"""``torch.compile`` for policy training, with a fallback to eager execution.

``train.policy.compile`` compiles the modules of ``train.policy.compile_parts`` that one training
step runs, in place (their ``forward`` becomes a compiled one; parameters, state-dict keys and
checkpoints are unchanged; the parts not named run eager):
the language model and the interface with dynamic shapes (a batch's sequence and instruction
lengths vary), the denoiser and the fixed-grid vision tower with static ones (their shapes are
fixed by the micro-batch and the camera). Inductor compiles each graph at its first call (1-3 min
on a 2-core CPU for the whole set; a new shape adds a graph). Where compiling fails - no C++
compiler, an operator Inductor cannot lower - a module warns once and runs eager from then on.
"""

from __future__ import annotations

import contextlib
import warnings
from collections.abc import Callable

import torch
import torch._functorch.config as functorch_config

__all__ = [
    "COMPILE_PARTS",
    "check_compile_parts",
    "compile_for_training",
    "gradients_taken_twice",
    "language_model",
    "warn_compile_failed",
]

# the modules ``compile_for_training`` can compile, by the name ``train.policy.compile_parts`` uses
COMPILE_PARTS = ("language_model", "interface", "denoiser", "vision_tower")
_PART_TITLES = {
    "language_model": "language model",
    "interface": "interface",
    "denoiser": "denoiser",
    "vision_tower": "fixed-grid vision tower",
}


def check_compile_parts(parts, where: str = "train.policy.compile_parts") -> tuple[str, ...]:
    """``parts`` as a tuple of :data:`COMPILE_PARTS` names (in that order); refuses an unknown or
    repeated name and an empty list with a message naming the setting."""
    from aqf.errors import ConfigError

    parts = list(parts)
    if not parts:
        raise ConfigError(f"{where} is empty (name at least one of {', '.join(COMPILE_PARTS)})")
    bad = [p for p in parts if p not in COMPILE_PARTS]
    if bad:
        raise ConfigError(f"{where} has unknown part '{bad[0]}' (choose from {', '.join(COMPILE_PARTS)})")
    if len(set(parts)) != len(parts):
        raise ConfigError(f"{where} names a part twice: {parts}")
    return tuple(p for p in COMPILE_PARTS if p in parts)


def gradients_taken_twice(enabled: bool) -> contextlib.AbstractContextManager:
    """A context for training compiled graphs whose loss is differentiated twice per step (a
    gradient-norm probe's ``autograd.grad(..., retain_graph=True)``, then ``backward()``). AOT
    autograd donates the saved activations' buffers to the backward by default, which makes a
    second backward of the same graph fail ("compiled with non-empty donated buffers"); inside the
    context graphs compile without donation (more memory, the same numbers). A no-op when not
    ``enabled``. Scoped: the setting is restored on exit."""
    if not enabled:
        return contextlib.nullcontext()
    return functorch_config.patch(donated_buffer=False)


def warn_compile_failed(what: str, exc: Exception, stacklevel: int = 3) -> None:
    """The one warning of a compiled path that falls back to eager (``what`` failed: why)."""
    why = f"{type(exc).__name__}: {str(exc).splitlines()[0][:160]}"
    warnings.warn(f"{what} failed ({why}); running eager", RuntimeWarning, stacklevel=stacklevel)


def compile_in_place(module: torch.nn.Module, name: str, dynamic: bool | None) -> None:
    """Replaces ``module.forward`` by a compiled one that falls back to the module's own forward
    (once and for all, with a warning) where compiling or running the compiled graph fails."""
    compiled = torch.compile(module.forward, dynamic=dynamic)

    def forward(*args, **kwargs):
        try:
            return compiled(*args, **kwargs)
        except Exception as exc:  # noqa: BLE001 - Inductor's errors surface at the first call of a shape
            warn_compile_failed(f"torch.compile of the {name}", exc)
            del module.forward  # the class's forward again
            return module.forward(*args, **kwargs)

    module.forward = forward


def language_model(backbone: torch.nn.Module) -> torch.nn.Module | None:
    """The text decoder (``language_model``) of a Qwen2.5-VL backbone, also under a PEFT wrapper;
    None for a model without one."""
    holder = next(
        (m for m in backbone.modules() if isinstance(getattr(m, "language_model", None), torch.nn.Module)), None
    )
    return None if holder is None else holder.language_model


def compile_for_training(model, parts=COMPILE_PARTS) -> tuple[list[str], Callable[[], None]]:
    """Runs exactly ``parts`` of ``model`` (a :class:`~aqf.model.modeling_vla.NavVLA`) compiled,
    in place: names of :data:`COMPILE_PARTS`, default all (the language model, interface, denoiser
    and fixed-grid vision tower; see the module docstring); the other parts run eager, whatever
    they ran before. Returns the titles of the parts compiled and a function that gives every part
    back the forward it had before the call (eager, e.g. before an evaluation, whose gradient-free
    shapes would compile graphs of their own; or a configured compile's). Fixed-grid encoders built
    before the call are compiled too."""
    parts = check_compile_parts(parts)
    saved: list[tuple[torch.nn.Module, Callable | None]] = []  # each module's instance forward before

    def add(module: torch.nn.Module, part: str, dynamic: bool) -> None:
        saved.append((module, vars(module).get("forward")))
        module.__dict__.pop("forward", None)  # the class's forward: compiled, or eager
        if part in parts:
            compile_in_place(module, _PART_TITLES[part], dynamic)

    lm = language_model(model.backbone)
    # dynamic: a batch's sequence and instruction lengths vary; static: the micro-batch and camera
    # fix the denoiser's and the tower's shapes
    if lm is not None:
        add(lm, "language_model", True)
    add(model.interface, "interface", True)
    add(model.head.denoiser, "denoiser", False)
    tower = model.shared_grid_tower
    prepare_before = None if tower is None else tower.prepare
    if tower is not None:
        for encoder in tower.encoders():  # built before this call
            add(encoder, "vision_tower", False)
        # encoders built later: compiled with the rest, or eager
        tower.prepare = (lambda encoder: add(encoder, "vision_tower", False)) if "vision_tower" in parts else None
    names = [
        _PART_TITLES[p]
        for p in parts
        if not (p == "language_model" and lm is None) and not (p == "vision_tower" and tower is None)
    ]

    def restore() -> None:
        if tower is not None:
            tower.prepare = prepare_before
        for module, before in reversed(saved):
            module.__dict__.pop("forward", None)  # the class's forward again,
            if before is not None:  # or the one it had before (e.g. a configured compile's)
                module.forward = before

    return names, restore
