"""Small configs shared by the tests: a 56x56 camera and an action side whose step takes a fraction of a second."""

SMALL_DATA = ["sim.camera.width=56", "sim.camera.height=56", "data.dataset.episodes_per_shard=2"]
# A backbone test's VL phase: no phase 1 (the tiny preset's 600 vision steps take minutes) and the
# tower trained from its random init at batch 8 (the preset itself freezes a phase-1 tower at batch 32).
VL_FROM_SCRATCH = ["train.vision.steps=0", "train.backbone.vision_lr_scale=0.1", "train.backbone.batch_size=8"]
# A small action side so that a step takes a fraction of a second.
SMALL_MODEL = [
    "policy.direct_fusion.d_model=32",
    "policy.direct_fusion.num_heads=2",
    "policy.direct_fusion.num_layers=1",
    "policy.action_qformer.d_model=32",
    "policy.action_qformer.num_heads=2",
    "policy.action_qformer.num_queries=4",
    "policy.action_qformer.num_layers=2",
    "policy.head.cond_dim=32",
    "policy.head.down_dims=[16,32]",
    "policy.head.step_embed_dim=16",
    "policy.head.train_timesteps=20",
    "policy.head.inference_steps=3",
    "policy.head.num_samples=3",
    "backbone.max_pixels=3136",
    "sim.camera.width=56",
    "sim.camera.height=56",
    "train.policy.batch_setup.direct_fusion=[2,2]",
    "train.policy.batch_setup.action_qformer=[2,2]",
    "train.policy.logging_steps=1",
    "train.policy.save_steps=3",
    "train.policy.eval_rows=4",
    "train.policy.grad_norm_every=2",
    "train.policy.warmup_ratio=0.0",
]


def save_small_policy(out, extra: list[str]):
    """An untrained small Action QFormer policy (SMALL_MODEL + ``extra``) saved at ``out``."""
    from aqf.config import load_config
    from aqf.model.checkpoint import save_policy
    from aqf.model.modeling_vla import NavVLA

    cfg = load_config("tiny", SMALL_MODEL + list(extra))
    save_policy(
        NavVLA.from_config(cfg.policy, cfg.backbone, cfg.train.policy.routing, cfg.seed).eval(), out, cfg, step=0
    )
    return out


SERVE_FAST = ["eval.closed_loop.max_new_tokens=5", "eval.closed_loop.num_samples=3"]


def small_policy_service(tmp_dir):
    """A small saved policy (``tmp_dir/run/policy``) and the server-side service loaded from it."""
    from aqf.eval.evaluate import load_for_eval
    from aqf.serve.service import PolicyService

    checkpoint = save_small_policy(tmp_dir / "run" / "policy", [])
    lp, cfg = load_for_eval(str(checkpoint), None, SERVE_FAST)
    return checkpoint, PolicyService(lp, cfg.eval.closed_loop, cfg.sim, str(checkpoint))
