site_name: granular
site_description: Quasi-static mechanics of rigid frictionless disc packings (Combe & Roux 2000)
docs_dir: docs
strict: true
hooks:
  - mkdocs_hooks.py

theme:
  name: material
  features:
    - navigation.sections
    - content.code.copy

nav:
  - Home: index.md
  - Getting started: getting-started.md
  - Physics and methods:
      - The physics: physics.md
      - Preparing a sample: preparation.md
      - GQSM: gqsm.md
      - ASD: asd.md
      - MD: md.md
      - ASD versus GQSM: compare.md
      - Speed against accuracy: tradeoff.md
  - Statistics and results:
      - Statistics and ensembles: statistics.md
      - Results: results.md
  - Using it:
      - Stepping and analysers: stepping.md
      - Command line: cli.md
      - HDF5 files: hdf5.md
      - Writing a plugin: plugins.md
  - Reference:
      - Architecture: architecture.md
      - API: api.md
      - Performance: performance.md
      - Reliability: reliability.md
      - Changelog: changelog.md

validation:
  nav:
    omitted_files: warn
    not_found: warn
  links:
    not_found: warn
    anchors: warn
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
  - pymdownx.arithmatex:
      generic: true

# equations: arithmatex marks them up, MathJax (fetched when a page is viewed) draws them
extra_javascript:
  - javascripts/mathjax.js
  - https://cdn.jsdelivr.net/npm/mathjax@3/es5/tex-mml-chtml.js

extra_css:
  - stylesheets/extra.css

plugins:
  - search
  - mkdocstrings:
      default_handler: python
      handlers:
        python:
          paths: [., plugins/granular-proportional, plugins/granular-strainrate]
          options:
            docstring_style: sphinx
            show_source: false
            show_root_heading: true
            members_order: source
            filters: ["!^_"]
