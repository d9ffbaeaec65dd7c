"""``torch.compile`` for policy training, with a fallback to eager execution.

``train.policy.compile`` compiles the modules that one training step runs in place (their
``forward`` becomes a compiled one; parameters, state-dict keys and checkpoints are unchanged):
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

__all__ = ["compile_for_training", "gradients_taken_twice", "warn_compile_failed"]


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


def compile_for_training(model) -> tuple[list[str], Callable[[], None]]:
    """Compiles ``model``'s (a :class:`~aqf.model.modeling_vla.NavVLA`) language model, interface,
    denoiser and fixed-grid vision tower in place (see the module docstring). Returns the names of
    the parts compiled and a function that gives them back the forward they had before the call
    (eager, e.g. before an evaluation, whose gradient-free shapes would compile graphs of their
    own). Fixed-grid encoders built before the call are compiled too."""
    saved: list[tuple[torch.nn.Module, Callable | None]] = []  # each module's instance forward before
    names: list[str] = []

    def add(module: torch.nn.Module, name: str, dynamic: bool) -> None:
        saved.append((module, vars(module).get("forward")))
        compile_in_place(module, name, dynamic)

    holder = next(
        (m for m in model.backbone.modules() if isinstance(getattr(m, "language_model", None), torch.nn.Module)), None
    )
    if holder is not None:
        add(holder.language_model, "language model", True)
        names.append("language model")
    add(model.interface, "interface", True)
    add(model.head.denoiser, "denoiser", False)
    names += ["interface", "denoiser"]
    tower = model.shared_grid_tower
    prepare_before = None if tower is None else tower.prepare
    if tower is not None:
        for encoder in tower.encoders():  # built before this call
            add(encoder, "fixed-grid vision tower", False)
        tower.prepare = lambda encoder: add(encoder, "fixed-grid vision tower", False)  # built later
        names.append("fixed-grid vision tower")

    def restore() -> None:
        if tower is not None:
            tower.prepare = prepare_before
        for module, before in reversed(saved):
            module.__dict__.pop("forward", None)  # the class's forward again,
            if before is not None:  # or the one it had before (e.g. a configured compile's)
                module.forward = before

    return names, restore
