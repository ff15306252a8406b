site_name: rlhf-duo
site_description: Learning a reward from human preferences on robot-control tasks, a PEBBLE + DUO trainer and a labeling service.
docs_dir: docs
site_dir: site
theme:
  name: material
  features:
    - navigation.sections
    - navigation.top
    - content.code.copy
    - search.highlight
markdown_extensions:
  - admonition
  - attr_list
  - tables
  - toc:
      permalink: true
  - pymdownx.superfences
  - pymdownx.details
validation:
  omitted_files: warn
  absolute_links: warn
  unrecognized_links: warn
  anchors: warn
nav:
  - Home: index.md
  - Getting started: getting-started.md
  - Labelling: labelling.md
  - Training: training.md
  - The service: service.md
  - The REST contract: api.md
  - Deployment: deploy.md
  - Benchmarks:
      - Overview: benchmarks/index.md
      - bench-queries: benchmarks/queries.md
      - bench-methods: benchmarks/methods.md
      - bench-pace: benchmarks/pace.md
      - bench-teach: benchmarks/teach.md
      - bench-learning: benchmarks/learning.md
      - bench-trainer, parity, first-pair, selection: benchmarks/trainer.md
      - bench-render, bench-webui: benchmarks/render.md
      - bench-service: benchmarks/service.md
      - bench-stats: benchmarks/stats.md
  - Changelog: changelog.md
