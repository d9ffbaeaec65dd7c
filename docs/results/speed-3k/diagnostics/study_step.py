"""The study preset's AQF training step as ``aqf train policy`` compiles it (language model + tower),
routing ``action_update_blocked``, for the diagnostics here. Random backbone weights of the tiny
shape the study shares: timing does not depend on them."""
import numpy as np
import torch

from aqf.config import load_config
from aqf.model.compiled import compile_for_training
from aqf.model.modeling_vla import NavVLA
from aqf.model.sequence import SequenceBuilder
from aqf.train.hf import adamw


def study_step(lr: float = 2e-4):
    """(cfg, model, builder, step) where ``step(batch)`` runs zero_grad, forward, backward, clipping
    and AdamW as the Trainer does."""
    cfg = load_config("study")
    torch.manual_seed(0)
    model = NavVLA.from_config(cfg.policy, cfg.backbone, "action_update_blocked", 0, "cpu")
    builder = SequenceBuilder(model.processor, cfg.backbone)
    model.train()
    model.r_loss_weight = 0.5
    compile_for_training(model, ["language_model", "vision_tower"])
    params = [p for p in model.parameters() if p.requires_grad]
    opt = adamw(params, lr=lr)

    def step(batch) -> None:
        model.zero_grad()
        model(**batch).loss.backward()
        torch.nn.utils.clip_grad_norm_(params, 0.5)
        opt.step()

    return cfg, model, builder, step


def real_batches(cfg, builder, n: int, data: str = "runs/study/data/train", seed: int = 0) -> list[dict]:
    """``n`` collated 16-row batches of random rows of the study's training split."""
    from aqf.data.provenance import load_labeled_dataset
    from aqf.model.policy_data import PolicyCollator, PolicyDataset

    table, _ = load_labeled_dataset(data, cfg.data)
    ds, col = PolicyDataset(table, builder), PolicyCollator(builder)
    rng = np.random.default_rng(seed)
    return [col([ds[int(i)] for i in rng.choice(len(table), 16, replace=False)]) for _ in range(n)]
