# The documentation site: the guide (docs/*.md) and an API reference generated from the
# docstrings by mkdocstrings. `mkdocs build --strict` (tests/test_docs_build.py) fails on a
# broken link, a missing page or a docstring mkdocstrings cannot read. Extra: docs.
site_name: sb3-incrl
site_description: Incremental tabular reinforcement learning for dynamic environments, as a Stable-Baselines3 plugin
docs_dir: docs
strict: true
exclude_docs: |
  griffe_layout.py

nav:
  - Home: index.md
  - User guide:
      - TabularQ and the planners: guide/tabular_q.md
      - "Adaptation: IncrementalAdapt": guide/adaptation.md
      - "Adaptation strategies: objects, presets, costs": adaptation.md
      - Worlds and drifts: guide/worlds.md
      - Configs, train, enjoy, rl-zoo3: configs.md
      - TensorBoard: tensorboard.md
  - Experiments:
      - Experimental protocol: protocol.md
      - Reproducing the paper: reproduce.md
      - The warehouse: warehouse.md
      - Which method when the world changes: benchmark.md
      - "Generated worlds: sb3-incrl benchmark --suite generated": generated_benchmark.md
      - "Statistical change test (stochastic worlds, noisy rewards)": drift_tests.md
      - NS-Gym worlds: nsgym.md
      - "NS-Gym's own evaluation, the learners as its agents": nsgym_eval.md
      - "LoCA and LoCA2, against the reference code": loca.md
      - MiniGrid worlds: minigrid.md
      - "Scale: large worlds, local and online detection": scale.md
      - "Updates as far as values move, detectors that stop on a stall": propagation.md
      - "Design notes (measurements behind the code)": design.md
      - Published tables: results.md
      - "Reliability: faults, long runs, properties": reliability.md
  - API reference:
      - sb3_incrl: api/sb3_incrl.md
      - sb3_incrl.core: api/core.md
      - sb3_incrl.envs: api/envs.md
      - sb3_incrl.experiments: api/experiments.md

validation:
  omitted_files: info
  absolute_links: warn
  unrecognized_links: warn
  anchors: warn

plugins:
  - search
  - mkdocstrings:
      default_handler: python
      handlers:
        python:
          paths: [.]
          options:
            extensions:
              - docs/griffe_layout.py:InstalledLayout
            docstring_style: sphinx
            show_source: false
            show_root_heading: true
            show_root_full_path: true
            members_order: source
            filters: ["!^_"]
            merge_init_into_class: true
            separate_signature: true
            show_signature_annotations: true
            heading_level: 2

markdown_extensions:
  - admonition
  - toc:
      permalink: true
