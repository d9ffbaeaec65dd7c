"""Training data: local-frame action chunks, the instruction grammar and labelers, task texts,
recovery samples, and Hugging Face ``datasets`` generation, inspection and import; rendered frames
with per-token object labels for the vision tower's pretraining (``vision_frames``)."""
