# A recording spec for `python -m data_pipelines.ingest --spec examples/recording.yaml --out DIR`.
# Every key below is optional unless marked "required". Relative paths resolve against `root`
# (itself relative to this file). Unknown keys are errors, so typos do not pass silently.

# version: 1                    # accepted and ignored (room for a future spec format)
name: rig_a_2025_03_14          # provenance, and the name of the shard this recording becomes
root: rig_a_2025_03_14          # folder holding the files named below
sensor_files: [my_sensor.py]    # Python files that call htt_jax.sensors.register (relative to this file)
sensors:                        # ...or register sensors inline (htt_jax.sensors.SensorSpec fields)
  - {name: pad4, family: taxel, rate_hz: 100, frame_shape: [16], patch_time: 4,
     mae_mask_ratio: 0.6, target_mask_ratio: 0.8, layout: "4x4 pad, channel = 4 * row + col"}
pairs: [[xela, dtact9]]         # pairs for pretraining; default: sensor sets of multi-sensor episodes
slip_params: {threshold: 8.0, incipient_frames: 5}   # data_pipelines.slip_labels.SlipLabelParams
provenance: {operator: lab-a, rig: "UMI gripper v2"} # copied into manifest.json

defaults:                       # apply to every episode unless it sets the key itself
  split: pretrain               # pretrain | classification | force | slip
  fold: train                   # train | val | test
  reference: {first_frames: 2}  # non-contact frame: mean of the first N frames (paper: 2),
                                #   or {frame: i}, {time_s: t}, {file: background.png}
  window_stride_s: 0.2          # windows every 0.2 s (whole periods of the slowest sensor)
  window_offset_s: 0.0          # first window this long after the slowest sensor's first tick
  # tolerance_s: 0.004          # max |sample time - nominal tick|; default half a period
  # time_offset_s: 0.0          # added to every source's clock (a source's own value wins)

episodes:                       # required, one entry per episode
  - id: grasp_0000              # required, unique
    object_name: tennis_ball
    object_id: 5
    motion: press               # press | twist | slide
    sensors:                    # required: sensor name -> its source (exactly one of
                                #   video | images | csv | npy | npz)
      dtact9:
        video: grasp_0000/dtact9.mp4             # decoded with OpenCV, RGB
        timestamps: grasp_0000/dtact9_ts.csv     # one time per frame (else the container's frame times)
        time_offset_s: -1710412800.0             # camera clock (unix s) -> episode clock
      xela:
        csv: grasp_0000/xela.csv                 # header row required
        time_column: t                           # default: a column named t / time / timestamp
        time_unit: ms                            # s | ms | us | ns
        columns: [x0, y0, z0, x1, y1, z1, x2, y2, z2, x3, y3, z3, x4, y4, z4, x5, y5, z5,
                  x6, y6, z6, x7, y7, z7, x8, y8, z8, x9, y9, z9, x10, y10, z10, x11, y11, z11,
                  x12, y12, z12, x13, y13, z13, x14, y14, z14, x15, y15, z15]   # channel order
        time_offset_s: -1710412800.0
        # grid_origin_s: 0.0                     # a nominal tick's episode time; default: estimated
    # window_starts_s: [0.4, 0.8]               # explicit window starts instead of the stride

  - id: slip_0000
    split: slip
    fold: test
    object_name: probe_p2
    motion: slide
    sensors:
      gsmini:
        images: slip_0000/gsmini/                # png/jpg/bmp/tif, natural name order
        timestamps: slip_0000/gsmini_ts.txt      # .csv with header, .txt one per line, or .npy
        reference: {file: slip_0000/gsmini_background.png}
    ft:                                          # the F/T log: fx fy fz (N), tx ty tz (N*m)
      csv: slip_0000/ft.csv
      columns: [fx, fy, fz, tx, ty, tz]
      rate_hz: 500                               # optional: select samples onto a 500 Hz grid
      # slip_column: slip                        # with `slip: column`: the log's own labels
    slip: derive                                 # derive (paper's Page CUSUM) | column | none

  - id: press6_0000
    split: classification
    object_name: allen_key
    object_id: 17
    sensors:
      press6:                                    # registered by my_sensor.py
        npz: press6_0000/pad.npz                 # arrays t [N] and values [N, 36]
        time_key: t
        values_key: values
