# CPU default: the whole pipeline on a laptop-class machine (2 cores).
seed: 0
sim:
  camera:
    width: 224
    height: 224
# Labels: one surface form per template (the tiny backbone cannot afford the lexical variety; every
# form parses under the same grammar as the paper preset's varied ones).
# Every object instruction names its target's side ("move towards the fridge on the left", "go
# through the doorway ahead"; the default gives a side to one unambiguous target in eight): without
# it a policy given "move towards the fridge" must find the fridge in the frame itself, which the
# study's policies did not learn (direction agreement 38-49% on those rows against 57.5% for always
# straight, docs/results/goal-side/levers), while they follow side words in 72-98% of rows. The
# paper preset keeps the default.
data:
  labeler:
    canonical: true
    detail_prob: 1.0
    detail_side_prob: 1.0
backbone:
  max_pixels: 19600          # 140 x 140 after rounding: 25 visual tokens per image
  min_pixels: 3136
  # no system turn: "You are a navigation assistant." is the same 11 of a sequence's ~53 tokens in
  # every row, which the language model computes in every training step and control step and which
  # says nothing (measured speedups: README, "Speed"). The paper preset keeps it.
  system_prompt: ""
  # parse_pack reads the instruction (and image-latent) states at the embedding layer: the
  # frozen-feature probe of the demo backbone (aqf probe interface, 500 steps, val128) gives 67-69%
  # direction agreement from layer 0 against 38-42% from any of the tiny LM's layers 1-4, where
  # left vs right is a weak direction beside a large common component
  # (docs/results/policy-probe). The paper leaves the layer open; the paper preset keeps the last.
  hidden_layer: 0
# The action side, scaled to the tiny backbone (width 256): both interfaces at width 128, the
# Action QFormer with the paper's 16 queries and 4 layers, a small 1D U-Net denoiser.
# image_position: the tiny vision tower's tokens carry their row but hardly their column (a linear
# probe reads the column from a token in 30% of cases, chance 20%), and both interfaces ignore the
# tokens' order, so without positions "move towards the tv" cannot say on which side the tv is:
# classifiers on the study backbone's tokens find the goal's direction on held-out move_towards rows
# in 53% (attention, no positions; majority 57%) against 63% (attention with positions) and 77%
# (tokens in grid order) (docs/results/position). The paper preset keeps the tokens as they come.
policy:
  interface: action_qformer
  direct_fusion:
    d_model: 128
    num_layers: 2
    ffn_mult: 2
    image_position: sincos_2d
  action_qformer:
    d_model: 128
    num_queries: 16
    num_layers: 4
    ffn_mult: 2
    image_position: sincos_2d
  head:
    cond_dim: 128
    down_dims: [32, 64, 128]
    sampler: ddim
    # DDIM 4, not 10 (the paper preset keeps 10): the sampler sweep of the demo's instruction-
    # following policies (aqf eval sampler-sweep, 64 given-instruction episodes per point and model,
    # 2026-12-24) gives, DF and AQF pooled, success 49.2% with 4 steps against 43.0% with 10 and
    # action direction 92.2% against 93.6%, for 14 instead of 34 ms of sampling per control step;
    # 2 steps lose the direction (78.0%). The rule was fixed before the sweep finished
    # (docs/results/sampler-sweep-2026-12-24). Its cost on the same policies: open-loop direction
    # agreement 3-5 points lower, probe correctness 2-9 (docs/results/demo-2026-12-24). The study
    # preset keeps 10 (its policies were not swept).
    inference_steps: 4
    num_samples: 8
    # 8 (noise, step) draws per sample: measured on 600 AQF steps, held-out open-loop ADE 0.48 m
    # instead of 1.00 m with one draw at the same wall time order (README).
    noise_draws: 8
train:
  # The tiny backbone's two-phase pretraining (what `make demo` runs): phase 1 trains the vision
  # tower on 4000 frames of 100 scenes (600 steps); then the VL phase at batch 32 x 600 steps with
  # that tower frozen, on the demo's 192 training episodes. Measured greedy on 1391 rows of 128
  # held-out val episodes (majority direction 30.4%): batch 8 x 500 with the tower training on 48
  # episodes 23.9%; batch 32 x 400 frozen on 48 episodes 39.4% (seed 0) / 30.1% (seed 1); batch
  # 32 x 600 frozen on 192 episodes 45.1% / 39.5%; docs/results/backbone-demo. A loaded
  # Qwen2.5-VL skips phase 1.
  vision:
    steps: 600
    scenes: 100
    views_per_scene: 40
    # the tower's held-out score (a diagnostic: the training frames do not depend on it) on 10
    # scenes per domain, 400 frames each: rendering and scoring 1600 frames before and after
    # training cost the demo's critical path ~60 s (2026-12-24); 20 before
    eval_scenes: 10
  backbone:
    batch_size: 32
    steps: 600
    vision_lr_scale: 0.0
    # two instruction-generation examples per row for one caption and one grounding question
    # (measured at 48 episodes x 400 steps: 4 gave 33.8% against 42.5% with 2 on 400 val rows)
    instruction_repeats: 2
  policy:
    steps: 1000
    lr: 2.0e-4
    action_lr_scale: 5.0       # interface + head (from scratch) at 1e-3; the pretrained backbone at 2e-4
    warmup_ratio: 0.05
    max_grad_norm: 0.5
    # The paper splits 64 as 16 x 4 (DF) and 8 x 8 (AQF) for GPU memory; on a CPU both fit the
    # same micro-batch, so both use one micro-batch of 16 (effective batch 16, step times compare
    # directly): 1.33x faster per step than 8 x 2 (aqf bench train --variants, same run).
    batch_setup:
      direct_fusion: [16, 1]
      action_qformer: [16, 1]
    routing: full_update
    logging_steps: 10
    save_steps: 250
    grad_norm_every: 10
    # The paper's main instruction-training configuration: r cosine-scheduled from a high
    # language-side weight to a lower one, with the format-loss and start-margin schedules on.
    # The paper does not publish the values; these are ours.
    schedules:
      r_loss_weight: {kind: cosine, start: 0.8, end: 0.2}
      format_weight: {kind: linear, start: 0.5, end: 0.1}
      start_weight: {kind: linear, start: 2.0, end: 1.0}
      end_weight: {kind: constant, start: 1.0}
      margin_weight: {kind: linear, start: 0.2, end: 0.05}
      margin: {kind: linear, start: 1.0, end: 2.0}
# The scale of `aqf reproduce --preset tiny` (what `make demo` runs), chosen to finish within 30
# minutes on a 2-core CPU after set-up (measured wall time in the README).
reproduce:
  # the short scenario-like episodes give ~11 rows each (the long ObjectNav ones ~25)
  train_episodes: 192
  val_episodes: 8
  shifted_episodes: 12
  vision_steps: 600
  backbone_steps: 600
  # 500 policy steps: the frozen-feature probe's direction agreement (val128, layer 0) is 31-34% at
  # 250 steps, 48-53% at 350 and 67-69% at 500 (docs/results/policy-probe)
  policy_steps: 500
  checkpoints: 2
  seeds: 1
  closed_loop_episodes: 12
  max_control_steps: 20
  probe_views: 2
  probe_scene_seeds: [0]
  # the image latent comes from layer 0 here (backbone.hidden_layer, no image_latent_layer), where
  # it is the vision encoder's output itself: a second direct-fusion run would repeat the first
  extra_direct_fusion_sources: []
  # a 2 x 2 action-pressure sweep (the study's is 3 x 3 x 200 steps): the demo shows the table
  # and the phase plots; at this scale it measures little
  sweep:
    r_end: [0.2, 0.0]
    backbone_lr_scale: [1.0, 10.0]
    steps: 40
    eval_rows: 64
  notes:
    - "tiny is the demo scale: 500 policy steps and 600 VL pretraining steps at batch 32, so none of the paper's differences is expected to be separated; the study preset is the scale meant to separate them."
