site_name: kornia-lk
site_description: Robust dense image alignment (inverse-compositional Lucas-Kanade) over any feature pyramid, built on Kornia
docs_dir: docs
site_dir: site
strict: true
exclude_docs: |
  *.py

theme:
  name: material
  features:
    - navigation.sections
    - navigation.top
    - content.code.copy
    - toc.follow
  palette:
    - scheme: default
      primary: indigo
      toggle:
        icon: material/brightness-7
        name: Dark mode
    - scheme: slate
      primary: indigo
      toggle:
        icon: material/brightness-4
        name: Light mode

nav:
  - Home: index.md
  - Conventions: conventions.md
  - Algorithm: algorithm.md
  - Extending: extending.md
  - Command line: cli.md
  - Benchmarks: benchmarks.md
  - "Lighting: RGB vs SIFT vs VGG-16": lighting.md
  - "Convergence basins": basins.md
  - "Mosaicing: rotation tracking and panoramas": mosaic.md
  - "Quality and planar tracking": tracking.md
  - "Channel selection": selection.md
  - "Fine-tuning features": training.md
  - "Viewpoint change": viewpoint.md
  - "Torchvision backbones": backbones.md
  - "Running on a GPU": gpu.md
  - API reference:
      - kornia_lk: api/index.md
      - kornia_lk.lk: api/lk.md
      - kornia_lk.schedule: api/schedule.md
      - kornia_lk.prepared: api/prepared.md
      - kornia_lk.prewarp: api/prewarp.md
      - kornia_lk.roi: api/roi.md
      - kornia_lk.masks: api/masks.md
      - kornia_lk.sizes: api/sizes.md
      - kornia_lk.checks: api/checks.md
      - kornia_lk.result: api/result.md
      - kornia_lk.visualize: api/visualize.md
      - kornia_lk.warps: api/warps.md
      - kornia_lk.pyramids: api/pyramids.md
      - kornia_lk.weights: api/weights.md
      - kornia_lk.evaluation: api/evaluation.md
      - kornia_lk.mosaic: api/mosaic.md
      - kornia_lk.tracking: api/tracking.md
      - kornia_lk.quality: api/quality.md
      - kornia_lk.selection: api/selection.md
      - kornia_lk.training: api/training.md
      - kornia_lk.robust: api/robust.md
      - kornia_lk.solver: api/solver.md
      - kornia_lk.geometry: api/geometry.md
      - kornia_lk.io: api/io.md
      - kornia_lk.cli: api/cli.md

markdown_extensions:
  - admonition
  - attr_list
  - md_in_html
  - tables
  - toc:
      permalink: true
  - pymdownx.details
  - pymdownx.highlight
  - pymdownx.inlinehilite
  - pymdownx.superfences

plugins:
  - search
  - mkdocstrings:
      default_handler: python
      handlers:
        python:
          paths: [.]
          options:
            extensions:
              - docs/griffe_roles.py:SphinxRoles
            docstring_style: google
            docstring_options:
              # **options and a few duck-typed parameters are documented in prose, not annotated.
              warn_missing_types: false
            docstring_section_style: table
            show_source: false
            show_root_heading: true
            show_root_full_path: true
            show_symbol_type_heading: true
            show_signature_annotations: true
            separate_signature: true
            members_order: source
            merge_init_into_class: true
            filters: ["!^_", "!^extra_repr$"]
            heading_level: 2
