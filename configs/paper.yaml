# Paper scale (GPU). The simulator is the same as in `tiny`; model and training sections come later.
seed: 0
sim:
  camera:
    width: 224
    height: 224
  episode:
    max_steps: 500
