"""zarr3 arrays on tensorstore as the HPT store uses them: checksummed, chunked along rows.

Every array is a zarr v3 array on the local file system whose first axis is "rows" (frames,
episodes, windows). Codecs: `sharding_indexed` whose inner chunks go through
`bytes(little) -> blosc(lz4, shuffle) -> crc32c` and whose shard index goes through
`bytes(little) -> crc32c`, so a flipped byte in any chunk or index is detected on read
(tensorstore reports `DATA_LOSS: ... Digest mismatch`). Reads use `fill_missing_data_reads=False`,
so a deleted chunk or shard file is an error instead of silent zeros.

Row chunking is sized from the row's byte size: inner chunks hold about 64 KiB (at least one
row: one optical frame per chunk at 240x320, so a 4-frame window decodes exactly 4 frames),
shard files hold about 8 MiB of inner chunks (so a dataset is thousands of files, not millions).
"""

from __future__ import annotations

import math
import os
from typing import Sequence

import numpy as np
import tensorstore as ts

INNER_CHUNK_BYTES = 64 * 1024
SHARD_FILE_BYTES = 8 * 1024 * 1024
MAX_INNER_ROWS = 16384
MAX_INNER_PER_SHARD = 1024

_DTYPES = {
    np.dtype(np.uint8): "uint8", np.dtype(np.int8): "int8", np.dtype(np.int32): "int32",
    np.dtype(np.int64): "int64", np.dtype(np.float32): "float32", np.dtype(np.float64): "float64",
}


class StoreError(ValueError):
  """A store file is missing, truncated, corrupt or disagrees with its description."""


def _pow2_floor(x: float) -> int:
  return 1 if x < 2 else 2 ** int(math.floor(math.log2(x)))


def row_chunking(row_shape: Sequence[int], dtype) -> tuple[int, int]:
  """(inner_rows, shard_rows): rows per checksummed chunk and rows per shard file."""
  row_bytes = max(1, int(np.prod(row_shape, dtype=np.int64)) * np.dtype(dtype).itemsize)
  inner = min(MAX_INNER_ROWS, _pow2_floor(INNER_CHUNK_BYTES / row_bytes))
  per_shard = min(MAX_INNER_PER_SHARD, _pow2_floor(SHARD_FILE_BYTES / (inner * row_bytes)))
  return inner, inner * per_shard


def array_spec(path: str, shape: Sequence[int], dtype) -> dict:
  """The tensorstore spec that creates the array at `path` (first axis = rows)."""
  dtype = np.dtype(dtype)
  if dtype not in _DTYPES:
    raise TypeError(f"{path}: dtype {dtype} is not one the store writes")
  shape = [int(n) for n in shape]
  inner, shard = row_chunking(shape[1:], dtype)
  inner_codecs = [
      {"name": "bytes", "configuration": {"endian": "little"}},
      {"name": "blosc", "configuration": {"cname": "lz4", "clevel": 5, "shuffle": "shuffle",
                                          "typesize": dtype.itemsize}},
      {"name": "crc32c"},
  ]
  return {
      "driver": "zarr3",
      "kvstore": {"driver": "file", "path": os.fspath(path)},
      # Every chunk is written, even all-zero ones, so a missing chunk file always means damage.
      "store_data_equal_to_fill_value": True,
      "metadata": {
          "shape": shape,
          "data_type": _DTYPES[dtype],
          "chunk_grid": {"name": "regular", "configuration": {"chunk_shape": [shard] + shape[1:]}},
          "codecs": [{"name": "sharding_indexed", "configuration": {
              "chunk_shape": [inner] + shape[1:],
              "codecs": inner_codecs,
              "index_codecs": [{"name": "bytes", "configuration": {"endian": "little"}},
                               {"name": "crc32c"}],
          }}],
      },
  }


def write_array(path: str, data: np.ndarray) -> None:
  """Creates the array at `path` holding `data` (whole-array write, for small tables)."""
  data = np.ascontiguousarray(data)
  store = ts.open(array_spec(path, data.shape, data.dtype), create=True).result()
  if data.size:
    store.write(data).result()


def open_array(path: str, *, shape_tail: Sequence[int] | None = None, dtype=None,
               rows: int | None = None, context: ts.Context | None = None) -> ts.TensorStore:
  """Opens an existing array for reading and checks what the caller expects of it.

  Args:
    path: the array's folder (the one holding zarr.json).
    shape_tail: expected shape after the first axis, or None.
    dtype: expected numpy dtype, or None.
    rows: expected length of the first axis, or None.
    context: shared tensorstore context (cache pools), or None.

  Raises:
    StoreError naming `path` when the array is missing, unreadable or not as expected.
  """
  path = os.fspath(path)
  if not os.path.exists(os.path.join(path, "zarr.json")):
    raise StoreError(f"{path}: missing array (no zarr.json)")
  spec = {"driver": "zarr3", "kvstore": {"driver": "file", "path": path},
          "fill_missing_data_reads": False, "open": True}
  try:
    store = ts.open(spec, read=True, context=context or ts.Context()).result()
  except ValueError as e:
    raise StoreError(f"{path}: cannot open array: {e}") from None
  if dtype is not None and store.dtype.numpy_dtype != np.dtype(dtype):
    raise StoreError(f"{path}: dtype is {store.dtype.numpy_dtype}, expected {np.dtype(dtype)}")
  if shape_tail is not None and tuple(store.shape[1:]) != tuple(int(n) for n in shape_tail):
    raise StoreError(f"{path}: shape is {tuple(store.shape)}, expected (rows, "
                     f"{', '.join(str(int(n)) for n in shape_tail)})")
  if rows is not None and store.shape[0] != rows:
    raise StoreError(f"{path}: has {store.shape[0]} rows, expected {rows}")
  return store


def chunk_file(path: str, store: ts.TensorStore, row: int) -> str:
  """The shard file that holds `row` of the array at `path` (for error messages)."""
  shard_rows = store.chunk_layout.write_chunk.shape[0]
  return os.path.join(path, "c", str(row // shard_rows), *["0"] * (store.rank - 1))


def chunk_files_text(path: str, store: ts.TensorStore, start: int, stop: int) -> str:
  """'shard file F' or 'shard files F, G' holding rows [start, stop) (for error messages).

  A read spanning two shard files may fail in either, so both are named.
  """
  shard_rows = store.chunk_layout.write_chunk.shape[0]
  first, last = start // shard_rows, (max(stop, start + 1) - 1) // shard_rows
  if first == last:
    return f"shard file {chunk_file(path, store, start)}"
  between = ", " if last == first + 1 else " .. "
  return (f"shard files {chunk_file(path, store, first * shard_rows)}{between}"
          f"{chunk_file(path, store, last * shard_rows)}")


def read_rows(path: str, store: ts.TensorStore, start: int, stop: int) -> np.ndarray:
  """Rows [start, stop) as numpy; errors name the array, the rows and the shard file(s)."""
  try:
    return store[start:stop].read().result()
  except ValueError as e:
    raise StoreError(f"{path}: cannot read rows [{start}, {stop}) "
                     f"({chunk_files_text(path, store, start, stop)}): {e}") from None


def read_all(path: str, **expect) -> np.ndarray:
  """Opens the array at `path` (with the checks of `open_array`) and reads it whole."""
  store = open_array(path, **expect)
  return read_rows(path, store, 0, store.shape[0])


class RowAppender:
  """Appends rows to a new array, writing only whole shard files until `close()`.

  Buffers at most one shard file of rows, so a long stream never sits in memory and every
  shard file is written once.
  """

  def __init__(self, path: str, row_shape: Sequence[int], dtype):
    self.path = os.fspath(path)
    self.row_shape = tuple(int(n) for n in row_shape)
    self.dtype = np.dtype(dtype)
    self._store = ts.open(array_spec(self.path, (0,) + self.row_shape, self.dtype),
                          create=True).result()
    self._shard_rows = row_chunking(self.row_shape, self.dtype)[1]
    self._pending: list[np.ndarray] = []
    self._pending_rows = 0
    self.rows = 0  # rows appended so far (written or pending)

  def append(self, rows: np.ndarray) -> int:
    """Appends rows [n, *row_shape]; returns the index of the first appended row."""
    rows = np.asarray(rows)
    if rows.shape[1:] != self.row_shape or rows.dtype != self.dtype:
      raise ValueError(f"{self.path}: rows of shape {rows.shape[1:]} {rows.dtype} do not match "
                       f"the array's {self.row_shape} {self.dtype}")
    first = self.rows
    self._pending.append(rows)
    self._pending_rows += len(rows)
    self.rows += len(rows)
    if self._pending_rows >= self._shard_rows:
      self._flush(whole_shards_only=True)
    return first

  def _flush(self, whole_shards_only: bool) -> None:
    if not self._pending_rows:
      return
    data = np.concatenate(self._pending) if len(self._pending) > 1 else self._pending[0]
    written = self.rows - self._pending_rows
    n = (len(data) // self._shard_rows) * self._shard_rows if whole_shards_only else len(data)
    if n:
      self._store = self._store.resize(exclusive_max=[written + n, *self.row_shape]).result()
      self._store[written:written + n].write(data[:n]).result()
    rest = data[n:]
    self._pending = [rest] if len(rest) else []
    self._pending_rows = len(rest)

  def close(self) -> None:
    self._flush(whole_shards_only=False)
