site_name: arfbl-jax
site_description: Differentiable, batched JAX simulation of robot-manipulator tracking controllers (FBL, RFBL, ARFBL and baselines)
repo_name: arfbl-jax
docs_dir: docs
strict: true
exclude_docs: |
  *.py
theme:
  name: material
  features:
    - navigation.sections
    - content.code.copy
nav:
  - Home: index.md
  - Guides:
      - Usage and the command line: usage.md
      - Your own controller, reference and robot: extending.md
      - Robots: robots.md
      - The 1 kHz loop: loop.md
      - Gain tuning: tuning.md
      - A learned residual: learning.md
      - Theory: theory.md
      - Conventions and claims: conventions.md
      - Calibration: calibration.md
      - Benchmarks: benchmarks.md
      - Settings: config.md
  - API reference:
      - Robots and plants: api/plants.md
      - Controllers: api/controllers.md
      - References: api/references.md
      - Simulation: api/simulate.md
      - GP models: api/gp.md
      - Sweeps and stores: api/sweeps.md
      - Tuning: api/tuning.md
      - Experiments and reports: api/experiments.md
      - Command line: api/cli.md
markdown_extensions:
  - admonition
  - tables
  - toc:
      permalink: true
  - pymdownx.highlight
  - pymdownx.superfences
  - pymdownx.arithmatex:
      generic: true
plugins:
  - search
  - mkdocstrings:
      handlers:
        python:
          options:
            extensions:
              - docs/sphinx_roles.py:SphinxRoles
            docstring_style: sphinx
            show_root_heading: true
            show_source: false
            members_order: source
            show_signature_annotations: true
            separate_signature: true
            filters: ["!^_"]
            heading_level: 2
