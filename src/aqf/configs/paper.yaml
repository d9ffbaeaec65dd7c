# Paper scale (GPU): Qwen2.5-VL-3B from a local folder, bf16, 6000 steps, max_pixels 200,000,
# batch 16 x 4 (direct fusion) / 8 x 8 (Action QFormer) (paper Supplement A.6). The simulator is the
# same as in `tiny`.
seed: 0
sim:
  camera:
    width: 224
    height: 224
  episode:
    max_steps: 500
backbone:
  # A local Qwen2.5-VL-3B-Instruct checkpoint (nothing is downloaded); override with --backbone PATH.
  source: checkpoints/Qwen2.5-VL-3B-Instruct
  max_pixels: 200000
  dtype: bfloat16
  attn_implementation: auto      # FlashAttention-2 when installed, else SDPA
policy:
  interface: action_qformer
  direct_fusion:
    d_model: 1024
    num_layers: 2
    num_heads: 16
  action_qformer:
    d_model: 1024
    num_queries: 16
    num_layers: 4
    num_heads: 16
  head:
    cond_dim: 512
    down_dims: [256, 512, 1024]
    sampler: ddim
    inference_steps: 10
    num_samples: 8
train:
  policy:
    steps: 6000
    lr: 2.0e-4
    lr_scheduler: cosine
    warmup_ratio: 0.05
    max_grad_norm: 0.5
    batch_setup:
      direct_fusion: [16, 4]
      action_qformer: [8, 8]
    routing: full_update
    logging_steps: 10
    save_steps: 500
    grad_norm_every: 50
    # The main instruction-training configuration (same schedules as `tiny`; the paper does not
    # publish its values).
    schedules:
      r_loss_weight: {kind: cosine, start: 0.8, end: 0.2}
      format_weight: {kind: linear, start: 0.5, end: 0.1}
      start_weight: {kind: linear, start: 2.0, end: 1.0}
      end_weight: {kind: constant, start: 1.0}
      margin_weight: {kind: linear, start: 0.2, end: 0.05}
      margin: {kind: linear, start: 1.0, end: 2.0}
# The study at paper scale (GPU): the local 3B backbone is used as it is (no in-project VL
# pretraining), 6000-step policies (train.policy.steps), 32 episodes per scenario, 3 seeds.
reproduce:
  train_episodes: 2000
  val_episodes: 100
  shifted_episodes: 300
  backbone_steps: 0
  checkpoints: 6
  seeds: 3
  notes:
    - "paper is the GPU scale: the local Qwen2.5-VL-3B backbone, 6000 policy steps per run, 32 closed-loop episodes per scenario and mode, 3 seeds."
