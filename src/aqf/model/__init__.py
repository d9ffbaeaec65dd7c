"""The backbone (a Qwen2.5-VL, tiny in-project or loaded from a local directory), its tokenizer and
processor, sequence construction, parse_pack, language-side losses and decoding."""
