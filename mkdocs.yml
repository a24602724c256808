site_name: jaxhydro
site_description: Differentiable simulation and robust tuning of electrohydraulic excavator axes in JAX
docs_dir: docs
strict: true
validation:
  links:
    anchors: warn
    unrecognized_links: warn
exclude_docs: |
  _hooks.py
hooks:
  - docs/_hooks.py
theme:
  name: readthedocs
  highlightjs: true
markdown_extensions:
  - toc:
      permalink: true
  - tables
  - admonition
  - pymdownx.superfences
plugins:
  - search
  - mkdocstrings:
      default_handler: python
      handlers:
        python:
          paths: [.]
          options:
            docstring_style: null
            force_inspection: true
            members_order: source
            show_source: false
            show_root_heading: true
            show_root_full_path: true
            show_submodules: false
            filters: ["!^_"]
            show_signature_annotations: false
            separate_signature: true
            heading_level: 2
nav:
  - Home: index.md
  - Model: model.md
  - Parameters: parameters.md
  - Simulation: simulation.md
  - Sweeps and worst case: sweeps.md
  - Tuning: tuning.md
  - Identification: identification.md
  - Arm: arm.md
  - Notebooks: notebooks.md
  - Performance: performance.md
  - Design notes: design.md
  - API:
      - jaxhydro: api/jaxhydro.md
      - jaxhydro.plant: api/plant.md
      - jaxhydro.control: api/control.md
      - jaxhydro.loop: api/loop.md
      - jaxhydro.batch: api/batch.md
      - jaxhydro.estimation: api/estimation.md
      - jaxhydro.arm: api/arm.md
      - jaxhydro.io: api/io.md
      - tuning: api/tuning.md
