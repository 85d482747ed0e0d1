site_name: stlsynth
site_description: Neural-network controllers that satisfy Signal Temporal Logic specifications.
docs_dir: docs
site_dir: site
strict: true
theme:
  name: readthedocs
nav:
  - Getting started: index.md
  - The STL toolkit: stl.md
  - Command line: cli.md
  - Configuration: configuration.md
  - Your own task: own-scenario.md
  - Gymnasium environments: envs.md
  - The method: method.md
  - The paper's experiment: scenario.md
  - Results: results.md
  - Benchmarks: benchmarks.md
  - Architecture: architecture.md
  - Development: development.md
  - API reference: api.md
hooks:
  - docs/hooks.py
plugins:
  - search
  - mkdocstrings:
      default_handler: python
      handlers:
        python:
          paths: [src]
          options:
            docstring_style: numpy
            show_source: false
            members_order: source
            show_root_heading: true
            show_if_no_docstring: false
            filters: ["!^_"]
