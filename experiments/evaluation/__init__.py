"""Evaluation of a backbone: probes, the paper's tables, adaptation to a new sensor.

  probe/          linear / finetune / scratch probes for classification, force and slip
  reproduce/      the whole reproduction (MAE, HTT, Scratch), its tables and claim checks
  adapt           a new sensor's encoder trained against the frozen trunk
  inspect         the shared latent space: PCA picture, cross-sensor retrieval (pooled, P_ij)
  raw_features    raw-signal statistics of windows: the baselines representations are judged by
  unseen_sensor   simulated classification data of the held-out sensor
"""
