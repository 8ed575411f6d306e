# The documentation site: `scripts/docs` stages docs/ (with the figures of results/ and assets/) into
# target/docs-src and builds it with `mkdocs build --strict` into target/site, the Rust API beside it.
site_name: confmerge
site_description: Safe merging in mixed traffic with confidence, as an RL environment and benchmark
docs_dir: target/docs-src
site_dir: target/site
strict: true
# The Rust API (cargo doc's output, copied under rust/ by scripts/docs) is linked from api/rust.md.
not_in_nav: |
  /rust/**
theme:
  name: material
  features:
    - navigation.sections
    - navigation.top
    - search.highlight
    - content.code.copy
  palette:
    primary: indigo
markdown_extensions:
  - admonition
  - tables
  - toc:
      permalink: true
  - pymdownx.snippets:
      base_path: ["."]
      check_paths: true
  - pymdownx.superfences
  - pymdownx.highlight
plugins:
  - search
  - mkdocstrings:
      handlers:
        python:
          paths: [python]
          options:
            show_source: false
            docstring_style: sphinx
            members_order: source
            show_root_heading: true
validation:
  omitted_files: warn
  absolute_links: warn
  unrecognized_links: warn
  anchors: warn
nav:
  - Home: index.md
  - Getting started: getting-started.md
  - The environment: environment.md
  - Scenarios: scenarios.md
  - Policies: policies.md
  - Bounds: bounds.md
  - Safe in space: safe-in-space.md
  - Metrics: metrics.md
  - Reproducing the paper: reproducing.md
  - Results: results.md
  - Your own agent and predictor: own-agent.md
  - The safety shield and RL: shield.md
  - Ray: ray.md
  - highway-env: highway-env.md
  - Speed: speed.md
  - Bad input and limits: bad-input.md
  - Architecture: architecture.md
  - Choices left open: choices.md
  - What is not there yet: not-yet.md
  - Changelog: changelog.md
  - API:
      - Python: api/python.md
      - Rust: api/rust.md
