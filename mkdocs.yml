site_name: brdffit
site_description: Fit analytic BRDF models to gonioreflectometer measurements, with posteriors and a preview renderer
docs_dir: docs
site_dir: site
strict: true
validation:
  omitted_files: warn
  absolute_links: warn
  unrecognized_links: warn
  anchors: warn

theme:
  name: material
  features:
    - content.code.copy
    - navigation.sections
    - toc.follow

nav:
  - Home: index.md
  - Getting started: getting-started.md
  - User guide:
      - The command line: cli.md
      - File formats: formats.md
      - Models: models.md
      - Fitting and uncertainty: fitting.md
      - Posteriors (MCMC): posteriors.md
      - Preview rendering: rendering.md
      - Export to renderers: export.md
      - Folders and batches: batches.md
      - Planning measurements: planning.md
      - The cache folder: caching.md
  - Benchmarks: benchmarks.md
  - API reference: api.md
  - Changelog: changelog.md

markdown_extensions:
  - admonition
  - attr_list
  - tables
  - toc:
      permalink: true
  - pymdownx.arithmatex:
      generic: true
  - pymdownx.highlight
  - pymdownx.superfences
  - pymdownx.snippets:
      base_path: !relative $config_dir
      check_paths: true

extra_javascript:
  - javascripts/mathjax.js
  - https://cdn.jsdelivr.net/npm/mathjax@3/es5/tex-mml-chtml.js

hooks:
  - scripts/mkdocs_hooks.py

plugins:
  - search
  - autorefs:
      link_titles: false
  - mkdocstrings:
      default_handler: python
      handlers:
        python:
          paths: ["."]
          options:
            docstring_style: numpy
            show_source: false
            show_root_heading: true
            show_root_full_path: true
            show_symbol_type_heading: true
            show_signature_annotations: false
            separate_signature: true
            members_order: source
            filters: ["!^_"]
            show_if_no_docstring: false
            heading_level: 2
            merge_init_into_class: true
            docstring_options:
              warn_unknown_params: false
              warn_missing_types: false
