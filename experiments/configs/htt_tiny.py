"""Tiny config for tests: every mechanism of htt_paper.py at toy size."""

from experiments.configs import htt_paper


def get_config(arg=None):
  del arg
  c = htt_paper.get_config()
  c.model.dim = 48
  c.model.num_heads = 3
  c.model.mlp_ratio = 2.0
  c.model.image_size = 32
  c.model.optical_encoder_depth = 1
  c.model.taxel_encoder_depth = 1
  c.model.trunk_depth = 1
  c.model.decoder_depth = 1
  c.model.predictor_depth = 1
  c.batch_size = 4
  c.total_steps = 200
  c.optim.peak_lr = 1e-3
  c.optim.warmup_steps = 10
  c.align_hold_steps = 0
  c.align_ramp_steps = 20
  c.data.preset = "tiny"
  c.log_every = 5
  c.checkpoint_every = 5
  c.keep_checkpoints = 2
  c.figure_every = 0
  return c
