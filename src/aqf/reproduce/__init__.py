"""``aqf reproduce``: the paper's whole study as one staged, resumable job with a report.

``configuration_reproduce`` (the study's scale, in every preset), ``stages`` (the resumable stage
runner; ``stage_state``: the Stage and stages.json), ``lanes`` (independent stages side by side,
``--jobs``), ``pipeline`` (which stages a
study has), ``aggregate`` (mean and interval over seeds), ``claims`` (the paper's headline
numbers against ours), ``report`` (report.md / report.html).
"""
