site_name: cdqp
site_description: Constraint-driven, QP-based safety-filter control of connected and automated vehicles
docs_dir: docs
site_dir: site
strict: true
theme:
  name: material
  features:
    - navigation.sections
    - content.code.copy
nav:
  - Home: index.md
  - Design: design.md
  - Derivation: derivation.md
  - Safety filter: filter.md
  - Robustness: robustness.md
  - Stop-and-go: stop_and_go.md
  - RSS comparison: rss.md
  - Non-ZOH plants: plants.md
  - Simulator: simulator.md
  - Lane changes: lanes.md
  - Verification: verification.md
  - QP backends: solvers.md
  - Variants: variants.md
  - Integrations: integrations.md
  - highway-env: highway_env.md
  - Benchmarks: benchmarks.md
  - Sweeps: sweeps.md
  - API reference: api.md
markdown_extensions:
  - admonition
  - tables
  - toc:
      permalink: true
  - pymdownx.arithmatex:
      generic: true
  - pymdownx.superfences
  - pymdownx.highlight
extra_javascript:
  - https://cdn.jsdelivr.net/npm/mathjax@3/es5/tex-mml-chtml.js
plugins:
  - search
  - mkdocstrings:
      handlers:
        python:
          paths: [.]
          options:
            docstring_style: numpy
            show_source: false
            show_root_heading: true
            members_order: source
            merge_init_into_class: true
            show_signature_annotations: true
            separate_signature: true
