site_name: needle-opt
site_description: Planning, smoothing and closed-loop control of bevel-tip steerable needles steered by duty-cycled rotation
docs_dir: docs
site_dir: site
strict: true
theme:
  name: readthedocs
  navigation_depth: 3
exclude_docs: |
  *.py
  __pycache__/
hooks:
  - docs/hooks.py
validation:
  nav:
    omitted_files: warn
    not_found: warn
  links:
    not_found: warn
    anchors: warn
    unrecognized_links: warn
markdown_extensions:
  - toc:
      permalink: true
  - tables
  - admonition
  - attr_list
  - md_in_html
plugins:
  - search
  - autorefs
  - mkdocstrings:
      default_handler: python
      handlers:
        python:
          paths: [.]
          options:
            docstring_style: numpy
            docstring_section_style: table
            show_source: false
            show_root_heading: true
            show_root_full_path: true
            show_symbol_type_heading: true
            show_signature_annotations: false
            separate_signature: false
            members_order: source
            filters: ["!^_"]
            merge_init_into_class: true
            heading_level: 2
            show_if_no_docstring: false
# Pages of docs/guide/ and docs/results/ not listed here are appended to their section by docs/hooks.py.
nav:
  - Home: index.md
  - Getting started: getting-started.md
  - User guide:
      - Scenes and anatomy: guide/scenes-and-anatomy.md
      - Planning: guide/planning.md
      - Smoothing: guide/smoothing.md
      - The closed loop: guide/closed-loop.md
      - Studies: guide/studies.md
  - Conventions: conventions.md
  - How the defaults were chosen: defaults.md
  - Results:
      - results/index.md
  - Reference:
      - Command line: reference/cli.md
      - API:
          - needle_opt: reference/api/needle_opt.md
          - needle_opt.model: reference/api/model.md
          - needle_opt.world: reference/api/world.md
          - needle_opt.estimation: reference/api/estimation.md
          - needle_opt.loop: reference/api/loop.md
          - needle_opt.experiments: reference/api/experiments.md
          - needle_opt.app: reference/api/app.md
          - rrt: reference/api/rrt.md
          - mpc: reference/api/mpc.md
  - Architecture: architecture.md
