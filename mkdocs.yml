# The documentation site: `pip install -e '.[docs]'`, then `mkdocs serve` (or
# `mkdocs build --strict`, which tests/test_docs.py runs). A new page is one line in `nav`.
site_name: jaxcutin
site_description: >-
  JRC-FSM's cut-in scenarios and safety models (FSM, RSS, CC_human_driver, Reg157, DBN)
  as one batched JAX scan
docs_dir: docs
strict: true

theme:
  name: material
  font: false  # the system's fonts: no request to Google Fonts
  features:
    - navigation.sections
    - navigation.top
    - navigation.indexes
    - content.code.copy
    - search.highlight
  palette:
    - scheme: default
      primary: indigo
      toggle: {icon: material/weather-night, name: Dark mode}
    - scheme: slate
      primary: indigo
      toggle: {icon: material/weather-sunny, name: Light mode}

hooks:
  - docs/_hooks.py

# The hook is code, not a page.
exclude_docs: |
  /_hooks.py

extra_css:
  - stylesheets/extra.css

validation:
  omitted_files: warn
  absolute_links: warn
  unrecognized_links: warn
  anchors: warn

# Generated tables pulled into pages by snippets (`--8<-- "docs/rare/bench.md"`).
not_in_nav: |
  /rare/*.md
  /severity/*.md

markdown_extensions:
  - admonition
  - attr_list
  - tables
  - toc:
      permalink: true
  - pymdownx.highlight
  - pymdownx.superfences
  - pymdownx.snippets:
      base_path: ["."]
      check_paths: true

plugins:
  - search
  - mkdocstrings:
      default_handler: python
      handlers:
        python:
          paths: ["."]
          options:
            docstring_style: sphinx
            show_source: false
            show_root_heading: true
            members_order: source
            filters: ["!^_"]
            heading_level: 2

# One line a page. The commented lines are pages being written elsewhere: uncomment one
# when its file exists (a page in docs/ that nav leaves out fails the strict build).
nav:
  - Home: index.md
  - Using it:
      - Concepts: concepts.md
      - Commands:
          - commands/index.md
          - sweep: commands/sweep.md
          - one-case: commands/one-case.md
          - reproduce: commands/reproduce.md
          - boundary: commands/boundary.md
          - montecarlo: commands/montecarlo.md
          - rare: commands/rare.md
          - falsify: commands/falsify.md
          - robustness: commands/robustness.md
          - tune: commands/tune.md
          - export: commands/export.md
      - Python API: api.md
      - Models: models.md
      - Scenarios: scenarios.md
      - ALKS catalogue scenario: alks.md
      - Crash severity and criticality: severity.md
      - Imperfect perception: perception.md
      - Latency quantisation and boundary windows: quantisation.md
      - Monte Carlo and rare events: rare-events.md
      - Resumable runs: runs.md
      - Crash boundaries: boundaries.md
      - The DBN: dbn.md
      - Validation against JRC-FSM: validation.md
      - Performance: performance.md
      - Dependencies, licence, citation: about.md
  - Contributing:
      - How it is built: contributing/architecture.md
      - Adding a model: contributing/adding-a-model.md
      - Adding a scenario: contributing/adding-a-scenario.md
      - Tests and docs: contributing/testing.md
      - Development history: development.md
  - API reference:
      - reference/index.md
      - jaxcutin (sweep, trace, ...): reference/api.md
      - Scenarios: reference/scenarios.md
      - Models: reference/models.md
      - Engine and perception: reference/engine.md
      - Monte Carlo, rare events, falsification: reference/sampling.md
      - Boundaries, robustness, statistics: reference/analysis.md
      - Tuning and the relaxed simulator: reference/tuning.md
      - Reproduce, files and figures: reference/outputs.md
