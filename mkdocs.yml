site_name: stochplan_jax
site_description: Stochastic trajectory planning for linear SDEs with state-multiplicative noise, in JAX.
repo_url: https://github.com/stochplan/stochplan_jax
docs_dir: docs
strict: true

theme:
  name: material
  font: false  # system fonts: the site loads nothing from the network
  features:
    - navigation.sections
    - content.code.copy

nav:
  - Home: index.md
  - Getting started: getting-started.md
  - The problem class: problem.md
  - Corrections to the paper: corrections.md
  - Worked examples: examples.md
  - Figures for any plan: plots.md
  - "Mean-variance portfolio": portfolio.md
  - Monte Carlo: monte-carlo.md
  - Gradients, tuning and studies: tuning.md
  - Stagewise or precommitted: formulations.md
  - Bounds and chance constraints: bounds.md
  - Route optimisation: routes.md
  - Nonlinear models: nonlinear.md
  - Performance: performance.md
  - Architecture: architecture.md
  - API reference: api.md
  - Notebooks:  # executed at build time (docs/hooks.py)
      - Quickstart: notebooks/quickstart.md
      - The mobile robot: notebooks/robot.md
      - Home investment: notebooks/investment.md
      - Chemostat: notebooks/chemostat.md
      - Mean-variance portfolio: notebooks/portfolio.md
      - A Monte Carlo study: notebooks/monte_carlo.md
      - Tuning: notebooks/tuning.md
      - A nonlinear SDE: notebooks/nonlinear.md

markdown_extensions:
  - admonition
  - pymdownx.arithmatex:
      generic: true
  - pymdownx.highlight
  - pymdownx.superfences
  - pymdownx.snippets:
      base_path: ["."]
      check_paths: true
  - toc:
      permalink: true

extra_javascript:
  - javascripts/mathjax.js
  - javascripts/mathjax/tex-svg-full.js  # served from the site (docs/hooks.py)

extra_css:
  - stylesheets/extra.css

hooks:
  - docs/hooks.py

exclude_docs: |
  hooks.py
  generate_numbers.py
  __pycache__/

plugins:
  - search
  - mkdocstrings:
      handlers:
        python:
          paths: ["."]
          options:
            docstring_style: google
            show_source: false
            show_root_heading: true
            show_root_full_path: false
            members_order: source
            heading_level: 3
