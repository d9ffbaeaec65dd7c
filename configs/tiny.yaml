# CPU default: the whole pipeline on a laptop-class machine. Later stages add their sections.
seed: 0
sim:
  camera:
    width: 224
    height: 224
backbone:
  max_pixels: 19600          # 140 x 140 after rounding: 25 visual tokens per image
  min_pixels: 3136
