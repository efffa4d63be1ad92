"""Grain input pipelines over an HPT store: paired pretraining batches and single-sensor probe batches.

Shape of the pretraining pipeline, per pair p (each pair its own index stream, so every batch
holds a fixed number of samples of every pair and shapes are static):

    MapDataset.source(window ids of p).seed(seed_p).shuffle().repeat()   # epochs reshuffled
      [process_index::process_count]                                     # multi-host sharding
      .batch(samples_per_pair, drop_remainder=True)                      # ids [b]
    zip over pairs -> .map(read + preprocess) [-> .random_map(augment)]
      -> .to_iter_dataset(ReadOptions) [-> .mp_prefetch(workers)]

Reading happens after batching: one batch's tensorstore reads are issued together (one
`ts.Batch` per sensor), which lets tensorstore decode chunks on its own threads. Everything
before `to_iter_dataset` is index arithmetic on a `MapDataset`, so the iterator state is the
next batch index: `get_state()` is a small JSON-able dict, and `set_state()` resumes exactly
(with workers too; grain's `grain.checkpoint.CheckpointSave/CheckpointRestore` store it in Orbax).
"""

from __future__ import annotations

import collections
from typing import Callable, Sequence

import grain
import numpy as np

from data_pipelines.host_memory import aligned_empty
from data_pipelines.store import hpt_store
from htt_jax.preprocess import inverse_std, model_frame_shape, preprocess_frames, reference_offset, scale_frames
from htt_jax.sensors import pair_name

# Reference terms kept per process (bytes; oldest dropped first): one per (shard, sensor,
# episode) at the model's resolution, reused by every window of the episode (HPT-sim small at 64 px:
# ~50 kB each, every pretraining episode fits in ~50 MB).
REFERENCE_CACHE_BYTES = 256 * 2**20

# Per process, a reader keeps in memory, for the sensors it can fit in this many bytes (smallest
# first), every frame its windows use already resized and multiplied by 1/std (`scale_frames`,
# float32): a window then costs one subtraction of its episode's reference term, instead of a
# tensorstore read, a decode and a resize (CPU-default batch: ~32 -> ~7 ms of CPU). Each shard is
# read and scaled once, when a batch first needs it. HPT-sim small pretraining at 64 px: xela 14
# MB, tac02 43 MB, each optical sensor 708 MB; at the paper's 224 px an optical stream would take
# 8.7 GB and is read window by window instead. Grain worker processes each hold their own.
STREAM_CACHE_BYTES = 2 * 2**30

# augment(sample, rng) -> sample, sample = {sensor: float32 preprocessed window} of one paired
# sample (pretraining) or {"x": window} (probes); called per sample with a generator that
# depends only on (seed, batch index), so augmented batches are reproducible and resumable.
Augment = Callable[[dict, np.random.Generator], dict]


def _stream_seed(seed: int, stream: int) -> int:
  """A 32-bit seed for one index stream; unrelated across `seed` values and streams.

  Grain's shuffle reseeds epoch e with seed + e, so consecutive user seeds must not be passed
  through directly (seed 1 epoch 0 would replay seed 0 epoch 1).
  """
  return int(np.random.SeedSequence([int(seed), int(stream)]).generate_state(1)[0])


def _ensure_absl_flags() -> None:
  # grain's worker processes read absl flags; unparsed flags raise inside the workers.
  from absl import flags
  if not flags.FLAGS.is_parsed():
    flags.FLAGS.mark_as_parsed()


class WindowSource:
  """Random-access source over a list of window ids (the window index of one selection)."""

  def __init__(self, window_ids: np.ndarray):
    self._ids = np.asarray(window_ids, np.int64)

  def __len__(self) -> int:
    return len(self._ids)

  def __getitem__(self, index: int) -> np.int64:
    return self._ids[index]

  def __repr__(self) -> str:
    return f"WindowSource({len(self._ids)} windows)"


class _Reader:
  """Reads and preprocesses windows of one dataset; one instance per process (picklable).

  `windows` maps each sensor the reader serves to the window ids it will be asked for; the
  streams kept in memory, at most `cache_bytes` of them, are chosen from them (`STREAM_CACHE_BYTES`).
  """

  def __init__(self, dataset: hpt_store.HPTDataset, image_size: int | None,
               windows: dict[str, np.ndarray], cache_bytes: int):
    self.dataset, self.image_size, self.cache_bytes = dataset, image_size, cache_bytes
    self._windows = {s: np.asarray(ids, np.int64) for s, ids in windows.items()}
    self._refs: collections.OrderedDict = collections.OrderedDict()  # key -> reference term
    self._ref_bytes = 0
    self._shape = {s: model_frame_shape(dataset.sensor_specs[s], dataset.frame_shapes[s], image_size)
                   for s in self._windows}
    self._inv_std = {s: inverse_std(dataset.norm_stats[s][1], self._shape[s]) for s in self._windows}
    # sensor -> {shard: sorted rows its windows use}, for the sensors whose scaled rows fit
    self._rows: dict[str, dict[int, np.ndarray]] = {}
    total = 0
    for nbytes, sensor, rows in sorted(self._used_rows(s) for s in self._windows):
      if total + nbytes <= cache_bytes:
        self._rows[sensor] = rows
        total += nbytes
    self._streams: dict = {}  # (sensor, shard) -> (row -> index or -1, scaled rows [n, ...])

  def __getstate__(self):
    return {"dataset": self.dataset, "image_size": self.image_size, "windows": self._windows,
            "cache_bytes": self.cache_bytes}

  def __setstate__(self, state):
    self.__init__(**state)

  def _used_rows(self, sensor: str) -> tuple[int, str, dict[int, np.ndarray]]:
    """(bytes once scaled, sensor, {shard: rows}) of the frames `sensor`'s windows cover."""
    shards, first = self.dataset.frame_rows(sensor, self._windows[sensor])
    rows = first[:, None] + np.arange(self.dataset.sensor_specs[sensor].frames_per_window)
    used = {int(k): np.unique(rows[shards == k]) for k in np.unique(shards)}
    frame_bytes = 4 * int(np.prod(self._shape[sensor]))
    return frame_bytes * sum(len(r) for r in used.values()), sensor, used

  def _stream(self, sensor: str, shard: int) -> tuple[np.ndarray, np.ndarray]:
    """The scaled frames of `sensor` in `shard` that the windows use, and where each row is
    among them (-1: not kept)."""
    if (sensor, shard) not in self._streams:
      rows = self._rows[sensor].get(shard)
      if rows is None:  # none of this reader's windows is in the shard
        self._streams[sensor, shard] = np.zeros(0, np.int64), None
      else:
        raw = self.dataset.read_stream(shard, sensor)
        where = np.full(len(raw), -1, np.int64)
        where[rows] = np.arange(len(rows))
        self._streams[sensor, shard] = where, scale_frames(
            self.dataset.sensor_specs[sensor], raw[rows], self._inv_std[sensor], self.image_size)
    return self._streams[sensor, shard]

  def _offsets(self, sensor: str, ids: np.ndarray) -> list[np.ndarray]:
    """Every window's reference term (`reference_offset`), computed once per episode."""
    ds = self.dataset
    keys = [(sensor,) + k for k in ds.reference_keys(sensor, ids)]
    missing = {k: n for n, k in reversed(list(enumerate(keys))) if k not in self._refs}
    if missing:
      spec, (mean, std) = ds.sensor_specs[sensor], ds.norm_stats[sensor]
      for k, ref in zip(missing, ds.read_references(sensor, ids[list(missing.values())])):
        offset = reference_offset(spec, ref, mean, std, self.image_size)
        self._refs[k] = offset
        self._ref_bytes += offset.nbytes
    found = [self._refs[k] for k in keys]
    while self._ref_bytes > REFERENCE_CACHE_BYTES and len(self._refs) > 1:
      self._ref_bytes -= self._refs.popitem(last=False)[1].nbytes
    return found

  def sensor_batch(self, sensor: str, ids: np.ndarray) -> np.ndarray:
    """Preprocessed windows float32 [n, T, ...] of `sensor` for window ids [n], in one
    64-byte-aligned array (`data_pipelines.host_memory`); equal to `preprocess_window` of each window,
    bit for bit."""
    ds = self.dataset
    ids = np.asarray(ids, np.int64)
    offsets = self._offsets(sensor, ids)
    spec = ds.sensor_specs[sensor]
    T = spec.frames_per_window
    out = aligned_empty((len(ids), T) + self._shape[sensor], np.float32)
    if sensor in self._rows:
      shards, first = ds.frame_rows(sensor, ids)
      for shard, row, offset, o in zip(shards.tolist(), first.tolist(), offsets, out):
        where, scaled = self._stream(sensor, shard)
        a = where[row] if row + T <= len(where) else -1
        if a < 0 or where[row + T - 1] != a + T - 1:  # else its rows are consecutive there
          raise KeyError(f"sensor {sensor!r}: the window at shard {shard} row {row} is not one "
                         f"of the windows this reader was built for")
        np.subtract(scaled[a:a + T], offset, out=o)
    else:
      inv_std = self._inv_std[sensor]
      for f, offset, o in zip(ds.read_frames(sensor, ids), offsets, out):
        preprocess_frames(spec, f, offset, inv_std, self.image_size, out=o)
    return out


class _ReadPairedBatch:
  """ids per pair -> {pair_name: {sensor: float32 [b, T, ...]}}."""

  def __init__(self, reader: _Reader, pairs: Sequence[tuple[str, ...]]):
    self.reader, self.pairs = reader, [tuple(p) for p in pairs]

  def __call__(self, ids_per_pair: tuple[np.ndarray, ...]) -> dict:
    return {pair_name(p): {s: self.reader.sensor_batch(s, ids) for s in p}
            for p, ids in zip(self.pairs, ids_per_pair)}


class _AugmentBatch:
  """Applies a per-sample `augment` to a batch of nested {group: {sensor: [b, ...]}}."""

  def __init__(self, augment: Augment, nested: bool):
    self.augment, self.nested = augment, nested

  def _apply(self, group: dict, rng: np.random.Generator) -> dict:
    n = len(next(iter(group.values())))
    samples = [self.augment({k: v[i] for k, v in group.items()}, rng) for i in range(n)]
    return {k: np.stack([s[k] for s in samples]).astype(np.float32, copy=False) for k in group}

  def __call__(self, batch: dict, rng: np.random.Generator) -> dict:
    if self.nested:
      return {p: self._apply(group, rng) for p, group in batch.items()}
    out = dict(batch)
    out.update(self._apply({"x": batch["x"]}, rng))
    return out


def _to_iter(ds: grain.MapDataset, worker_count: int, read_threads: int, prefetch: int):
  it = ds.to_iter_dataset(grain.ReadOptions(num_threads=read_threads,
                                            prefetch_buffer_size=prefetch))
  if worker_count > 0:
    _ensure_absl_flags()
    it = it.mp_prefetch(grain.MultiprocessingOptions(num_workers=worker_count,
                                                     per_worker_buffer_size=prefetch))
  return it


def _check_sharding(batch_size: int, process_index: int, process_count: int) -> int:
  if process_count < 1 or not 0 <= process_index < process_count:
    raise ValueError(f"process_index {process_index} is not in [0, process_count={process_count})")
  if batch_size % process_count:
    raise ValueError(f"global batch_size {batch_size} is not divisible by process_count "
                     f"{process_count}")
  return batch_size // process_count


def pretrain_dataset(dataset_dir, *, pairs: Sequence[Sequence[str]], batch_size: int,
                     image_size: int | None, seed: int, process_index: int = 0,
                     process_count: int = 1, worker_count: int = 0, augment: Augment | None = None,
                     read_threads: int = 2, prefetch: int = 4,
                     cache_bytes: int = STREAM_CACHE_BYTES) -> grain.IterDataset:
  """Endless paired pretraining batches from the `pretrain` split.

  Args:
    dataset_dir: a finalized HPT dataset.
    pairs: sensor pairs, e.g. `htt_jax.sensors.PAIRS`; every batch holds each of them.
    batch_size: GLOBAL batch in paired samples. Each process gets batch_size // process_count,
      split evenly over the pairs (b = batch_size // process_count // len(pairs) per pair).
    image_size: side of the square optical input (None: the stored size).
    seed: order seed; epochs are reshuffled, each pair with its own derived seed.
    process_index, process_count: this process's slice of every pair's sample stream (the
      slices of different processes are disjoint and together cover each epoch).
    worker_count: grain worker processes (0: read in this process with `read_threads` threads).
    augment: optional per-sample hook `augment({sensor: window}, rng) -> {sensor: window}`.
    read_threads, prefetch: grain ReadOptions (threads, buffered batches per process).
    cache_bytes: memory per process for scaled frames (`STREAM_CACHE_BYTES`); 0 reads every
      window from the store.

  Returns:
    A grain.IterDataset of `{pair_name: {sensor: float32 [b, T, ...]}}`, optical windows
    [b, T, image_size, image_size, 3], taxel windows [b, T, C]: reference-subtracted and
    normalised with the manifest statistics. Look pairs and sensors up by name: with workers,
    grain returns the dicts with sorted keys.
  """
  per_process = _check_sharding(batch_size, process_index, process_count)
  pairs = [tuple(p) for p in pairs]
  if not pairs:
    raise ValueError("pretrain_dataset needs at least one pair")
  if per_process % len(pairs):
    raise ValueError(f"per-process batch {per_process} (batch_size {batch_size} / process_count "
                     f"{process_count}) is not divisible by the {len(pairs)} pairs")
  per_pair = per_process // len(pairs)
  dataset = hpt_store.open_dataset(dataset_dir)
  streams, windows = [], collections.defaultdict(list)
  for k, pair in enumerate(pairs):
    ids = dataset.windows("pretrain", sensors=pair)
    if len(ids) == 0:
      raise ValueError(f"{dataset.path / 'manifest.json'}: split 'pretrain' has no windows with "
                       f"sensors {pair_name(pair)} (pair_windows: "
                       f"{dataset.manifest.get('pair_windows', {}).get(pair_name(pair))})")
    for sensor in pair:
      windows[sensor].append(ids)
    stream = (grain.MapDataset.source(WindowSource(ids)).seed(_stream_seed(seed, k)).shuffle()
              .repeat())
    streams.append(stream[process_index::process_count].batch(per_pair, drop_remainder=True))
  reader = _Reader(dataset, image_size, {s: np.concatenate(w) for s, w in windows.items()},
                   cache_bytes)
  ds = grain.experimental.ZipMapDataset(streams).map(_ReadPairedBatch(reader, pairs))
  if augment is not None:
    ds = ds.random_map(_AugmentBatch(augment, nested=True), seed=_stream_seed(seed, len(pairs)))
  return _to_iter(ds, worker_count, read_threads, prefetch)


class _ReadTaskBatch:
  """window ids [b] -> {'x', 'object_id', 'wrench', 'slip', 'window_id'}."""

  def __init__(self, reader: _Reader, sensor: str):
    self.reader, self.sensor = reader, sensor

  def __call__(self, ids: np.ndarray) -> dict:
    ids = np.asarray(ids, np.int64)
    labels = self.reader.dataset.labels(ids, self.sensor)
    return {"x": self.reader.sensor_batch(self.sensor, ids),
            "object_id": labels["object_id"].astype(np.int32),
            "wrench": labels["wrench"],
            "slip": labels["slip"].astype(np.int32),
            "window_id": ids}


def task_dataset(dataset_dir, *, split: str, fold: str | None, sensor: str, batch_size: int,
                 image_size: int | None, seed: int, shuffle: bool, repeat: bool,
                 drop_remainder: bool | None = None, process_index: int = 0,
                 process_count: int = 1, worker_count: int = 0, augment: Augment | None = None,
                 read_threads: int = 2, prefetch: int = 4,
                 cache_bytes: int = STREAM_CACHE_BYTES) -> grain.IterDataset:
  """Single-sensor batches for the downstream probes (classification, force, slip).

  Uses every window of `split`/`fold` whose episode has `sensor` (a paired classification
  episode gives windows to each of its sensors), with the pretraining preprocessing.

  Args:
    dataset_dir: a finalized HPT dataset.
    split, fold: the selection (fold None: all folds).
    sensor: the sensor whose windows are read.
    batch_size: global batch; each process gets batch_size // process_count.
    image_size: optical input side (None: stored size).
    seed: shuffle seed (also seeds `augment`).
    shuffle: shuffle the windows (reshuffled each epoch when repeating).
    repeat: repeat forever; else one pass.
    drop_remainder: drop a last partial batch (default: `repeat`, so an evaluation pass sees
      every window once).
    process_index, process_count, worker_count, augment, read_threads, prefetch: as in
      `pretrain_dataset`; `augment` receives {"x": window}.

  Returns:
    grain.IterDataset of {'x': float32 [b, T, ...], 'object_id': int32 [b] (-1 none),
    'wrench': float32 [b, 6] (N, N*m; NaN none) at the window's last frame, 'slip': int32 [b]
    (index into SLIP_CLASSES, -1 none), 'window_id': int64 [b]}.
  """
  per_process = _check_sharding(batch_size, process_index, process_count)
  dataset = hpt_store.open_dataset(dataset_dir)
  ids = dataset.windows(split, fold, sensors=(sensor,))
  if len(ids) == 0:
    raise ValueError(f"{dataset.path / 'manifest.json'}: split {split!r} fold {fold!r} has no "
                     f"windows with sensor {sensor!r}")
  ds = grain.MapDataset.source(WindowSource(ids)).seed(_stream_seed(seed, 0))
  if shuffle:
    ds = ds.shuffle()
  if repeat:
    ds = ds.repeat()
  ds = ds[process_index::process_count]
  ds = ds.batch(per_process, drop_remainder=repeat if drop_remainder is None else drop_remainder)
  ds = ds.map(_ReadTaskBatch(_Reader(dataset, image_size, {sensor: ids}, cache_bytes), sensor))
  if augment is not None:
    ds = ds.random_map(_AugmentBatch(augment, nested=False), seed=_stream_seed(seed, 1))
  return _to_iter(ds, worker_count, read_threads, prefetch)
