# The documentation site: `mkdocs serve` (live preview on http://127.0.0.1:8000), `mkdocs build --strict` (into site/).
# Built offline and --strict by tests/test_docs.py; the CLI reference is generated from the argparse parser
# by docs/hooks/cli_reference.py, the API reference from the docstrings by mkdocstrings.
site_name: xaiframe
site_description: Explain reinforcement-learning policies of robots step by step, in real time.
docs_dir: docs
exclude_docs: |
  hooks/
strict: true
validation:  # with --strict, every one of these fails the build
  omitted_files: warn
  absolute_links: warn
  unrecognized_links: warn
  anchors: warn

theme:
  name: material
  font: false  # no web fonts: the site needs nothing from a CDN when it is viewed
  features:
    - navigation.sections
    - navigation.top
    - content.code.copy
    - search.highlight

extra:
  generator: false

nav:
  - Home: index.md
  - Getting started: getting-started.md
  - Explainers and environments: explainers.md
  - Explain your own agent: own-agent.md
  - Live mode and the live page: live.md
  - Trust and faithfulness: trust.md
  - Scale-out: scale-out.md
  - Robot logs in (rosbag2, MCAP, ROS 1): robot-logs.md
  - Robots (MCAP, Foxglove): robots.md
  - A running robot (ROS bridge): ros.md
  - The run folder: run-folder.md
  - Writing a plugin: plugins.md
  - CLI reference: cli.md
  - Benchmarks: benchmarks.md
  - API reference: api.md
  - Architecture: architecture.md

hooks:
  - docs/hooks/cli_reference.py

plugins:
  - search
  - mkdocstrings:
      default_handler: python
      handlers:
        python:
          paths: [.]
          options:
            extensions:
              - docs/hooks/griffe_rst.py:RstInlineMarkup
            docstring_style: sphinx
            show_source: false
            show_root_heading: true
            show_root_full_path: true
            show_symbol_type_heading: true
            show_signature_annotations: true
            separate_signature: true
            members_order: source
            filters: ["!^_"]
            heading_level: 3

markdown_extensions:
  - admonition
  - attr_list
  - tables
  - toc:
      permalink: true
  - pymdownx.highlight
  - pymdownx.superfences
  - pymdownx.inlinehilite
