"""Config of the mechanistic analysis (``aqf analyze``, paper §5 and Supplement C)."""

from __future__ import annotations

from dataclasses import dataclass

from aqf.errors import require as _check


@dataclass
class AnalysisConfig:
    """``max_per_class``: explicit-left and explicit-right rows each (directional distinction and
    token rewriting); ``attention_rows``: object-template rows for the attention analysis;
    ``active_threshold``: a hidden dimension counts as rewritten when |h - h_ref| exceeds this
    fraction of the reference token's RMS; ``top_fraction``: the reference region of an attention
    map (its top 10%); ``num_samples``: trajectories sampled for the "Action" level (their medoid)."""

    max_per_class: int = 64
    attention_rows: int = 32
    active_threshold: float = 0.1
    top_fraction: float = 0.1
    num_samples: int = 8
    batch_size: int = 16

    def __post_init__(self) -> None:
        _check(self.max_per_class >= 2, f"analysis.max_per_class must be >= 2, got {self.max_per_class}")
        _check(self.attention_rows >= 1, f"analysis.attention_rows must be >= 1, got {self.attention_rows}")
        _check(self.active_threshold > 0, f"analysis.active_threshold must be > 0, got {self.active_threshold}")
        _check(0 < self.top_fraction <= 0.5, f"analysis.top_fraction must be in (0, 0.5], got {self.top_fraction}")
        _check(self.num_samples >= 1 and self.batch_size >= 1, "analysis.num_samples and batch_size must be >= 1")
