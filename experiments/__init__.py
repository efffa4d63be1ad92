"""The programs, and the libraries only programs need.

  pretrain, export, probe, adapt, reproduce, inspect, model_summary   `python -m experiments.<name>`
  configs/     ml_collections configs: htt_paper (the paper's numbers), htt_cpu, htt_tiny
  training/    the pretraining loop, checkpoints, sharding, metrics, figures
  evaluation/  probes, reproduction, adaptation
  policy/      tactile policies (Q4): ACT-style behaviour cloning and batched rollouts in
               data_pipelines.envs, `python -m experiments.policy`
  runtime/     host allocator, atomic files

Imports `data_pipelines` and `htt_jax`, never `benchmarks`.
"""
