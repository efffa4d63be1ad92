"""The data: recordings or the simulator -> HPT store -> Grain pipeline.

  store/         the HPT format on tensorstore, its validator
  sim/           HPT-sim, the simulator of paired tactile data
  ingest/        real recordings into the store
  envs/          closed-loop tasks on HPT-sim's physics: a gripper with tactile fingertips (paper Q4)
  pipeline       the Grain pipeline: paired pretraining batches and task batches
  augment        the square's turns and mirrors of optical and taxel windows (pretraining, probes)
  slip_labels    slip classes from an F/T log (the paper's Page-CUSUM procedure)
  host_memory    aligned host buffers that XLA takes without a copy

Entry points: `python -m data_pipelines.{simulate,preview,validate,ingest,envs}`. Imports only
`htt_jax` (the sensor registry and the input contract), never `experiments` or `benchmarks`.
"""
