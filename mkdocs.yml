site_name: hnf
site_description: Accurate derivatives (normals, curvature) for hybrid neural fields
docs_dir: docs
site_dir: site
theme:
  name: material
  features:
    - navigation.sections
    - content.code.copy
markdown_extensions:
  - tables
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
  - Commands: commands.md
  - Choosing sigma: choosing-sigma.md
  - Python API: python-api.md
  - File formats and frames: formats-and-frames.md
  - Fields from other frameworks: interop.md
  - Reproducing the paper: reproducing-the-paper.md
  - Benchmarks: benchmarks.md
  - Applications: applications.md
  - Scaling out: scaling.md
  - Exit codes: exit-codes.md
  - Architecture: architecture.md
