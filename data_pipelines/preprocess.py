"""What the model sees of a raw window: reference subtracted, normalised, resized (numpy/opencv).

One function shared by the Grain pipeline and `htt_jax.encode`, so a policy that embeds raw
windows at run time feeds the backbone exactly what pretraining fed it.
"""

from __future__ import annotations

import cv2
import numpy as np

from htt_jax.sensors import SensorSpec

# opencv's own threads would fight Grain's threads and worker processes for the same cores.
cv2.setNumThreads(1)


def preprocess_window(spec: SensorSpec, frames: np.ndarray, reference: np.ndarray,
                      mean: np.ndarray, std: np.ndarray, image_size: int | None) -> np.ndarray:
  """Reference subtraction, per-channel normalisation and (optical) resizing of one window.

  Computes `(resize(frames - reference) - mean) * (1 / std)` in float32. Subtraction happens before
  resizing so no precision is lost to rounding; resizing is linear, so the order of the two
  does not change the result otherwise. Optical frames are resized to a square
  `image_size` x `image_size` (the whole gel, aspect ratio not kept) with area averaging when
  shrinking (no aliasing) and bilinear interpolation when enlarging.

  Args:
    spec: the sensor.
    frames: raw window, [T, H, W, 3] (optical, any dtype, usually uint8) or [T, C] (taxel).
    reference: the episode's non-contact frame, [H, W, 3] or [C].
    mean: [C] per-channel mean of reference-subtracted frames (dataset manifest).
    std: [C] per-channel standard deviation (dataset manifest).
    image_size: side of the model's square optical input in pixels; None keeps the stored
      size. Ignored for taxel sensors.

  Returns:
    float32 [T, image_size, image_size, 3] (optical) or [T, C] (taxel).
  """
  frames = np.asarray(frames)
  reference = np.asarray(reference)
  if frames.shape[1:] != reference.shape:
    raise ValueError(f"sensor {spec.name!r}: frames {frames.shape} and reference {reference.shape} "
                     f"differ in frame shape")
  if frames.shape[-1] != len(mean) or len(mean) != len(std):
    raise ValueError(f"sensor {spec.name!r}: {frames.shape[-1]} channels but mean/std have "
                     f"{len(mean)}/{len(std)}")
  scale = (1.0 / np.asarray(std, np.float32)).astype(np.float32)
  mean = np.asarray(mean, np.float32)
  # A float32 reference makes numpy cast only the frames (twice as fast as casting both).
  diff = np.subtract(frames, reference.astype(np.float32), dtype=np.float32)
  if spec.is_optical:
    if frames.ndim != 4:
      raise ValueError(f"sensor {spec.name!r}: optical window must be [T, H, W, 3], got {frames.shape}")
    h, w = frames.shape[1:3]
    if image_size is not None and (h, w) != (image_size, image_size):
      interp = cv2.INTER_AREA if image_size < h and image_size < w else cv2.INTER_LINEAR
      diff = np.stack([cv2.resize(f, (image_size, image_size), interpolation=interp)
                       for f in diff])
  elif frames.ndim != 2:
    raise ValueError(f"sensor {spec.name!r}: taxel window must be [T, C], got {frames.shape}")
  diff -= mean
  diff *= scale
  return diff
