# The documentation site: `make docs` builds it into build/site/ (mkdocs build --strict),
# `.venv/bin/mkdocs serve` serves it while you edit. docs/hooks.py generates the CLI, configuration and
# Python API references from the code.
site_name: Wednesday
site_description: Multiway point cloud registration
docs_dir: docs
strict: true

theme:
  name: material
  features:
    - navigation.sections
    - content.code.copy

hooks:
  - docs/hooks.py

# hooks.py is code, not a page or a file of the site
exclude_docs: |
  /hooks.py
  __pycache__/

# linked from the desktop application's page
not_in_nav: |
  /screenshots/README.md

validation:
  omitted_files: warn
  absolute_links: warn
  unrecognized_links: warn
  anchors: warn

markdown_extensions:
  - admonition
  - pymdownx.superfences
  - tables
  - toc:
      permalink: true

nav:
  - Home: index.md
  - Getting started: getting-started.md
  - Desktop application: desktop.md
  - Command line: cli.md
  - Pipeline and settings: pipeline.md
  - Quality and tolerances: quality.md
  - Formats and units: formats.md
  - Terrestrial laser surveys: tls.md
  - Projects: projects.md
  - Exports and the report: exports.md
  - Georeferencing: georeferencing.md
  - Large surveys: large-surveys.md
  - Results: results.md
  - Python API: api.md
  - Development: development.md
