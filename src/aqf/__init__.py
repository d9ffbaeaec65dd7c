"""Action QFormer: a VLA navigation research framework (sim -> data -> model -> train -> eval)."""

__version__ = "0.1.0"
