"""HTT exactly as in the paper (appendix "Model and Training Details"); the one place its numbers live.

Usage: --config experiments/configs/htt_paper.py  (overrides: --config.batch_size=64, ...)
"""

import ml_collections


def get_config(arg=None):
  del arg
  c = ml_collections.ConfigDict()
  c.seed = 0
  # DESIGN §2: pairs A = (xela, dtact9), B = (tac02, gsmini); S = both directions of each.
  c.sensors = ("xela", "dtact9", "tac02", "gsmini")
  c.pairs = (("xela", "dtact9"), ("tac02", "gsmini"))

  c.model = ml_collections.ConfigDict()
  c.model.dim = 192  # appendix Architecture: "embedding dimension D=192"
  c.model.num_heads = 3  # appendix Architecture: "3 attention heads"
  c.model.mlp_ratio = 4.0  # not stated in the paper; the ViT/MAE default
  c.model.optical_encoder_depth = 3  # appendix Architecture: "visual-tactile encoders ... depth 3"
  c.model.taxel_encoder_depth = 2  # appendix Architecture: "taxel-sensor encoders have depth 2"
  c.model.trunk_depth = 9  # appendix Architecture: "shared transformer trunk has depth 9"
  c.model.decoder_depth = 3  # appendix Architecture: "encoders and decoders each have depth 3"
  c.model.predictor_depth = 3  # appendix Architecture: "cross-modal predictors each have depth 3"
  c.model.image_size = 224  # §4.1 / appendix Patching: "resized to 224 x 224"
  c.model.dtype_mm = "float32"  # compute dtype of matmuls; "bfloat16" on accelerators
  # Not in the paper (False): per-sensor linear heads from the mean of the visible trunk tokens
  # to the whole window's levels (optical: each token's mean; taxel: each channel's mean), their
  # MSE added to the sensor's MAE loss, so the pooled representation keeps the load linearly.
  c.model.summary_heads = False
  # Not in the paper ("none"): with the heads, texture statistics as well (optical: the mean patch
  # log amplitude spectrum; taxel: sorted channel levels and each channel's std), of the whole
  # window ("window") or of the patches the encoder saw ("visible").
  c.model.summary_texture = "none"
  # Not in the paper (False): with the texture, an optical head also predicts the radial power
  # spectrum of the grey image of the same patches (scales up to the whole image).
  c.model.summary_image_power = False
  # Not in the paper (False): with the texture, a taxel head also predicts the shape of the
  # normal load over the taxels seen (their sorted loads, standardised across taxels).
  c.model.summary_load_shape = False
  # Paper appendix Patching ("time"): a taxel token is 4 frames of every channel. "taxel": one
  # token per taxel ((x, y, z) over the window / taxel_time_tokens frames, on the taxel grid), so
  # MAE masks taxels and the trunk attends and pools over them.
  c.model.taxel_tokens = "time"
  c.model.taxel_time_tokens = 1
  # Paper appendix Patching (0: the registry's 16 x 16-pixel optical patches); a side in pixels
  # sets every optical sensor's patches (image_size must be a multiple of it).
  c.model.optical_patch_size = 0
  # Not in the paper (False): a layer norm at the end of every encoder E_i (DESIGN §3's encoder
  # is patch projection + positions + blocks), so the trunk sees each sensor's tokens at one scale.
  c.model.encoder_out_norm = False

  c.batch_size = 256  # appendix Optimization: "batch size 256 paired samples per step"
  c.total_steps = 50_000  # appendix Phased schedule: "A total of 50,000 training steps"

  c.optim = ml_collections.ConfigDict()
  c.optim.peak_lr = 3e-4  # appendix Optimization: "learning rate 3e-4"
  c.optim.init_lr = 3e-6  # appendix Optimization: "linear warmup ... from 3e-6"
  c.optim.end_lr = 3e-6  # appendix Optimization: "cosine decay back to 3e-6"
  c.optim.warmup_steps = 2_000  # appendix Optimization: "first 2,000 steps"
  c.optim.clip_norm = 1.0  # appendix Optimization: "Gradients are clipped at 1.0"
  c.optim.weight_decay = 0.05  # not in the paper: MAE's AdamW weight decay (DESIGN §5)
  c.optim.b1 = 0.9  # not in the paper: MAE's Adam betas (DESIGN §5)
  c.optim.b2 = 0.95  # not in the paper: MAE's Adam betas (DESIGN §5)
  # Not in the paper (0: one warm-up and cosine for the whole run): from step `restart_step` on,
  # a second warm-up (from the first schedule's value there to `restart_peak_lr` over
  # `restart_warmup_steps`) and cosine down to end_lr at total_steps, e.g. for a late alignment
  # phase that would otherwise train at the first cosine's tail (BUILD_NOTES, E33).
  c.optim.restart_step = 0
  c.optim.restart_peak_lr = 0.0
  c.optim.restart_warmup_steps = 0

  # Eq. (1): "norm(.)" -- each masked patch's target standardised by its own mean and variance
  # (MAE's norm-pix loss), for every sensor. A family left out reconstructs its patches as
  # they are (normalised per channel by the store's statistics only).
  c.mae_norm_pix_families = ("optical", "taxel")
  # §3 / appendix: a random mask over a window's tokens (tubelets masked independently).
  # True: the same patch positions masked at every time step (VideoMAE's tube masking).
  c.mae_tube_masking = False
  # Not in the paper (0): the fraction of a taxel sensor's taxels blanked, the same ones at every
  # time, in the visible tokens of its MAE pass; the masked tokens' targets keep them all, so the
  # encoder must infer a taxel's load from its neighbours. Measured at 0.5 (E12, BUILD_NOTES
  # issue 18): worse taxel features for both tasks, so it stays off.
  c.mae_taxel_drop = 0.0
  # Not in the paper (0): weight of a phase-blind term added to each optical sensor's MAE loss,
  # the MSE between the log amplitude spectra of the predicted and target masked patches
  # (`losses.spectral_loss`, after MaskFeat's and masked frequency modelling's targets).
  c.mae_spectral_weight = 0.0
  # Not in the paper (False): the summary heads' (model.summary_heads) loss per target value
  # relative to its variance over the batch, not the plain MSE (`losses.summary_loss`).
  c.mae_summary_standardise = False
  # Not in the paper (1.0): the summary heads' loss's weight against the reconstruction's.
  c.mae_summary_weight = 1.0
  # Not in the paper (0): weight of the mean square of the encoder's output tokens
  # (`losses.token_l2`), added to the MAE loss of the sensors of the families named: keeps a
  # pretrained encoder's output small, at or below a random init's scale (BUILD_NOTES, E31, E32).
  c.mae_encoder_l2_weight = 0.0
  c.mae_encoder_l2_families = ("taxel",)
  # §3 / appendix "Masking": each sensor masks the fraction of its tokens its registry entry says
  # (htt_jax/sensors.py: the paper's 0.75 for optical, 0.60 for taxel sensors). A family given a
  # ratio in (0, 1) here masks that fraction instead for MAE (0: the registry's).
  c.mae_mask_ratio = ml_collections.ConfigDict({"optical": 0.0, "taxel": 0.0})
  c.align_weight_max = 0.1  # appendix Phased schedule: "fixed at alpha = 0.1"
  c.align_hold_steps = 0  # appendix Phased schedule: "initialized as 0 and linearly increase"
  c.align_ramp_steps = 20_000  # appendix Phased schedule: "for the first 20,000 steps"
  c.align_target_from_full_pass = False  # ablation switch: literal z_v^j from the full pass (leaks)
  c.skip_align_when_off = True  # do not compute the alignment branch while alpha_t = 0

  c.data = ml_collections.ConfigDict()
  c.data.root = ""  # HPT store directory; empty: the simulated dataset `data.preset` in the cache
  c.data.preset = "large"  # simulator preset generated when data.root is empty
  c.data.cache_dir = "~/.cache/htt_jax"
  c.data.worker_count = 0  # Grain worker processes
  # Not in the paper ("none"): "dihedral" shows each paired pretraining sample under a random one
  # of the square's 8 turns and mirrors, the same for both sensors of the pair
  # (`data_pipelines.augment.PairedDihedral`: optical images turned, taxel grids turned with each
  # taxel's (x, y) vector).
  c.data.augment = "none"
  # Not in the paper (()): with data.augment = "dihedral", the sensors it turns; () turns every
  # sensor. A paired sample's listed sensors turn by the same symmetry, the others stay as
  # stored, so listing whole pairs keeps each pair's contact consistent.
  c.data.augment_sensors = ()
  # Grain threads reading in each process: one reads ~30 CPU-default batches/s here, ~20x what the
  # step takes, and a second on the same 2 cores added ~10 ms of CPU per batch (contention).
  c.data.read_threads = 1
  c.data.prefetch = 2  # batches prefetched onto the devices
  # Memory per process for frames kept resized and scaled (data_pipelines.pipeline
  # STREAM_CACHE_BYTES, which says what it saves); 0 reads every window from the store.
  c.data.stream_cache_mib = 2048

  # Mesh axes: ("data", -1) takes every device; ("fsdp", n) shards parameters n ways.
  c.mesh = (("data", -1), ("fsdp", 1))

  c.log_every = 50
  c.checkpoint_every = 1_000
  c.keep_checkpoints = 3
  c.figure_every = 5_000
  c.resume_from = ""  # a checkpoint directory to resume from (params, optimizer, data state)
  c.init_from = ""  # a checkpoint or backbone to take parameters from (partial restore)
  c.export_backbone = True
  c.lock()  # an override of a key that does not exist fails, naming it
  return c
