"""Readers for optical tactile recordings: video files (decoded with OpenCV) and image folders.

Both return RGB uint8 frames [N, H, W, 3] and episode-clock times [N] (a timestamps file when the
spec names one, else the container's frame times for a video). Checked: the file opens, every
frame the container declares decodes, the frame size never changes, times increase.

OpenCV's FFMPEG backend silently rescales frames whose coded size changes mid-stream to the first
frame's size, so a decoded-shape check alone cannot see such a change. For Motion-JPEG (what USB
tactile cameras such as the GelSight Mini stream) each packet is read raw as well and the size in
its JPEG header is checked; for inter-frame codecs (MPEG-4, H.264) a mid-stream size change inside
one stream is not detectable through OpenCV (a concatenation of two files is, by its frame times
restarting).
"""

from __future__ import annotations

import pathlib
import re

import cv2
import numpy as np

from data_pipelines.ingest.logs import RecordingError, check_times, read_timestamps
from data_pipelines.ingest.spec import Source

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff")


def _fail(src: Source, what: str, path: pathlib.Path | None = None):
  raise RecordingError(f"{src.where}: {path or src.path}: {what}")


def _jpeg_size(data: bytes) -> tuple[int, int] | None:
  """(height, width) from a JPEG's start-of-frame marker, or None if there is none."""
  i = 2
  while i + 9 < len(data):
    if data[i] != 0xFF:
      i += 1
      continue
    marker = data[i + 1]
    if marker in (0xD8, 0x01) or 0xD0 <= marker <= 0xD7 or marker == 0xFF:
      i += 1 if marker == 0xFF else 2
      continue
    length = int.from_bytes(data[i + 2:i + 4], "big")
    if 0xC0 <= marker <= 0xCF and marker not in (0xC4, 0xC8, 0xCC):
      return int.from_bytes(data[i + 5:i + 7], "big"), int.from_bytes(data[i + 7:i + 9], "big")
    i += 2 + length
  return None


def _check_mjpeg_sizes(src: Source, shape: tuple[int, int]):
  """Raises if any Motion-JPEG packet codes a frame of another size than `shape` (H, W)."""
  cap = cv2.VideoCapture(str(src.path), cv2.CAP_FFMPEG, [cv2.CAP_PROP_FORMAT, -1])
  try:
    index = 0
    while True:
      ok, packet = cap.read()
      if not ok:
        return
      size = _jpeg_size(packet.reshape(-1).tobytes())
      if size is not None and size != shape:
        _fail(src, f"frame-size change mid-video: frame {index} is coded at {size[0]}x{size[1]}, "
                   f"earlier frames are {shape[0]}x{shape[1]}")
      index += 1
  finally:
    cap.release()


def read_video(src: Source) -> tuple[np.ndarray, np.ndarray]:
  """Decodes every frame of a video file.

  Returns:
    (frames [N, H, W, 3] uint8 RGB, times [N] float64 episode-clock seconds).
  """
  if not src.path.is_file():
    _fail(src, "no such video file")
  cap = cv2.VideoCapture(str(src.path), cv2.CAP_FFMPEG)
  if not cap.isOpened():
    _fail(src, "cannot open video (not a video file, or its codec is not available to OpenCV)")
  try:
    declared = int(cap.get(cv2.CAP_PROP_FRAME_COUNT))
    fourcc = int(cap.get(cv2.CAP_PROP_FOURCC)).to_bytes(4, "little").decode("latin-1")
    frames, pts_ms = [], []
    while True:
      ok, frame = cap.read()
      if not ok:
        break
      if frame is None or frame.ndim != 3 or frame.shape[2] != 3:
        _fail(src, f"frame {len(frames)} did not decode to a colour image")
      if frames and frame.shape != frames[0].shape:
        _fail(src, f"frame-size change mid-video: frame {len(frames)} is {frame.shape[0]}x{frame.shape[1]}, "
                   f"earlier frames are {frames[0].shape[0]}x{frames[0].shape[1]}")
      frames.append(cv2.cvtColor(frame, cv2.COLOR_BGR2RGB))
      pts_ms.append(cap.get(cv2.CAP_PROP_POS_MSEC))
  finally:
    cap.release()
  if not frames:
    _fail(src, "cannot decode video: no frame decoded")
  if declared > 0 and len(frames) < declared:
    _fail(src, f"cannot decode video: decoded {len(frames)} of the {declared} frames it declares "
               f"(truncated or corrupt)")
  if fourcc.upper() in ("MJPG", "MJPEG", "AVRN", "JPEG"):
    _check_mjpeg_sizes(src, frames[0].shape[:2])
  frames = np.stack(frames)
  if src.timestamps is not None:
    return frames, read_timestamps(src, len(frames))
  where = f"{src.where} (container frame times)"
  return frames, check_times(np.asarray(pts_ms) * 1e-3 + src.time_offset_s, where, src.path)


def _natural_key(path: pathlib.Path):
  return [int(part) if part.isdigit() else part for part in re.split(r"(\d+)", path.name)]


def read_image_folder(src: Source) -> tuple[np.ndarray, np.ndarray]:
  """Reads every image of a folder in natural name order (frame_2 before frame_10).

  Returns:
    (frames [N, H, W, 3] uint8 RGB, times [N] float64 from the spec's timestamps file).
  """
  if not src.path.is_dir():
    _fail(src, "no such image folder")
  if src.timestamps is None:
    _fail(src, "an image folder needs a timestamps file (timestamps:)")
  paths = sorted((p for p in src.path.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES), key=_natural_key)
  if not paths:
    _fail(src, f"no images ({', '.join(IMAGE_SUFFIXES)}) in folder")
  frames = []
  for path in paths:
    image = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if image is None:
      _fail(src, "cannot decode image", path)
    if frames and image.shape != frames[0].shape:
      _fail(src, f"frame-size change: image {len(frames)} is {image.shape[0]}x{image.shape[1]}, "
                 f"earlier images are {frames[0].shape[0]}x{frames[0].shape[1]}", path)
    frames.append(cv2.cvtColor(image, cv2.COLOR_BGR2RGB))
  return np.stack(frames), read_timestamps(src, len(frames))


def read_optical(src: Source) -> tuple[np.ndarray, np.ndarray]:
  """Video file or image folder -> (frames [N, H, W, 3] uint8 RGB, times [N] s)."""
  return read_video(src) if src.kind == "video" else read_image_folder(src)
