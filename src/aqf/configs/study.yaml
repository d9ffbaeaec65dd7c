# CPU study scale: the `tiny` model and pipeline at a scale whose intervals can separate the two
# interfaces: 32 closed-loop episodes per scenario and mode, 3 training seeds, 1000-step policies,
# a backbone pretrained in two phases: the vision tower on 12,000 rendered frames (2000 steps), then
# 1500 VL steps at batch 64 with that tower frozen, on 1920 short episodes (the run in
# docs/results/backbone-study, on this 2-core machine); five policy runs per seed (each interface's
# reference and full update, and direct fusion on the vision encoder's output) and the 3 x 3
# action-pressure sweep (issue 18). One seed is meant to fit 150 min on a 2-core CPU with --jobs 2.
extends: tiny
train:
  # VL phase at batch 64 (why: docs/results/backbone-study/batch.md) with the phase-1 tower frozen
  # (vision_lr_scale 0: a step costs 1.2 s instead of 2.1, so 1500 steps fit where 750 did). With
  # the phase-1 tower of the preset's `vision` below, on 1920 training episodes (21,813 rows; see
  # reproduce.train_episodes): held-out val (128 episodes) direction accuracy 55.4% against a 30.3%
  # majority, VL phase 1690 s; on 960 episodes 53.3% (docs/results/backbone-study/README.md). An
  # earlier tower trained on the train look only gave 56.1% on 960 episodes; the same recipe on 240
  # episodes gave 49.5%, and 240 episodes x 750 steps with the tower training 49.7%.
  backbone:
    batch_size: 64
    steps: 1500
    vision_lr_scale: 0.0
    eval_rows: 2000   # every row of a 128-episode held-out split
  vision:
    steps: 2000
    scenes: 300
    views_per_scene: 40
    eval_scenes: 40
    # half the frames in the broad `randomized` look (since 2026-12-24): shifted-domain object tokens
    # named 57.4% instead of 43.1%, the backbone's generated directions under the shift 46.6% instead
    # of 39.5%, the reference policy's bars unchanged (direction 89.9% vs 88.9%; docs/results/tower-shift)
    domains: [train, randomized]
  # compiled policy training (aqf.model.compiled), the same results to float rounding: only the
  # language model and the fixed-grid vision tower. Compiling the interface and the denoiser too
  # cost 222 s of a cold start instead of 66 and did not make the step faster (`aqf bench
  # train --preset study --variants compile=language_model+vision_tower`: x1.17 over all four
  # compiled, eager x0.85; docs/results/speed-3k). The demo's 500-step runs (tiny) stay eager.
  policy:
    compile: true
    compile_parts: [language_model, vision_tower]
# the image latent (direct fusion's H_I) from the language model's last layer, while the
# instruction side stays at the embedding layer (the policy-probe finding above): at layer 0 the
# image latent would be the vision encoder's output itself, and direct fusion's image-side action
# gradient would bypass the language model as it does with vision_encoder (issue 18)
backbone:
  image_latent_layer: -1
# DDIM 10: the study's measured bars (docs/results/policy-study) sampled with 10 steps; tiny's 4 comes
# from a sweep of the demo's policies, not of these
policy:
  head:
    inference_steps: 10
reproduce:
  # 1920, not 960: with the study's own randomized phase-1 tower, 960 episodes reached +23.0 points
  # of val direction accuracy over the majority and 1920 (21,813 rows, 415 s to generate) +25.1,
  # the competence bar of +25 (docs/results/backbone-study/README.md, top section)
  train_episodes: 1920
  # 128 held-out episodes per domain: with 32 the majority direction is a few episodes' turns
  # (docs/guide/data.md, "A 32-episode val is too small for the majority baseline")
  val_episodes: 128
  shifted_episodes: 128
  vision_steps: 2000
  backbone_steps: 1500
  policy_steps: 1000
  checkpoints: 4
  seeds: 3
  closed_loop_episodes: 32
  max_control_steps: 40
  probe_views: 4
  probe_scene_seeds: [0, 1]
  # direct fusion reads the image latent (its default); one more full-update run reads the vision
  # encoder's output, as before 2026-12-24 and as the Action QFormer does
  extra_direct_fusion_sources: [vision_encoder]
  # the action-pressure sweep (issue 18): 3 x 3 cells per interface plus each reference, 200
  # steps each from the interface's reference run, measured on 256 held-out val rows
  sweep:
    enabled: true
    r_end: [0.2, 0.05, 0.0]
    backbone_lr_scale: [1.0, 3.0, 10.0]
    steps: 200
    eval_rows: 256
  notes:
    - "study is the CPU scale meant to separate the interfaces: 32 episodes per scenario and mode; with reproduce.seeds >= 2 the claims use intervals across seeds (with one seed, intervals at the episode, item or row level only)."
