site_name: res_core
site_description: Fast, exact RES targets (Regularized Softmax deep multi-agent Q-learning) for PyMARL-family learners, and a thin training loop
docs_dir: docs
site_dir: site
strict: true

theme:
  name: material
  features:
    - navigation.sections
    - navigation.top
    - search.highlight
    - content.code.copy

# The run reports under results/ are reached from results.md's links, not the nav; saying so keeps
# the build's output short (mkdocs otherwise lists every one of them on each build).
not_in_nav: |
  /results/

nav:
  - Home: index.md
  - Installation: installation.md
  - The operators: operators.md
  - The drop-in for PyMARL, pymarl2 and EPyMARL: drop-in.md
  - RES for TorchRL and BenchMARL: benchmarl.md
  - Training: training.md
  - Environments: environments.md
  - Sweeps, reports and analyses: sweeps.md
  - Reading the value-bias figures: value-bias.md
  - Results: results.md
  - Benchmarks: benchmarks.md
  - Contributing:
      - Layout and how to extend: contributing.md
      - Checking the native code: contributing-native.md
  - API reference:
      - The operator library: reference/library.md
      - The experiment app: reference/app.md

markdown_extensions:
  - admonition
  - tables
  - toc:
      permalink: true
  - pymdownx.arithmatex:
      generic: true
  - pymdownx.highlight
  - pymdownx.superfences

plugins:
  - search
  - mkdocstrings:
      handlers:
        python:
          paths: [python]
          options:
            docstring_style: google
            docstring_options:
              # Our docstrings name several parameters on one line ("logits, values: ..."): render
              # them as written instead of warning that they are not one name each.
              warn_unknown_params: false
              warn_missing_types: false
              warnings: false
            show_source: false
            show_root_heading: true
            show_signature_annotations: true
            separate_signature: true
            members_order: source
            merge_init_into_class: true
            show_if_no_docstring: false

validation:
  nav:
    omitted_files: info
  links:
    not_found: warn
    anchors: warn
    unrecognized_links: warn
