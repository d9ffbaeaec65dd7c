# CPU study scale: the `tiny` model and pipeline at a scale whose intervals can separate the two
# interfaces: 32 closed-loop episodes per scenario and mode, 3 training seeds, 1000-step policies,
# a 9000-step VL pretraining on 240 short episodes (the run in docs/results/backbone-study: 47 min
# on one core of this 2-core machine). A few hours on a 2-core CPU (estimate in the README).
extends: tiny
reproduce:
  train_episodes: 240
  val_episodes: 32
  shifted_episodes: 32
  backbone_steps: 9000
  policy_steps: 1000
  checkpoints: 4
  seeds: 3
  closed_loop_episodes: 32
  max_control_steps: 40
  probe_views: 4
  probe_scene_seeds: [0, 1]
  notes:
    - "study is the CPU scale meant to separate the interfaces: 32 episodes per scenario and mode, 3 seeds (intervals across seeds)."
