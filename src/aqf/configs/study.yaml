# CPU study scale: the `tiny` model and pipeline at a scale whose intervals can separate the two
# interfaces: 32 closed-loop episodes per scenario and mode, 3 training seeds, 1000-step policies,
# a backbone pretrained in two phases: the vision tower on 12,000 rendered frames (2000 steps), then
# 6000 VL steps on 240 short episodes (the run in docs/results/backbone-study, on one core of this
# 2-core machine). A few hours on a 2-core CPU (estimate in the README).
extends: tiny
train:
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
  backbone_steps: 6000
  policy_steps: 1000
  checkpoints: 4
  seeds: 3
  closed_loop_episodes: 32
  max_control_steps: 40
  probe_views: 4
  probe_scene_seeds: [0, 1]
  notes:
    - "study is the CPU scale meant to separate the interfaces: 32 episodes per scenario and mode, 3 seeds (intervals across seeds)."
