site_name: offline-rl-bench
site_description: Offline RL algorithms as strategies on one SAC/TD3 backbone, on D4RL MuJoCo locomotion.
copyright: Copyright (c) 2026 the offline-rl-bench authors. MIT licence.
docs_dir: docs
strict: true
exclude_docs: |
  gen_cli.py
  gen_readme_table.py
  site_hooks.py
  __pycache__/

hooks:
  - docs/site_hooks.py

extra_css:
  - stylesheets/extra.css

theme:
  name: material
  features:
    - navigation.sections
    - navigation.top
    - search.highlight
    - content.code.copy

markdown_extensions:
  - admonition
  - attr_list
  - tables
  - toc:
      permalink: true
  - pymdownx.superfences

validation:
  omitted_files: warn
  absolute_links: warn
  unrecognized_links: warn
  anchors: warn

nav:
  - Home: index.md
  - Getting started: getting-started.md
  - Using the suite:
      - CLI reference: cli.md
      - Python API: api.md
      - Datasets: datasets.md
      - Protocol and scores: protocol.md
      - Run folders: runs.md
      - Sweeps and Ray: sweeps.md
      - Reports and statistics: reports.md
      - Reproducibility: reproducibility.md
  - Algorithms:
      - Overview: algorithms/index.md
      - BC: algorithms/bc.md
      - TD3+BC: algorithms/td3bc.md
      - CQL: algorithms/cql.md
      - IQL: algorithms/iql.md
      - TD3-CVAE: algorithms/td3cvae.md
      - BRS: algorithms/brs.md
      - PBRS: algorithms/pbrs.md
      - ReBRAC: algorithms/rebrac.md
      - SAC-N: algorithms/sacn.md
      - EDAC: algorithms/edac.md
      - UWAC: algorithms/uwac.md
      - MOPO: algorithms/mopo.md
      - SAC (offline): algorithms/sac.md
  - Evidence:
      - Results: results.md
      - Checking the paper's claims: claims.md
      - Precision and compile: precision-and-compile.md
      - Benchmarks: benchmarks.md
  - Development:
      - Design: design.md
      - Adding an algorithm: adding-an-algorithm.md
