# CPU study scale: the `tiny` model and pipeline at a scale whose intervals can separate the two
# interfaces: 32 closed-loop episodes per scenario and mode, 3 training seeds, 1000-step policies,
# a 1500-step VL pretraining. A few hours on a 2-core CPU (estimate in the README).
extends: tiny
reproduce:
  train_episodes: 84
  val_episodes: 8
  shifted_episodes: 24
  backbone_steps: 1500
  policy_steps: 1000
  checkpoints: 4
  seeds: 3
  closed_loop_episodes: 32
  max_control_steps: 40
  probe_views: 4
  probe_scene_seeds: [0, 1]
  notes:
    - "study is the CPU scale meant to separate the interfaces: 32 episodes per scenario and mode, 3 seeds (intervals across seeds)."
