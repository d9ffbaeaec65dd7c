site_name: Action QFormer
site_description: A VLA navigation research framework (Action QFormer, direct fusion, diffusion policy head)
docs_dir: docs
site_dir: site
strict: true
theme:
  name: material
  font: false            # no web fonts: the site is built and read offline
  features:
    - navigation.sections
    - content.code.copy
markdown_extensions:
  - tables
  - admonition
  - toc:
      permalink: true
  - pymdownx.superfences
plugins:
  - search
  - mkdocstrings:
      default_handler: python
      handlers:
        python:
          paths: [src]
          options:
            docstring_style: null
            show_submodules: true
            show_source: false
            members_order: source
            heading_level: 2
            show_root_heading: false
            show_if_no_docstring: true
            filters: ["!^_"]
not_in_nav: |
  results/**
validation:
  links:
    not_found: warn
    anchors: warn
nav:
  - Home: index.md
  - Getting started: getting-started.md
  - Guide:
      - Simulator: guide/simulator.md
      - Training data: guide/data.md
      - LeRobot, Gymnasium, Habitat: guide/interop.md
      - Backbone: guide/backbone.md
      - Policy: guide/policy.md
      - Evaluation: guide/evaluation.md
      - Analysis: guide/analysis.md
      - Reproducing the study: guide/reproduce.md
      - Serving: guide/serving.md
      - Tracking: guide/tracking.md
      - Benchmarks: guide/benchmarks.md
      - Commands: guide/commands.md
  - Measured numbers: measured.md
  - Earlier findings: findings.md
  - Tests: tests.md
  - API reference:
      - api/index.md
      - aqf.sim: api/sim.md
      - aqf.data: api/data.md
      - aqf.model: api/model.md
      - aqf.train: api/train.md
      - aqf.eval: api/eval.md
      - aqf.analysis: api/analysis.md
      - aqf.reproduce: api/reproduce.md
      - aqf.serve: api/serve.md
      - aqf.tracking: api/tracking.md
      - aqf.config: api/config.md
      - shared helpers: api/shared.md
