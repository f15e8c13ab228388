site_name: unicycle-env
site_description: >-
  Torque-limited unicycle worlds with limited, noisy, delayed sensing and the bounded avoidance
  law of Rodríguez-Seda et al. as a safety shield, for Gymnasium, PettingZoo and
  Stable-Baselines3.
docs_dir: docs
site_dir: site
strict: true
exclude_docs: |
  *.py
validation:
  omitted_files: warn
  absolute_links: warn
  unrecognized_links: warn
  anchors: warn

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
        icon: material/brightness-7
        name: Dark mode
    - scheme: slate
      toggle:
        icon: material/brightness-4
        name: Light mode

markdown_extensions:
  - admonition
  - attr_list
  - md_in_html
  - tables
  - toc:
      permalink: true
  - pymdownx.details
  - pymdownx.highlight
  - pymdownx.superfences
  - pymdownx.snippets:
      base_path: ["."]
      check_paths: true

plugins:
  - search
  - mkdocstrings:
      handlers:
        python:
          paths: ["."]
          options:
            docstring_style: google
            docstring_options:
              warn_unknown_params: false
              warn_missing_types: false
            extensions:
              - docs/griffe_rest.py:RestRoles
            show_source: false
            members_order: source
            heading_level: 2

nav:
  - Home: index.md
  - Getting started: getting-started.md
  - Environments: environments.md
  - Safety filters: safety.md
  - Scenarios and sensing: scenarios.md
  - Evaluation and metrics: evaluation.md
  - Certification: certification.md
  - Liveness: liveness.md
  - Training: training.md
  - Performance: performance.md
  - The paper:
    - Reproduction and readings: paper.md
    - Errata: errata.md
  - Extension points: extending.md
  - Development and tests: development.md
  - Results:
    - "CBF study: every row": cbf-study/compare.md
    - "Liveness: every table": liveness/compare.md
    - "Liveness: certify with the resolution": liveness/certify-tracking-resolve.md
    - "The residual team: every metric": marl/team-compare.md
    - "MAPPO from scratch: every metric": marl/compare.md
    - "SuperSuit + SB3": supersuit.md
  - Changelog: changelog.md
  - API reference:
    - api/index.md
    - unicycle_env:
      - api/unicycle_env.params.md
      - api/unicycle_env.dynamics.md
      - api/unicycle_env.sensing.md
      - api/unicycle_env.trajectories.md
      - api/unicycle_env.actions.md
      - api/unicycle_env.rewards.md
      - api/unicycle_env.tracking.md
      - api/unicycle_env.envs.single.md
      - api/unicycle_env.envs.multi.md
      - api/unicycle_env.envs.vector.md
      - api/unicycle_env.envs.shield.md
      - api/unicycle_env.envs.torchrl_env.md
      - api/unicycle_env.world.md
      - api/unicycle_env.scenarios.md
    - unicycle_env.safety:
      - api/unicycle_env.safety.base.md
      - api/unicycle_env.safety.avoidance.md
      - api/unicycle_env.safety.avoidance_filter.md
      - api/unicycle_env.safety.cbf.md
      - api/unicycle_env.safety.design.md
      - api/unicycle_env.safety.neighbours.md
    - unicycle_env.agents:
      - api/unicycle_env.agents.base.md
      - api/unicycle_env.agents.tracking.md
      - api/unicycle_env.agents.resolve.md
      - api/unicycle_env.agents.navigate.md
      - api/unicycle_env.agents.learned.md
      - api/unicycle_env.agents.residual.md
      - api/unicycle_env.agents.named.md
      - api/unicycle_env.agents.registry.md
    - unicycle_env.train:
      - api/unicycle_env.train.metrics.md
      - api/unicycle_env.train.plugins.md
      - api/unicycle_env.train.evaluate.md
      - api/unicycle_env.train.certify.md
      - api/unicycle_env.train.compare.md
      - api/unicycle_env.train.sweep.md
      - api/unicycle_env.train.lagrangian.md
      - api/unicycle_env.train.distributed.md
