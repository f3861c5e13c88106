site_name: dyna_geom
site_description: Geometry-vision layers for self-supervised depth in dynamic scenes (PyTorch + Kornia), and a runnable Dyna-DepthFormer.
repo_name: dyna_geom
docs_dir: docs
strict: true
# a link to a missing heading fails the strict build too
validation:
  anchors: warn

theme:
  name: material
  font: false          # no request to Google Fonts: the site builds and reads offline
  features:
    - navigation.sections
    - content.code.copy
  palette:
    - scheme: default

# docs/_hooks.py adds pages written by other parts of the project (docs/layers.md) to the nav
# only once they exist, so that a strict build never points at a missing file.
hooks:
  - docs/_hooks.py

exclude_docs: |
  /_hooks.py
  /_griffe_ext.py
  /figures/make_figures.py

nav:
  - Home: index.md
  - Getting started: getting-started.md
  - Conventions: conventions.md
  - Architecture: architecture.md
  - Using single layers: single-layers.md
  - Training on KITTI and Cityscapes: training.md
  - Photometric pose alignment: alignment.md
  - Evaluation protocols: evaluation.md
  - Predicting from Python: predictor.md
  - Parity with the references: parity.md
  - API reference: api.md
  - Benchmarks: benchmarks.md
  - Results: results.md
  - "Study: the pose from geometry": studies/pose-from-geometry.md
  - "Study: depth gates": studies/depth-gates.md
  - "Study: structure per step": studies/structure-levers.md
  - "Study: the motion field, rung by rung": studies/motion-field.md
  - "Study: precision and speed": studies/precision-and-speed.md
  - "Study: earlier presets": studies/earlier-presets.md
  - Changelog: changelog.md

markdown_extensions:
  - admonition
  - attr_list
  - md_in_html
  - tables
  - toc:
      permalink: true
  - pymdownx.details
  - pymdownx.superfences
  - pymdownx.highlight
  - pymdownx.inlinehilite
  - pymdownx.snippets:
      base_path: [!relative $config_dir]
      check_paths: true

plugins:
  - search
  - mkdocstrings:
      default_handler: python
      handlers:
        python:
          paths: [.]
          options:
            extensions:
              - docs/_griffe_ext.py:RstToMarkdown   # Example: -> Examples:, reST roles -> code
            docstring_style: google
            docstring_options:
              warn_unknown_params: false   # "height, width: ..." documents two parameters at once
              warn_missing_types: false    # types live in the signatures' annotations
              returns_multiple_items: false  # Returns: is prose (one description), as STYLE writes it
            docstring_section_style: list
            show_root_heading: true
            show_root_full_path: true
            show_source: false
            show_signature_annotations: true
            separate_signature: true
            members_order: source
            merge_init_into_class: true
            filters: ["!^_"]
            heading_level: 2
