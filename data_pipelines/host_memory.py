"""Host arrays that XLA's CPU client takes without a copy (numpy only: input workers import it).

XLA's CPU client wraps a host array without copying it when its data is aligned to 64 bytes
(numpy guarantees 16). The input pipeline builds its batches in such buffers, and the checkpoint
packs the train state into them.
"""

from __future__ import annotations

import numpy as np

ALIGNMENT = 64


def aligned_empty(shape, dtype) -> np.ndarray:
  """An uninitialised C-contiguous array whose data starts on an `ALIGNMENT`-byte boundary."""
  dtype = np.dtype(dtype)
  nbytes = int(np.prod(shape)) * dtype.itemsize
  raw = np.empty(nbytes + ALIGNMENT, np.uint8)
  start = -raw.ctypes.data % ALIGNMENT
  return raw[start:start + nbytes].view(dtype).reshape(shape)
