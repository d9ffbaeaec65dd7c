"""The navigation VLA: backbone -> parse_pack -> action-facing interface -> diffusion policy head,
trained with the paper's joint objective (§3.4, Supplement A.5):

    L = L_action                           if r = 0   (the language loss is not computed)
        L_lang                             if r = 1   (the action branch is not run)
        (1 - r) L_action + r L_lang        otherwise

``L_lang`` is :func:`~aqf.model.losses.language_loss` with the format and margin terms of
``lang_weights``; ``L_action`` the head's masked denoising loss (plus ``progress_weight`` times the
progress loss). ``r_loss_weight`` and ``lang_weights`` are plain attributes that the training
callbacks set at every step. Gradient routing (:mod:`aqf.model.routing`) is applied through the
parse_pack detach flags and parameter freezing.

Diffusion noise is drawn per sample from a generator seeded by (``seed``, ``noise_step``,
sample id), so a batch split across processes or resumed mid-run sees the same noise.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from aqf.errors import AQFError
from aqf.model.backbone import Backbone
from aqf.model.configuration_backbone import BackboneConfig
from aqf.model.configuration_vla import PolicyConfig
from aqf.model.interfaces import InterfaceOutput, build_interface
from aqf.model.losses import LanguageLoss, LanguageLossWeights, language_loss
from aqf.model.parse_pack import ParsePack, build_parse_pack, merged_image_grid
from aqf.model.policy import ActionNormalizer, DiffusionPolicyHead, HeadLoss
from aqf.model.routing import PARAMETER_GROUPS, GradientRouting, backbone_group, freeze_for_routing
from aqf.model.tokenizer import token_ids

BACKBONE_INPUTS = ("input_ids", "attention_mask", "pixel_values", "image_grid_thw", "mm_token_type_ids")


@dataclass
class VLAOutput:
    """``loss``: the objective; ``action_loss``: L_action with its graph (None when r = 1), for
    gradient probes; ``lang`` / ``head``: the parts (None when not computed)."""

    loss: torch.Tensor
    r: float
    action_loss: torch.Tensor | None = None
    lang: LanguageLoss | None = None
    head: HeadLoss | None = None
    pack: ParsePack | None = None
    interface: InterfaceOutput | None = None

    def metrics(self) -> dict[str, float]:
        m = {"loss/total": float(self.loss.detach())}
        if self.head is not None:
            m["loss/action"] = float(self.head.action)
            if self.head.progress is not None:
                m["loss/progress"] = float(self.head.progress)
                m["loss/action_with_progress"] = float(self.action_loss.detach())
        if self.lang is not None:
            m.update(
                {
                    "loss/lang": float(self.lang.total.detach()),
                    "loss/lang_token": float(self.lang.token),
                    "loss/lang_format": float(self.lang.format),
                    "loss/lang_margin": float(self.lang.margin),
                }
            )
        return m


def sample_noise_seed(seed: int, step: int, sample_id: int) -> int:
    return int(np.random.SeedSequence([int(seed), int(step), int(sample_id)]).generate_state(1)[0])


def check_hidden_layer(layer: int, num_layers: int, name: str = "backbone.hidden_layer") -> None:
    """``backbone.hidden_layer`` (or ``name``) indexes the ``num_layers + 1`` hidden states
    (embeddings first)."""
    if not -(num_layers + 1) <= layer <= num_layers:
        raise AQFError(
            f"{name} = {layer} does not exist: this backbone has {num_layers} layers, so "
            f"it must be in {-(num_layers + 1)}..{num_layers} (0 = the embeddings, -1 = the last layer)"
        )


def image_latent_states(hidden_states, backbone_cfg):
    """The hidden states whose image positions hold the image latent when
    ``backbone.image_latent_layer`` names another layer than ``hidden_layer``, else None (the
    latent comes from the instruction side's layer)."""
    layer = backbone_cfg.image_latent_layer
    if layer is None:
        return None
    n = len(hidden_states) - 1
    if hidden_state_index(layer, n) == hidden_state_index(backbone_cfg.hidden_layer, n):
        return None
    return hidden_states[layer]


def hidden_state_index(layer: int, num_layers: int) -> int:
    """``backbone.hidden_layer`` (negative from the end) as an index 0..num_layers of the hidden
    states (0 = the embeddings); refuses a layer the backbone does not have."""
    check_hidden_layer(layer, num_layers)
    return layer % (num_layers + 1)


def _hub_snapshot(repo_id: str) -> Path:
    """The local folder of a Hub model repository (from the cache when offline)."""
    from huggingface_hub import snapshot_download
    from huggingface_hub.errors import HFValidationError, LocalEntryNotFoundError

    try:
        return Path(snapshot_download(repo_id, repo_type="model"))
    except HFValidationError:
        raise AQFError(f"'{repo_id}' is neither a policy folder nor a Hub repository id") from None
    except LocalEntryNotFoundError:
        raise AQFError(
            f"'{repo_id}' is not a local folder and is not in the Hub cache, and the Hub is offline "
            "(HF_HUB_OFFLINE=1, the default of the aqf commands); download it first or pass a folder"
        ) from None
    except OSError as exc:
        raise AQFError(f"'{repo_id}' could not be fetched from the Hub: {exc}") from None


class NavVLA(nn.Module):
    """Backbone + interface + policy head (see the module docstring).

    Args:
        backbone: the (VL-pretrained) Qwen2.5-VL with its processor.
        cfg: the action side (interface and head).
        routing: a :class:`GradientRouting` or its name.
        backbone_cfg: sequence/parse settings (hidden layer, boundary inclusion).
    """

    def __init__(
        self,
        backbone: Backbone,
        cfg: PolicyConfig,
        routing: GradientRouting | str = "full_update",
        backbone_cfg: BackboneConfig | None = None,
        seed: int = 0,
    ) -> None:
        super().__init__()
        self.cfg = cfg
        self.backbone_cfg = backbone_cfg or BackboneConfig()
        self.backbone = backbone.model
        self.processor = backbone.processor
        self.ids = token_ids(backbone.processor.tokenizer)
        self.routing = routing if isinstance(routing, GradientRouting) else GradientRouting.from_name(routing)
        c = self.backbone.config
        check_hidden_layer(self.backbone_cfg.hidden_layer, int(c.text_config.num_hidden_layers))
        if self.backbone_cfg.image_latent_layer is not None:
            check_hidden_layer(
                self.backbone_cfg.image_latent_layer,
                int(c.text_config.num_hidden_layers),
                "backbone.image_latent_layer",
            )
        d_text = int(c.text_config.hidden_size)
        icfg = cfg.interface_config
        d_image = d_text if icfg.visual_source == "image_latent" else int(c.vision_config.out_hidden_size)
        self.interface = build_interface(icfg, d_image, d_text)
        self.head = DiffusionPolicyHead(cfg.head, icfg.d_model)
        self.normalizer = ActionNormalizer(cfg.head.position_scale)
        freeze_for_routing(self.backbone, self.routing)
        from aqf.model.vision_runner import SharedGridTower, vision_tower

        # the tower's batched fixed-grid runner (backbone.vision_runner); not a module: its
        # parameters are the backbone's
        visual = vision_tower(self.backbone)
        self.shared_grid_tower = None if visual is None else SharedGridTower(visual)
        self.seed = int(seed)
        self.noise_step = 0  # set by the training loop each step
        self.r_loss_weight = 0.5  # set by the schedule callback each step
        self.lang_weights = LanguageLossWeights()
        self.meta: dict | None = None  # a loaded policy's aqf_policy.json (load_policy sets it)

    def save_pretrained(self, save_directory: str | Path, config: Any, step: int | None = None) -> Path:
        """Writes the policy folder (backbone, interface + head weights, metadata and a model card);
        ``config`` is the run's AQFConfig, of which the model sections and the provenance are kept
        (:mod:`aqf.model.checkpoint`). :meth:`from_pretrained` reads it back."""
        from aqf.model.checkpoint import save_policy

        return save_policy(self, save_directory, config, step=step)

    @classmethod
    def from_pretrained(
        cls, path_or_repo_id: str | Path, device: str = "cpu", overrides: list[str] | None = None
    ) -> "NavVLA":
        """A saved policy, in eval mode: a local folder, or a Hub repository id (downloaded with
        huggingface_hub; offline, only a copy already in the local cache is found). Its metadata
        (model config sections, provenance) is ``model.meta``. ``overrides`` change inference-only
        settings (see :func:`load_policy`)."""

        path = Path(path_or_repo_id)
        if not path.exists():
            path = _hub_snapshot(str(path_or_repo_id))
        return load_policy(path, device=device, overrides=overrides).model

    @classmethod
    def from_config(
        cls,
        policy: PolicyConfig,
        backbone: BackboneConfig,
        routing: GradientRouting | str = "full_update",
        seed: int = 0,
        device: str = "cpu",
    ) -> "NavVLA":
        """A new policy from its config sections: the backbone ``backbone.source`` names (built or
        loaded), a freshly initialised interface and head (seeded by ``seed``), and ``routing``."""
        from aqf.model.backbone import backbone_from_config

        bb = backbone_from_config(backbone, seed=seed, device=device)
        torch.manual_seed(seed)
        return cls(bb, policy, routing, backbone, seed=seed).to(device)

    # ------------------------------------------------------------------ parts
    def parameter_groups(self) -> dict[str, list[tuple[str, nn.Parameter]]]:
        """Parameters by group: vision_encoder, language_backbone, interface, head."""
        groups: dict[str, list] = {g: [] for g in PARAMETER_GROUPS}
        for n, p in self.backbone.named_parameters():
            groups[backbone_group(n)].append((f"backbone.{n}", p))
        groups["interface"] = [(f"interface.{n}", p) for n, p in self.interface.named_parameters()]
        groups["head"] = [(f"head.{n}", p) for n, p in self.head.named_parameters()]
        return groups

    def backbone_parameters(self) -> list[nn.Parameter]:
        return [p for p in self.backbone.parameters() if p.requires_grad]

    def image_grid(self, image_grid_thw: torch.Tensor | None) -> torch.Tensor | None:
        """(B, 2) merged visual-token grid (rows, columns) per frame from the processor's
        ``image_grid_thw`` (B, 3); None passes through."""
        if image_grid_thw is None:
            return None
        return merged_image_grid(image_grid_thw, int(self.backbone.config.vision_config.spatial_merge_size))

    def parse(
        self,
        input_ids: torch.Tensor,
        backbone_out,
        attention_mask: torch.Tensor | None,
        image_grid_thw: torch.Tensor | None = None,
    ) -> ParsePack:
        """parse_pack of a teacher-forced forward, with the routing's detach flags (and the frames'
        token grids when ``image_grid_thw`` is given)."""
        return build_parse_pack(
            input_ids,
            backbone_out.hidden_states[self.backbone_cfg.hidden_layer],
            list(backbone_out.image_outputs.pooler_output),
            self.ids,
            attention_mask=attention_mask,
            include_boundaries=self.backbone_cfg.include_boundaries,
            detach=self.routing.detach,
            image_grid=self.image_grid(image_grid_thw),
            image_hidden=image_latent_states(backbone_out.hidden_states, self.backbone_cfg),
        )

    def shared_grid_encoder(self, image_grid_thw: torch.Tensor, device: torch.device | str):
        """The batched fixed-grid runner of the vision tower for a batch's ``image_grid_thw``
        (B, 3): a callable ``pixel_values -> merged tokens (N, D)`` where ``backbone.vision_runner``
        picks it (``auto``: on a CPU) and the frames share one grid, else None (the tower's own
        forward; the same tokens to float rounding)."""
        runner = self.backbone_cfg.vision_runner
        if runner == "auto":
            runner = "tower" if torch.device(device).type == "cuda" else "fixed_grid"
        if runner != "fixed_grid" or self.shared_grid_tower is None:
            return None
        return self.shared_grid_tower.encoder_for(image_grid_thw)

    def visual_inputs(self, pixel_values: torch.Tensor, image_grid_thw: torch.Tensor, image_encoder=None) -> dict:
        """The backbone's visual arguments for a batch: ``mm_encoder_outputs`` holding the tokens
        of ``image_encoder`` (default: :meth:`shared_grid_encoder`) where there is one, else
        ``pixel_values`` for the tower's own forward."""
        encoder = image_encoder or self.shared_grid_encoder(image_grid_thw, pixel_values.device)
        if encoder is None:
            return {"pixel_values": pixel_values}
        from aqf.model.vision_runner import encoder_outputs

        merge = int(self.backbone.config.vision_config.spatial_merge_size)
        return {"mm_encoder_outputs": encoder_outputs(encoder(pixel_values), image_grid_thw, merge)}

    @torch.no_grad()
    def encode(self, batch: dict[str, torch.Tensor], image_encoder=None) -> ParsePack:
        """parse_pack of a collated batch whose sequences already hold their instruction (teacher
        forcing: a labeled or given instruction), without the language-model head
        (``image_encoder``: see :meth:`visual_inputs`)."""
        out = self.backbone(
            **{k: batch[k] for k in BACKBONE_INPUTS if k != "pixel_values"},
            **self.visual_inputs(batch["pixel_values"], batch["image_grid_thw"], image_encoder),
            output_hidden_states=True,
            logits_to_keep=1,
        )
        return self.parse(batch["input_ids"], out, batch["attention_mask"], batch.get("image_grid_thw"))

    def noise_for(self, sample_ids: torch.Tensor | None, batch: int, device) -> tuple[torch.Tensor, torch.Tensor]:
        """Per-sample diffusion noise (B * K, H, A) and steps (B * K,), K = ``head.noise_draws``
        consecutive draws per sample (see the module docstring)."""
        if sample_ids is None:
            sample_ids = torch.arange(batch)
        noise, steps = [], []
        for sid in sample_ids.tolist():
            g = torch.Generator().manual_seed(sample_noise_seed(self.seed, self.noise_step, sid))
            n, t = self.head.draw_noise(self.cfg.head.noise_draws, g)
            noise.append(n)
            steps.append(t)
        return torch.cat(noise).to(device), torch.cat(steps).to(device)

    def compute_language_loss(self, logits: torch.Tensor, labels: torch.Tensor) -> LanguageLoss:
        return language_loss(
            logits, labels, self.ids.instr_start, self.ids.instr_end, self.lang_weights, reduction="sample"
        )

    def action_branch(
        self,
        pack: ParsePack,
        actions: torch.Tensor,
        action_mask: torch.Tensor,
        progress: torch.Tensor | None,
        sample_ids: torch.Tensor | None,
    ) -> tuple[HeadLoss, InterfaceOutput]:
        """Interface -> head loss. ``actions`` (B, H, 4) in metres, ``action_mask`` (B, H)."""
        iface = self.interface(pack)
        noise, steps = self.noise_for(sample_ids, actions.shape[0], actions.device)
        k = self.cfg.head.noise_draws
        rep = (lambda x: x.repeat_interleave(k, 0)) if k > 1 else (lambda x: x)  # K draws per sample
        head = self.head.loss(
            rep(iface.z),
            rep(self.normalizer.normalize(actions)),
            rep(action_mask.bool()),
            None if progress is None else rep(progress),
            noise=noise,
            timesteps=steps,
        )
        return head, iface

    # ------------------------------------------------------------------ training
    def forward(
        self,
        input_ids,
        attention_mask,
        pixel_values,
        image_grid_thw,
        mm_token_type_ids,
        labels=None,
        actions=None,
        action_mask=None,
        progress=None,
        sample_ids=None,
    ) -> VLAOutput:
        r = float(self.r_loss_weight)
        if not 0.0 <= r <= 1.0:
            raise AQFError(f"r_loss_weight must be in [0, 1], got {r}")
        need_action, need_lang = r < 1.0, r > 0.0
        if need_lang and labels is None:
            raise AQFError("r_loss_weight > 0 needs language labels")
        if need_action and (actions is None or action_mask is None):
            raise AQFError("r_loss_weight < 1 needs actions and action_mask")
        out = self.backbone(
            input_ids=input_ids,
            attention_mask=attention_mask,
            **self.visual_inputs(pixel_values, image_grid_thw),
            image_grid_thw=image_grid_thw,
            mm_token_type_ids=mm_token_type_ids,
            output_hidden_states=need_action,
            logits_to_keep=0 if need_lang else 1,
        )
        lang = self.compute_language_loss(out.logits, labels) if need_lang else None
        head = iface = pack = None
        if need_action:
            pack = self.parse(input_ids, out, attention_mask, image_grid_thw)
            head, iface = self.action_branch(pack, actions, action_mask, progress, sample_ids)
        if r == 0.0:
            loss = head.total
        elif r == 1.0:
            loss = lang.total
        else:
            loss = (1.0 - r) * head.total + r * lang.total
        return VLAOutput(loss, r, head.total if head is not None else None, lang, head, pack, iface)

    # ------------------------------------------------------------------ inference
    @torch.no_grad()
    def sample_actions(
        self,
        pack: ParsePack,
        num_samples: int | None = None,
        generator: torch.Generator | None = None,
        steps: int | None = None,
        noise: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """(B, N, H, 4) trajectories in metres (local frame) for a parse_pack (``noise``: the
        optional initial noise, see :meth:`DiffusionPolicyHead.sample`)."""
        z = self.interface(pack).z
        return self.sample_from_latent(z, num_samples, generator, steps, noise)

    @torch.no_grad()
    def sample_from_latent(
        self,
        z: torch.Tensor,
        num_samples: int | None = None,
        generator: torch.Generator | None = None,
        steps: int | None = None,
        noise: torch.Tensor | None = None,
        denoiser=None,
    ) -> torch.Tensor:
        """(B, N, H, 4) trajectories in metres from interface latents ``z`` (B, d_model); ``denoiser``
        optionally replaces the head's (see :meth:`DiffusionPolicyHead.sample`)."""
        return self.normalizer.unnormalize(self.head.sample(z, num_samples, generator, steps, noise, denoiser))


@dataclass
class LoadedPolicy:
    """A policy read from its folder: the model (eval mode) and its metadata (``aqf_policy.json``,
    format 2: ``model`` config sections and ``provenance``; see :mod:`aqf.model.checkpoint`)."""

    model: NavVLA
    meta: dict


def load_policy(
    path: str | Path, device: str = "cpu", expect_interface: str | None = None, overrides: list[str] | None = None
) -> LoadedPolicy:
    """A trained policy, ready for evaluation: ``load_policy("runs/x/policy").model``.

    ``expect_interface`` refuses a checkpoint of the other interface; ``overrides`` (dotted
    ``key=value``) change inference-only settings such as ``policy.head.inference_steps``."""
    from aqf.config import AQFConfig
    from aqf.model.backbone import load_backbone
    from aqf.model.checkpoint import load_action_weights, model_config_tree, read_policy_meta
    from aqf.typed_config import apply_overrides, from_dict

    meta = read_policy_meta(path)
    if expect_interface is not None and meta["interface"] != expect_interface:
        raise AQFError(f"policy '{path}' is a {meta['interface']} checkpoint, not {expect_interface}")
    cfg = from_dict(AQFConfig, apply_overrides(model_config_tree(meta), overrides))
    if cfg.policy.interface != meta["interface"]:
        raise AQFError(
            f"policy '{path}': an override changed the interface ({meta['interface']} -> "
            f"{cfg.policy.interface}); the weights belong to {meta['interface']}"
        )
    bb = load_backbone(Path(path) / "backbone", cfg.backbone, device)
    model = NavVLA(bb, cfg.policy, meta["routing"], cfg.backbone, seed=cfg.seed)
    load_action_weights(model, path)
    model.to(device).eval()
    model.meta = meta
    return LoadedPolicy(model, meta)
