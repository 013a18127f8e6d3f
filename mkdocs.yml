# The docs site: `make docs` (or `.venv/bin/mkdocs serve`); `make test` builds it with --strict, so a broken
# page or link fails CI. Pages by topic; the README stays short and links here.
site_name: redlight
site_description: An experiment framework for RedLight-VLA driving policies (behavioral reweighting and auxiliary rule tokens)
docs_dir: docs
site_dir: site
strict: true
theme:
  name: mkdocs
  navigation_depth: 3
markdown_extensions:
  - toc:
      permalink: true
  - tables
  - fenced_code
  - admonition
validation:
  nav:
    omitted_files: warn
    not_found: warn
  links:
    not_found: warn
    anchors: warn
    unrecognized_links: warn
nav:
  - Home: index.md
  - Data and the world: data.md
  - Datasets at scale: storage.md
  - The method and training: method.md
  - Metrics: metrics.md
  - The decoder and the lamp: decoder.md
  - Closed loop: closed-loop.md
  - Real logs: real-logs.md
  - Sweeps and the report: sweeps.md
  - Benchmarks: benchmarks.md
  - Results: results.md
  - History: history.md
  - Design notes: design.md
