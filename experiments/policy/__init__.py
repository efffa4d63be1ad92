"""Policies from tactile embeddings (the paper's Q4): behaviour cloning of an ACT-style policy on
the scripted expert's demonstrations in `data_pipelines.envs`, under four observation conditions.

  act       the policy: transformer over observation tokens -> a chunk of K actions (no CVAE)
  data      observation features per condition (qpos, wrench, HTT / random-init embeddings),
            demonstrations -> training chunks, normalisation
  train     behaviour cloning: L1 on the chunk, padding masked, AdamW, one jitted step
  rollout   batched closed-loop episodes with ACT's temporal ensembling
  report    result.json / result.md (success mean ± std, failure modes) and frame strips
  run       the whole table for one task (`python -m experiments.policy`)
"""
