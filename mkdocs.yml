site_name: sphjax
site_description: Differentiable weakly-compressible SPH for viscous shallow-depth sloshing, in JAX
docs_dir: docs
# The site is built into a temporary directory by CI (`mkdocs build --strict --site-dir DIR`);
# `mkdocs build` alone writes site/, which git ignores.
strict: true
exclude_docs: |
  hooks/

theme:
  name: material
  features:
    - navigation.sections
    - navigation.top
    - content.code.copy
    - search.highlight
  palette:
    - scheme: default
      toggle:
        icon: material/weather-night
        name: Dark mode
    - scheme: slate
      toggle:
        icon: material/weather-sunny
        name: Light mode

markdown_extensions:
  - admonition
  - attr_list
  - md_in_html
  - tables
  - toc:
      permalink: true
  - pymdownx.superfences
  - pymdownx.highlight
  - pymdownx.inlinehilite
  - pymdownx.details

plugins:
  - search
  - mkdocstrings:
      handlers:
        python:
          paths: [.]
          options:
            extensions:
              - docs/hooks/griffe_brackets.py
            # The docstrings are prose with unicode math and ``literals``, not sections:
            # no docstring style, so nothing in them is parsed as a section.
            docstring_style: null
            show_source: false
            show_root_heading: true
            show_root_full_path: false
            show_signature_annotations: true
            separate_signature: true
            members_order: source
            heading_level: 3
            merge_init_into_class: true
            filters: ["!^_"]

validation:
  omitted_files: warn
  absolute_links: warn
  unrecognized_links: warn
  anchors: warn

nav:
  - Home: index.md
  - Getting started: getting-started.md
  - User guide:
      - Running the tank: guide/run.md
      - Frequency sweeps: guide/sweep.md
      - Calibration: gradients.md
      - Export and animate: guide/export.md
      - Case files: guide/case-files.md
      - Resuming and checkpoints: guide/resume.md
      - Tank motion and loads: guide/motion-loads.md
      - Tuned liquid damper: guide/damper.md
  - API reference:
      - Overview: api/index.md
      - Running: api/run.md
      - Scenes and parameters: api/config.md
      - Sweeps: api/sweep.md
      - Gradients and calibration: api/calibration.md
      - Theory: api/theory.md
  - Validation and benchmarks:
      - Paper validation: validation.md
      - The paper's oil case: oil-runs.md
      - Sweeps (Fig. 4): sweeps.md
      - Loads: loads.md
      - The tank as a damper: damper.md
      - Speed against accuracy: speed-accuracy.md
      - Extremes and stabilisers: extremes.md
      - Engine benchmarks: benchmarks.md
      - Pair kernel: pair-kernel.md
      - "Gradients: accuracy and cost": gradient-checks.md
      - "Ensemble gradient table": ensemble-gradient.md
      - "Calibration: synthetic twins": calibration-twin.md
      - "Calibration against interFoam": calibration-interfoam.md
      - "Calibration: oil at H/dx = 12": calibration-oil.md
  - Model notes: model-notes.md
