"""A made-up sensor for the "Adding a new sensor" walk-through: a 6x6 pressure pad at 50 Hz.

Pass this file to ingestion (`python -m data_pipelines.ingest --sensor-file examples/my_sensor.py`)
or list it under `sensor_files:` in a recording spec; the library itself is not edited. Every
field is an `htt_jax.sensors.SensorSpec` field; the numbers follow the paper's taxel defaults.
"""

from htt_jax import sensors

PRESS6 = sensors.register(sensors.SensorSpec(
    name="press6",
    family="taxel",            # multi-channel time series; "optical" for camera-based gels
    rate_hz=50.0,              # nominal rate: a 0.2 s window is 10 frames
    frame_shape=(36,),         # 6 x 6 pressure cells, channel = 6 * row + col
    patch_time=2,              # 2 frames per token -> 5 tokens per window (must divide 10)
    mae_mask_ratio=0.6,        # paper's taxel MAE mask
    target_mask_ratio=0.8,     # paper's taxel cross-sensor target mask
    layout="6x6 resistive pressure pad, kPa; channel = 6 * row + col",
    pretrain=False,            # not part of the paired pretraining mix
))
