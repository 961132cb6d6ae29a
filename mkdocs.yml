site_name: kin-panda
site_description: Tune SAC and PPO with Optuna's TPE on a kinematic Franka Panda reach task
docs_dir: docs
site_dir: site
strict: true
hooks:
  - docs/hooks.py
exclude_docs: |
  hooks.py
theme:
  name: material
  features:
    - navigation.sections
    - content.code.copy
nav:
  - Home: index.md
  - The protocol: protocol.md
  - The task: task.md
  - The agents: agents.md
  - The runner: runner.md
  - Tuning: tuning.md
  - The report: report.md
  - Benchmarks: benchmarks.md
  - Performance notes: performance.md
  - Bad input: bad-input.md
  - Notebooks:
      - The arm and the task: notebooks/01_arm_and_task.ipynb
      - PPO from the inside: notebooks/02_ppo_from_the_inside.ipynb
      - SAC from the inside: notebooks/03_sac_from_the_inside.ipynb
      - Tuning with TPE: notebooks/04_tuning_with_tpe.ipynb
  - API: api.md
  - Installing: install.md
  - What is where: layout.md
markdown_extensions:
  - tables
  - admonition
  - pymdownx.highlight
  - pymdownx.superfences
plugins:
  - search
  - mkdocs-jupyter:
      execute: true  # the notebooks are stored without outputs: run them for their plots
      allow_errors: false
      include_source: true
      include: ["*.ipynb"]  # not docs/hooks.py: mkdocs-jupyter takes *.py too by default
      # MathJax from the site itself (docs/hooks.py copies it there): every notebook page
      # is two folders deep (notebooks/<name>/)
      custom_mathjax_url: "../../assets/mathjax/MathJax.js?config=TeX-AMS-MML_HTMLorMML-full,Safe,local/kin-panda"
  - mkdocstrings:
      handlers:
        python:
          options:
            show_source: false
            docstring_style: sphinx
            show_root_heading: true
            heading_level: 3
