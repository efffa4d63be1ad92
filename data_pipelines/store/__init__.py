"""The HPT store: the on-disk format of paired tactile data (tensorstore), and its checks.

  hpt_store      layout (documented in its docstring), writer, reader, normalisation statistics
  zarr_arrays    the zarr v3 arrays under it (tensorstore), StoreError
  channel_stats  per-channel mean / std accumulated shard by shard
  episode        the Episode a writer takes, splits, folds, slip classes
  temp_siblings  hidden temp folders for atomic writes, cleaned after killed writers
  validate       every problem of a store with the file it concerns (`python -m data_pipelines.validate`)
"""
