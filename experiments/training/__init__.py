"""Pretraining as a program: the loop around `htt_jax.pretraining.train_step`.

  trainer            build the model, mesh, data and step; run with exact resume
  checkpointing      Orbax checkpoints of state + Grain iterator, packed, keep-N
  sharding           the mesh and the parameter / batch sharding rules
  metrics_writer     metrics.jsonl (torn-tail tolerant) and TensorBoard
  figures            reconstructions and loss curves
  config_validation  every config key checked at start, errors naming `config.<key>`
  model_summary      parameters per module group and FLOPs of one step
"""
