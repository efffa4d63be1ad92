"""CPU default: the paper's design scaled to pretrain a useful backbone on 2 cores in ~10 minutes.

Same sensors, pairs, D = 192 with 3 heads, mask ratios, objective, schedule shape and optimiser
as htt_paper.py; smaller images (64 px: 2 x 16 tubelets of 16 x 16 patches = 32 optical tokens)
and shallower stacks so a step of 64 paired samples takes well under a second. See BUILD_NOTES.md.
"""

from experiments.configs import htt_paper


def get_config(arg=None):
  del arg
  c = htt_paper.get_config()
  c.model.image_size = 64
  c.model.optical_encoder_depth = 2
  c.model.taxel_encoder_depth = 1
  c.model.trunk_depth = 4
  c.model.decoder_depth = 1
  c.model.predictor_depth = 1
  c.batch_size = 64
  # 450 steps: the whole main job (data generation ~3.3 min + training) fits ~10 minutes on 2
  # cores; in a 1,000-step run of this config the optical MAE losses went 0.77 -> 0.75 (mean of
  # both sensors) from step 450 to step 1,000 (BUILD_NOTES "CPU default config").
  c.total_steps = 450
  c.optim.warmup_steps = 50
  c.align_hold_steps = 50  # MAE alone first, then ramp alpha (paper's phased schedule, scaled)
  c.align_ramp_steps = 150
  c.data.preset = "small"
  c.log_every = 25
  c.checkpoint_every = 150
  c.figure_every = 150
  return c
