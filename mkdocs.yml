site_name: dagpipe
site_description: Declarative, cached, composable graphs for per-branch stereo depth pipelines
docs_dir: docs
site_dir: site
strict: true
theme:
  name: material
  features: [navigation.sections, navigation.top, content.code.copy, search.highlight]
  palette:
    primary: green
hooks:
  - scripts/mkdocs_hooks.py
markdown_extensions:
  - admonition
  - attr_list
  - tables
  - toc:
      permalink: true
  - pymdownx.superfences
  - pymdownx.highlight
plugins:
  - search
  - mkdocstrings:
      default_handler: python
      handlers:
        python:
          options:
            docstring_style: numpy
            show_source: false
            show_root_heading: true
            heading_level: 2
            members_order: source
            separate_signature: true
validation:
  omitted_files: warn
  absolute_links: warn
  unrecognized_links: warn
  anchors: warn
nav:
  - Home: index.md
  - Tutorials:
      - Quick start: tutorials/quickstart.md
      - Your own data and ground truth: tutorials/own-data.md
      - DEFOM-Stereo: tutorials/defom.md
      - SAM3: tutorials/sam3.md
      - Ablation: tutorials/ablation.md
      - Tuning: tutorials/tuning.md
      - Many frames and Dask: tutorials/datasets-and-dask.md
      - A flight and live mode: tutorials/flight-and-live.md
      - Writing a stage and a plugin: tutorials/writing-stages.md
  - How-to:
      - Common tasks: how-to/index.md
      - Running graphs: how-to/running-graphs.md
      - A new variant without Python: how-to/new-variant.md
      - Figures and reports: how-to/figures-and-reports.md
      - Find, compare and recover past runs: how-to/past-runs.md
      - Judge versions without truth: how-to/judge-without-truth.md
      - Track runs in MLflow, or with a hook: how-to/track-runs.md
  - Reference:
      - Commands: reference/commands.md
      - Stages: reference/stages.md
      - Graph files: reference/graph-files.md
      - Python API: reference/api.md
  - Explanation:
      - How caching works: explanation/caching.md
      - A cache on object storage: explanation/object-store.md
      - Reliability: explanation/reliability.md
      - The paper's readings and results: explanation/paper.md
      - Branch geometry for pruning: explanation/branch-geometry.md
      - The score without truth: explanation/quality.md
      - Speed: explanation/speed.md
      - The code's layout: explanation/layout.md
  - Changelog: changelog.md
