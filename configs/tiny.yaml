# CPU default: the whole pipeline on a laptop-class machine. Later stages add their sections.
seed: 0
sim:
  camera:
    width: 224
    height: 224
