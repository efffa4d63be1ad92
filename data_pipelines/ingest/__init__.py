"""Ingestion of real recordings into an HPT store (`python -m data_pipelines.ingest`).

  spec       the recording spec (YAML): episodes, sources, clocks, labels, sensors
  logs       taxel and F/T logs (CSV / NPY / NPZ) and their timestamps, RecordingError
  video      optical sources: video files and image folders
  timeline   each sensor's samples onto its nominal grid, and the aligned 0.2 s windows
  recording  load_episode and ingest: a spec to a store, atomically
  export     episodes back to raw recordings plus a spec (the inverse, for round-trip tests)
"""
