site_name: tabjax
site_description: A JAX batch simulator for robustness studies of a tendon-sheath actuated bending tip under adaptive fuzzy sliding-mode control
docs_dir: docs
strict: true

theme:
  name: material
  features:
    - navigation.sections
    - content.code.copy

nav:
  - Overview: index.md
  - Model and open choices: model.md
  - The input channel: channel.md
  - Your own controller, friction, stage: extending.md
  - "Recipe: my robot's rate": recipe_my_robot.md
  - Comparators from the literature: comparators.md
  - Sweep definition files: sweeps.md
  - Analysing results (pandas, xarray, Parquet): results.md
  - Studies:
      - The paper reproduced: paper.md
      - Gain refinement: tune.md
      - Worst case and sensitivities: worst.md
      - Stability margins: margins.md
      - Equal comparison: compare.md
      - Identify the model from logs: identify.md
      - Rare failure probabilities: rare.md
  - Notebooks:
      - Paper reproduction: notebooks/01_paper_reproduction.ipynb
      - Robustness sweeps: notebooks/02_robustness_sweeps.ipynb
      - Gain tuning: notebooks/03_gain_tuning.ipynb
      - Margins: notebooks/04_margins.ipynb
      - Your own controller: notebooks/05_your_own_controller.ipynb
      - Identify, then sweep: notebooks/06_identify_then_sweep.ipynb
  - Architecture: architecture.md
  - Performance: performance.md
  - Testing: testing.md
  - API reference: api.md

# Pages link to each other only; files of the repository (results/, sweeps/, tests/) are named
# as code, since they are not part of the site.
validation:
  omitted_files: warn
  absolute_links: warn
  unrecognized_links: warn
  anchors: warn

markdown_extensions:
  - admonition
  - tables
  - toc:
      permalink: true
  - pymdownx.superfences
  - pymdownx.highlight
  - pymdownx.inlinehilite

plugins:
  - search
  # the notebooks (docs/notebooks links to notebooks/, committed without outputs) are executed at
  # every build, with their figures; TABJAX_QUICK=1 in the environment runs them small.
  # allow_errors: false fails the build on a cell's error; cache: false, since the cache's key is
  # the notebook's text and not the tabjax code it runs
  - mkdocs-jupyter:
      include: ["*.ipynb"]
      execute: true
      allow_errors: false
      cache: false
      include_source: false
  - mkdocstrings:
      default_handler: python
      handlers:
        python:
          paths: [.]
          options:
            docstring_style: google
            show_source: false
            show_root_heading: true
            show_root_full_path: true
            show_signature_annotations: false
            members_order: source
            filters: ["!^_"]
            heading_level: 2
