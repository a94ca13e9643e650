# The documentation site: `pip install -e ".[docs]"`, then `mkdocs build --strict` (into site/)
# or `mkdocs serve`. tests/test_docs_site.py builds it with warnings as errors and checks the
# links and anchors of every page, and renders a few pages in headless Chromium.
site_name: safefilter
site_description: Event-triggered safety filters with guarantees you can check.
repo_name: safefilter
docs_dir: docs
site_dir: site
strict: true
use_directory_urls: false
exclude_docs: |
  *.py
  __pycache__/

extra_css:
  - stylesheets/extra.css

theme:
  name: material
  font: false            # no web fonts: the site works offline
  features:
    - navigation.sections
    - navigation.indexes
    - navigation.top
    - content.code.copy
    - search.highlight
  palette:
    primary: indigo

hooks:
  - docs/hooks.py

plugins:
  - search
  - mkdocstrings:
      default_handler: python
      handlers:
        python:
          options:
            docstring_style: numpy
            extensions:
              - docs/griffe_rst.py   # reST roles, tables and math of the docstrings -> Markdown
            docstring_options:
              warn_unknown_params: true   # a documented parameter that does not exist fails
            show_source: false
            show_root_heading: true
            show_root_full_path: false
            show_signature_annotations: true
            separate_signature: true
            members_order: source
            merge_init_into_class: true
            filters: ["!^_"]
            heading_level: 2

markdown_extensions:
  - admonition
  - attr_list
  - tables
  - toc:
      permalink: true
  - pymdownx.highlight
  - pymdownx.superfences
  - pymdownx.details
  - pymdownx.arithmatex:
      generic: true

validation:
  omitted_files: warn
  absolute_links: warn
  unrecognized_links: warn
  anchors: warn

nav:
  - Home: index.md
  - Tutorial:
      - The paper experiment: tutorial/paper.md
      - Your own system: tutorial/own-system.md
      - Triggers and their guarantees: tutorial/triggers.md
      - Verdicts you can trust: tutorial/verdicts.md
      - High-order barriers: tutorial/high-order.md
      - Sampled-data triggers: tutorial/sampled-data.md
      - Choosing the constants: tutorial/constants.md
      - Sweeps and Dask: tutorial/sweeps.md
      - The Pareto picture: tutorial/pareto.md
      - The runtime API in a loop: tutorial/runtime.md
      - 'Speed: the compiled kernel': tutorial/speed.md
  - Reference:
      - YAML reference: reference/yaml.md
      - Command line: reference/cli.md
      - API:
          - safefilter: reference/api/index.md
          - Systems and barriers: reference/api/systems.md
          - Safety filter and QP: reference/api/filter.md
          - Triggers: reference/api/triggers.md
          - Simulation: reference/api/simulate.md
          - Sampled-data triggers: reference/api/sampled.md
          - Runtime: reference/api/runtime.md
          - Constants: reference/api/constants.md
          - Experiments: reference/api/experiment.md
          - Figures and reports: reference/api/figures.md
  - Reports:
      - Reports of the shipped configs: reports/index.md
      - Paper counterexample: paper/report.md
      - Superset b sweep: reports/b_sweep.md
      - ACC: reports/acc/report.md
      - Unicycle: reports/unicycle/report.md
      - Double integrator: reports/double_integrator/report.md
      - Inverted pendulum: reports/inverted_pendulum/report.md
      - Obstacles (3 barriers): reports/single_integrator_obstacles/report.md
