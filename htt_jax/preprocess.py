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


def _resize(spec: SensorSpec, frames: np.ndarray, image_size: int | None,
            out: np.ndarray | None = None) -> np.ndarray:
  """A float32 copy (into `out` if given) of optical frames [T, H, W, 3], or of one frame
  [H, W, 3], resized to image_size x image_size; of taxel frames [T, C] as they are."""
  if spec.is_optical:
    if frames.ndim not in (3, 4):
      raise ValueError(f"sensor {spec.name!r}: optical window must be [T, H, W, 3], got {frames.shape}")
    h, w = frames.shape[-3:-1]
    if image_size is not None and (h, w) != (image_size, image_size):
      interp = cv2.INTER_AREA if image_size < h and image_size < w else cv2.INTER_LINEAR
      if frames.ndim == 3:
        return cv2.resize(frames.astype(np.float32), (image_size, image_size), interpolation=interp)
      if out is None:
        out = np.empty((len(frames), image_size, image_size, frames.shape[-1]), np.float32)
      for f, o in zip(frames, out):
        cv2.resize(f.astype(np.float32), (image_size, image_size), dst=o, interpolation=interp)
      return out
  elif frames.ndim != 2:
    raise ValueError(f"sensor {spec.name!r}: taxel window must be [T, C], got {frames.shape}")
  if out is None:
    return frames.astype(np.float32)
  out[...] = frames
  return out


def inverse_std(std: np.ndarray, frame_shape) -> np.ndarray:
  """1/std float32 spelled out to a (preprocessed) frame's shape: numpy multiplies two contiguous
  [H, W, 3] arrays ~8x faster than it broadcasts a 3-vector over them; same products, bit for bit."""
  inv = (1.0 / np.asarray(std, np.float32)).astype(np.float32)
  return np.ascontiguousarray(np.broadcast_to(inv, tuple(frame_shape)))


def reference_offset(spec: SensorSpec, reference: np.ndarray, mean: np.ndarray, std: np.ndarray,
                     image_size: int | None) -> np.ndarray:
  """`(resize(reference) + mean) / std` float32: what `preprocess_frames` subtracts; one per
  episode, so a reader computes it once and reuses it for every window of the episode."""
  reference = np.asarray(reference)
  if reference.shape[-1] != len(mean) or len(mean) != len(std):
    raise ValueError(f"sensor {spec.name!r}: {reference.shape[-1]} channels but mean/std have "
                     f"{len(mean)}/{len(std)}")
  ref = _resize(spec, reference, image_size) if spec.is_optical else reference.astype(np.float32)
  ref += np.asarray(mean, np.float32)
  ref *= inverse_std(std, ref.shape)
  return ref


def model_frame_shape(spec: SensorSpec, frame_shape, image_size: int | None) -> tuple[int, ...]:
  """The shape of one frame as the model sees it: optical frames resized to a square
  `image_size` (None: as stored), taxel frames as they are."""
  frame_shape = tuple(frame_shape)
  if spec.is_optical and image_size is not None:
    return (image_size, image_size) + frame_shape[2:]
  return frame_shape


def scale_frames(spec: SensorSpec, frames: np.ndarray, inv_std: np.ndarray,
                 image_size: int | None, out: np.ndarray | None = None) -> np.ndarray:
  """`resize(frames) * inv_std` in float32 (into `out` if given), `inv_std` from `inverse_std`:
  the part of `preprocess_frames` that does not depend on the episode, so a reader may compute it
  once for a whole stream and subtract each window's reference term later."""
  frames = np.asarray(frames)
  x = _resize(spec, frames, image_size, out)
  if x.shape[1:] != inv_std.shape:
    raise ValueError(f"sensor {spec.name!r}: frames {frames.shape} and the normalisation "
                     f"{inv_std.shape} differ in frame shape (after resizing)")
  x *= inv_std
  return x


def preprocess_frames(spec: SensorSpec, frames: np.ndarray, offset: np.ndarray,
                      inv_std: np.ndarray, image_size: int | None,
                      out: np.ndarray | None = None) -> np.ndarray:
  """`scale_frames(frames) - offset` in float32 (into `out` if given), `offset` from
  `reference_offset` and `inv_std` from `inverse_std` (both per sensor frame shape, so a reader
  computes them once): the same result as `preprocess_window`, bit for bit."""
  if offset.shape != inv_std.shape:
    raise ValueError(f"sensor {spec.name!r}: reference term {offset.shape} and normalisation "
                     f"{inv_std.shape} differ in frame shape")
  x = scale_frames(spec, frames, inv_std, image_size, out)
  x -= offset
  return x


def preprocess_window(spec: SensorSpec, frames: np.ndarray, reference: np.ndarray,
                      mean: np.ndarray, std: np.ndarray, image_size: int | None) -> np.ndarray:
  """Reference subtraction, per-channel normalisation and (optical) resizing of one window.

  Computes `(resize(frames - reference) - mean) / std` in float32, as
  `resize(frames) / std - (resize(reference) + mean) / std`: resizing is linear, so the two are
  equal up to float32 rounding (a few ulps of 255 / std), and the second form lets a reader
  compute the reference term once per episode (`reference_offset`) and apply it with
  `preprocess_frames` (about half the work per window). Frames become float32 before they are
  resized (no rounding to integers). Optical frames are resized to a square `image_size` x
  `image_size` (the whole gel, aspect ratio not kept) with area averaging when shrinking (no
  aliasing) and bilinear interpolation when enlarging.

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
  offset = reference_offset(spec, reference, mean, std, image_size)
  return preprocess_frames(spec, frames, offset, inverse_std(std, offset.shape), image_size)
