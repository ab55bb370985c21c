site_name: mset-env
site_description: The M-SET drone-swarm sensing testbed as a PettingZoo environment and benchmark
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
  - Getting started: getting-started.md
  - The environment:
      - Overview: environment.md
      - MsetParallelEnv (PettingZoo): env/parallel.md
      - MsetCentralEnv (Gymnasium): env/central.md
      - MsetVectorEnv (batched): env/vector.md
      - Missions and file formats: missions.md
  - Methods and I-EPOS: methods.md
  - Training: training.md
  - Benchmark: benchmark.md
  - Fidelity to M-SET: fidelity.md
  - Performance: performance.md
  - Flying Crazyflies: hardware.md
  - Known limitations: limitations.md
  - API reference: api.md
  - Project layout: layout.md
  - Changelog: changelog.md
exclude_docs: |
  hooks/
validation:
  nav:
    omitted_files: warn
    not_found: warn
    absolute_links: warn
  links:
    not_found: warn
    anchors: warn
    absolute_links: warn
    unrecognized_links: warn
markdown_extensions:
  - admonition
  - tables
  - toc:
      permalink: true
  - pymdownx.highlight
  - pymdownx.superfences
  - pymdownx.snippets:
      base_path: ["."]
      check_paths: true
hooks:
  - docs/hooks/pages.py
plugins:
  - search
  - mkdocstrings:
      default_handler: python
      handlers:
        python:
          options:
            extensions:
              - docs/hooks/pages.py:InstalledSubpackages
              - docs/hooks/pages.py:PlainRoles
            docstring_style: google
            docstring_options:
              warn_missing_types: false
            show_source: false
            show_root_heading: true
            show_signature_annotations: true
            separate_signature: true
            members_order: source
            filters: ["!^_"]
            heading_level: 2
