"""Training data: local-frame action chunks, the instruction grammar and labelers, task texts,
recovery samples, and Hugging Face ``datasets`` generation, inspection and import."""
