"""``aqf reproduce``: the paper's whole study as one staged, resumable job with a report.

``configuration_reproduce`` (the study's scale, in every preset), ``stage_state`` (a stage and
stages.json), ``stages`` (the resumable runner, one stage after another), ``lanes`` (``--jobs``:
independent stages side by side), ``pipeline`` (which stages a study has), ``aggregate`` (mean and
interval over seeds), ``claims`` (the paper's headline numbers against ours), ``report``
(report.md / report.html).
"""
