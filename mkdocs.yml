# The docs site: `make docs` (mkdocs build --strict) writes it into site/.
# docs/hooks.py fills the benchmark tables and the CLI reference from the repository at build time.
site_name: mjcbf
site_description: Control Barrier Function safety filters for robots simulated in MuJoCo
docs_dir: docs
site_dir: site
strict: true
exclude_docs: |
  hooks.py
  __pycache__/

hooks:
  - docs/hooks.py

theme:
  name: material
  features:
    - navigation.sections
    - navigation.top
    - content.code.copy
    - toc.follow

nav:
  - Home: index.md
  - Getting started: getting_started.md
  - The paper reproduced:
      - Scenarios and figures: paper.md
      - Errata of the paper: errata.md
  - Whole-body safety on your own robot:
      - Your robot, your obstacles: wholebody.md
      - Whole-body geometry: geometry.md
  - Guarantees and their scope:
      - At a glance: scope.md
      - What each condition certifies: guarantees.md
      - The sampled-data condition: sampled_data.md
      - Torque limits and the braking shield: torque_limits.md
  - Safe RL: safe_rl.md
  - Benchmarks: benchmarks.md
  - Reference:
      - Command line: cli.md
      - Python API: api.md

markdown_extensions:
  - admonition
  - attr_list
  - tables
  - toc:
      permalink: true
  - pymdownx.details
  - pymdownx.superfences
  - pymdownx.highlight:
      use_pygments: true

plugins:
  - search
  - mkdocstrings:
      default_handler: python
      handlers:
        python:
          paths: [.]
          options:
            docstring_style: google
            # A few Args entries document several parameters on one line ("a, b, c: as for
            # CBFFilter"); griffe would report each as an unknown, untyped parameter.
            docstring_options:
              warn_unknown_params: false
              warn_missing_types: false
            show_source: false
            show_root_heading: true
            show_root_full_path: false
            show_symbol_type_heading: true
            members_order: source
            merge_init_into_class: true
            separate_signature: true
            show_signature_annotations: true
            signature_crossrefs: false
            filters: ["!^_"]
            heading_level: 2

validation:
  omitted_files: warn
  absolute_links: warn
  unrecognized_links: warn
  anchors: warn
use_directory_urls: false
