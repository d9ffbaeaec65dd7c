# CPU study scale: the `tiny` model and pipeline at a scale whose intervals can separate the two
# interfaces: 32 closed-loop episodes per scenario and mode, 3 training seeds, 1000-step policies,
# a backbone pretrained in two phases: the vision tower on 12,000 rendered frames (2000 steps), then
# 750 VL steps at batch 64 on 240 short episodes (the run in docs/results/backbone-study, on this
# 2-core machine). A few hours on a 2-core CPU (estimate in the README).
extends: tiny
train:
  # VL phase at batch 64 (750 steps, the same 48,000 examples as 6000 steps at batch 8): held-out
  # val direction accuracy 47.6% against 36.3% at batch 8 with the same phase-1 tower and data, in
  # about the same wall time (docs/results/backbone-study); a grounding probe on cached tokens
  # learns at batch 32 what batch 8 does not (an answer is 1-3 tokens, so a batch of 8 gives its
  # optimizer step a dozen tokens of signal; docs/results/backbone-study/batch.md)
  backbone:
    batch_size: 64
    steps: 750
  vision:
    steps: 2000
    scenes: 300
    views_per_scene: 40
    eval_scenes: 40
reproduce:
  train_episodes: 240
  val_episodes: 32
  shifted_episodes: 32
  vision_steps: 2000
  backbone_steps: 750
  policy_steps: 1000
  checkpoints: 4
  seeds: 3
  closed_loop_episodes: 32
  max_control_steps: 40
  probe_views: 4
  probe_scene_seeds: [0, 1]
  notes:
    - "study is the CPU scale meant to separate the interfaces: 32 episodes per scenario and mode, 3 seeds (intervals across seeds)."
