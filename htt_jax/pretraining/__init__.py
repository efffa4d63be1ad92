"""The objective and the one jitted pretraining step.

  losses           MAE reconstruction and cross-sensor alignment losses
  schedules        learning-rate and alpha schedules
  optimizer        AdamW with the paper's decay mask
  train_step       train_step(state, batch, rng) -> (state, metrics), every sensor and pair
  flops            analytic FLOPs of a step (for MFU)
  synthetic_batch  a batch of the step's shapes without a store (benchmarks, model summary)
"""
