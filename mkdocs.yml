site_name: fdtorchrl
site_description: Adapt frozen generative robot policies from human interventions in their noise space (FlowDAgger), on TorchRL.
docs_dir: docs
exclude_docs: hooks.py
hooks:
  - docs/hooks.py  # the docstrings' Sphinx roles shown as plain code
# `mkdocs build --strict` (.ci/docs): every warning fails, pages missing from the nav and broken links included
strict: true
validation:
  omitted_files: warn
  not_found: warn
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

watch:
  - fdtorchrl
  - benchmarks/README.md
  - benchmarks/results

markdown_extensions:
  - admonition
  - tables
  - toc:
      permalink: true
  - pymdownx.highlight
  - pymdownx.superfences
  - pymdownx.snippets:
      # the benchmark pages include benchmarks/README.md and benchmarks/results/*.md, never copies
      base_path: [!relative $config_dir]
      check_paths: true

plugins:
  - search
  - mkdocstrings:
      handlers:
        python:
          paths: [.]
          options:
            docstring_style: google
            # the docstrings are Google-style with Sphinx roles (:class:`~x.y`) inside, rendered as written;
            # parameters are typed in signatures, not in docstrings, and `a, b:` documents two at once
            docstring_options:
              warn_missing_types: false
              warn_unknown_params: false
            show_source: false
            show_root_heading: true
            heading_level: 2
            members_order: source
            filters: ["!^_"]
            show_if_no_docstring: false
            merge_init_into_class: true
            separate_signature: true
            show_signature_annotations: false
            signature_crossrefs: false

nav:
  - Home: index.md
  - Getting started: getting-started.md
  - Concepts: concepts.md
  - How-to:
      - Your own base and env: how-to/own-base-and-env.md
      - LeRobot policies: how-to/lerobot.md
      - The operator console: how-to/console.md
      - Interventions reported by the env (gym-hil): how-to/env-interventions.md
      - Cameras and multi-modal observations: how-to/observations.md
      - gym-hil's Panda tasks: how-to/gym-hil.md
      - A generalist base: how-to/generalist.md
      - Scale out (workers, Ray): how-to/scale-out.md
      - On a GPU: how-to/gpu.md
      - Extend (algorithm, loss, inverter, operator, plugin): how-to/extend.md
  - Operations:
      - Sessions, resume, export: operations/sessions.md
      - The trust model: operations/trust.md
  - Benchmarks:
      - What each measures: benchmarks/index.md
      - Latest results:
          - Adaptation gain: benchmarks/results/adaptation_gain.md
          - Adaptation gain (drop at 3): benchmarks/results/adaptation_gain_drop3.md
          - Operator console: benchmarks/results/console.md
          - Cross-family gain: benchmarks/results/cross_family.md
          - DDIM inversion: benchmarks/results/ddim_inversion.md
          - Evaluation throughput (assembly-v3): benchmarks/results/eval_throughput_assembly-v3.md
          - Generalist base: benchmarks/results/generalist_base.md
          - gym-hil pick-cube: benchmarks/results/hil.md
          - Generalist base (DDIM): benchmarks/results/generalist_base_ddim.md
          - Generalist base (tuning): benchmarks/results/generalist_base_tune.md
          - Integrity attack suite: benchmarks/results/integrity.md
          - Inversion downstream: benchmarks/results/inversion_downstream.md
          - Inversion methods: benchmarks/results/inversion_methods.md
          - LeRobot bases: benchmarks/results/lerobot.md
          - LeRobotDatasets out and in: benchmarks/results/lerobot_dataset.md
          - Lift DDIM: benchmarks/results/lift_ddim.md
          - Loop profile: benchmarks/results/loop_profile.md
          - Loop profile (sampling): benchmarks/results/loop_profile_sampling.md
          - Memory: benchmarks/results/memory.md
          - Method comparison: benchmarks/results/method_comparison.md
          - Method comparison (generalist base): benchmarks/results/method_comparison_generalist.md
          - Method comparison (quick): benchmarks/results/method_comparison_quick.md
          - Noise targets: benchmarks/results/noise_targets.md
          - Operator models: benchmarks/results/operator_models.md
          - Operator robustness: benchmarks/results/operator_robustness.md
          - Pixel bases: benchmarks/results/pixels.md
          - Pixel bases (what their features see): benchmarks/results/pixels_probe.md
          - Pretraining threads: benchmarks/results/pretrain_threads.md
          - Prior preservation: benchmarks/results/prior_preservation.md
          - Prior preservation (noise): benchmarks/results/prior_preservation_noise.md
          - Held-out erasure (ungated): benchmarks/results/erasure.md
          - Reliability: benchmarks/results/reliability.md
          - Scaling: benchmarks/results/scaling.md
          - World-action inversion: benchmarks/results/wam_inversion.md
  - Architecture: architecture.md
  - API reference:
      - Where each piece lives: reference/index.md
      - fdtorchrl: reference/fdtorchrl.md
      - fdtorchrl.algorithms: reference/algorithms.md
      - fdtorchrl.bounds: reference/bounds.md
      - fdtorchrl.checkpoints: reference/checkpoints.md
      - fdtorchrl.cli: reference/cli.md
      - fdtorchrl.collection: reference/collection.md
      - fdtorchrl.console: reference/console.md
      - fdtorchrl.data: reference/data.md
      - fdtorchrl.devices: reference/devices.md
      - fdtorchrl.envs: reference/envs.md
      - fdtorchrl.evaluation: reference/evaluation.md
      - fdtorchrl.experiment: reference/experiment.md
      - fdtorchrl.generalist: reference/generalist.md
      - fdtorchrl.inversion: reference/inversion.md
      - fdtorchrl.io: reference/io.md
      - fdtorchrl.keys: reference/keys.md
      - fdtorchrl.limits: reference/limits.md
      - fdtorchrl.logs: reference/logs.md
      - fdtorchrl.modules: reference/modules.md
      - fdtorchrl.objectives: reference/objectives.md
      - fdtorchrl.observations: reference/observations.md
      - fdtorchrl.operators: reference/operators.md
      - fdtorchrl.policies: reference/policies.md
      - fdtorchrl.pretrain: reference/pretrain.md
      - fdtorchrl.randomness: reference/randomness.md
      - fdtorchrl.registry: reference/registry.md
      - fdtorchrl.runs: reference/runs.md
      - fdtorchrl.session: reference/session.md
      - fdtorchrl.testing: reference/testing.md
      - fdtorchrl.workers: reference/workers.md
