# The docs site: `.venv/bin/python -m mkdocs build --strict` (tests/test_docs.py runs it) writes build/site/; `serve` serves it.
site_name: hcexport
site_description: Train, export, verify and explain HyperCombinator (piecewise-linear) RL controllers
docs_dir: docs
site_dir: build/site
strict: true
theme:
  name: material
  features:
    - content.code.copy
    - navigation.sections
validation:
  omitted_files: warn
  absolute_links: warn
  unrecognized_links: warn
  anchors: warn
  not_found: warn
markdown_extensions:
  - toc:
      permalink: true
  - tables
  - admonition
  - pymdownx.superfences
  - pymdownx.snippets:
      # README.md and CHANGELOG.md at the root are included, not copied: one source each
      base_path: [!relative $config_dir]
      check_paths: true
plugins:
  - search
  - mkdocstrings:
      handlers:
        python:
          paths: [.]
          options:
            show_root_heading: true
            show_source: false
            heading_level: 2
            members_order: source
nav:
  - Home: index.md
  - The artifact and the C API: artifact.md
  - Firmware and PIL: firmware.md
  - int8: int8.md
  - Porting to your firmware: porting.md
  - verify: verify.md
  - prove: prove.md
  - Interpretability: interpretability.md
  - Training and sweeps: training.md
  - Imitation: imitation.md
  - Bad input, threat model, exit codes: bad-input.md
  - The checkpoint schema: checkpoint-schema.md
  - Performance: performance.md
  - Development: development.md
  - Python API: api.md
  - Changelog: changelog.md
