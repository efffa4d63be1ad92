"""CPU default: the paper's design scaled to pretrain a useful backbone on 2 cores (about twice the 64-px job's 10 min).

Same sensors, pairs, D = 192 with 3 heads, mask ratios and optimiser as htt_paper.py; smaller
images (96 px: 2 x 36 tubelets of 16 x 16 patches = 72 optical tokens) and shallower stacks so a
step of 64 paired samples takes about a second; the image size, MAE target, learning rate,
alignment schedule and a penalty on the taxel encoders' output depart from the paper where issue
18 measured it pays (below). See
BUILD_NOTES.md.
"""

from experiments.configs import htt_paper


def get_config(arg=None):
  del arg
  c = htt_paper.get_config()
  # 96 px, not 64 (E24, 3 seeds): the small store's 72 x 96 frames without the 96 -> 64
  # downsampling, and 72 optical tokens instead of 32 (MAE leaves 18 visible, not 8). Linear
  # mean-pool classification over random weights of the same size: 9DTact +8.6 points (64 px:
  # +4.8), GSMini +14.0 (+11.3), Xela +3.9 (+3.3), TAC-02 +5.0 (+6.1); force better than random
  # weights on all four. Cost: 1.9x the step in both phases (the job ~twice as long).
  c.model.image_size = 96
  c.model.optical_encoder_depth = 2
  c.model.taxel_encoder_depth = 1
  c.model.trunk_depth = 4
  c.model.decoder_depth = 1
  c.model.predictor_depth = 1
  # Summary heads (E17, 3 seeds): the pooled trunk tokens must predict the window's levels
  # linearly, so the linear force probe moved above random weights' on Xela, TAC-02 and GSMini
  # (+0.07 / +0.13 / +0.39 N) and to within 0.10 N of them on 9DTact (was 0.28 N worse);
  # classification moved -2.0 to +2.5 points.
  c.model.summary_heads = True
  # ... and they also predict the texture statistics of the patches the encoder saw (E19b at
  # 64 px, 3 seeds, linear mean-pool gap over random weights): classification +3.3 / +6.1 / +4.8 / +11.3
  # points (Xela / TAC-02 / 9DTact / GSMini; levels only: +4.5 / +3.9 / +4.9 / +4.1), force
  # better than random weights on all four (+0.16 / +0.13 / +0.08 / +0.24 N).
  c.model.summary_texture = "visible"
  # ... and, for taxel windows, the normal load's shape over the taxels seen (E27, 96 px, 3 seeds,
  # gap over random weights): Xela +6.4 points (without it +3.9), TAC-02 +8.4 (+5.0); optical
  # sensors level within their seed spread (9DTact +8.0 against +8.6, GSMini +13.1 against
  # +14.0); force better than random weights on all four (+0.17 / +0.10 / +0.16 / +0.27 N). The
  # object sits in how the load spreads over the grid, not in its level (E25). No extra cost.
  c.model.summary_load_shape = True
  c.batch_size = 64
  # The paper's literal objective and schedule (htt_paper.py) at 450 steps gave a backbone barely
  # better than random weights (BUILD_NOTES, issue 18). Measured levers, kept here:
  # - norm-pix off: the target keeps each patch's level and scale, which carry the load (E1);
  # - peak lr 1e-3 (E6) and more MAE steps: 1,800 MAE-only steps put optical classification
  #   +8 (9DTact) / +7 (GSMini) points above random weights over 3 seeds, +2 / +3 at 450 (E9, E6);
  # - alignment only in a short last phase: late alignment read out as MAE alone did (E10), and
  #   a step with alpha > 0 costs 2.6 steps at alpha = 0, so the run stays short (~10 min at 64 px).
  c.mae_norm_pix_families = ()
  # - the taxel encoders' output kept small (E32, 3 pretraining x 3 finetuning seeds): 0.01 x the
  #   mean square of their tokens added to the taxel MAE losses. Without it their outputs grow to
  #   2.3x a random init's norm and finetuned force starts slower than from random weights (E31);
  #   with it they end at 0.7x, and finetuned 3-D MAE at lr 1e-3 is Xela 0.516 N, TAC-02 0.597
  #   (without: 0.633 / 0.808; Scratch 0.625 / 0.698). Linear read-outs level but TAC-02's
  #   classification, likely a few points lower (same-machine controls split: -6.4 and +1.2).
  #   0.003 keeps the norm at random's and TAC-02 force no better than Scratch.
  c.mae_encoder_l2_weight = 0.01
  c.optim.peak_lr = 1e-3
  c.total_steps = 1500
  c.optim.warmup_steps = 50
  c.align_hold_steps = 1300  # MAE alone, then alpha ramps to 0.1 and holds for the last 100 steps
  c.align_ramp_steps = 100
  # - the alignment phase gets its own warm-up and cosine (E33): at the first cosine's tail
  #   (lr 5e-5 -> 3e-6) its 200 steps carried 0.025 % of the run's alpha-weighted learning
  #   rate; restarted to 3e-4 over the ramp, the alignment loss of its last 50 steps is 0.09
  #   instead of 0.20 and the MAE losses level. HTT still finetunes as MAE does (3 seeds, every
  #   cell inside the seed spread, at alpha 0.1 and 1): the alignment moves the trunk by < 1 %.
  c.optim.restart_step = c.align_hold_steps  # a value, not a reference: override both together
  c.optim.restart_peak_lr = 3e-4
  c.optim.restart_warmup_steps = c.align_ramp_steps
  c.data.preset = "small"
  c.log_every = 50
  c.checkpoint_every = 250
  c.figure_every = 500
  return c
