site_name: hnf
site_description: Accurate derivatives (normals, curvature) for hybrid neural fields
docs_dir: docs
site_dir: site
# generated at build time: cli-reference.md from the Typer app, changelog.md from git log,
# architecture.md's module map from the modules' docstrings
hooks:
  - docs/hooks/cli_reference.py
  - docs/hooks/changelog.py
  - docs/hooks/module_tree.py
exclude_docs: |
  hooks/
plugins:
  - search
  - mkdocstrings:
      handlers:
        python:
          options:
            show_source: false
            show_root_heading: true
            heading_level: 3
            docstring_style: sphinx
            members_order: source
            filters: ["!^_"]
theme:
  name: material
  features:
    - navigation.sections
    - content.code.copy
markdown_extensions:
  - tables
  - def_list
  - admonition
  - toc:
      permalink: true
validation:
  nav:
    omitted_files: warn
    not_found: warn
  links:
    not_found: warn
    anchors: warn
    absolute_links: warn
    unrecognized_links: warn
nav:
  - Home: index.md
  - Install: install.md
  - Tutorials:
      - Your own mesh: tutorial-mesh.md
      - Your own nerfstudio run: tutorial-nerfstudio.md
      - Your own PyTorch model: tutorial-pytorch.md
  - Guides:
      - Commands: commands.md
      - Choosing sigma: choosing-sigma.md
      - Fields from other frameworks: interop.md
      - File formats and frames: formats-and-frames.md
      - Scaling out: scaling.md
      - Applications: applications.md
      - Reproducing the paper: reproducing-the-paper.md
  - Reference:
      - CLI reference: cli-reference.md
      - Python API: python-api.md
      - API reference: api-reference.md
      - Exit codes: exit-codes.md
      - Glossary: glossary.md
  - Results:
      - Benchmarks: benchmarks.md
      - Design notes: design-notes.md
  - Help:
      - Troubleshooting: troubleshooting.md
      - Changelog: changelog.md
      - Citing: citation.md
  - Architecture: architecture.md
