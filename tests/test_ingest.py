"""Ingestion of raw recordings: spec parsing, selection onto the nominal grid, alignment, errors.

Recordings here are written by `ingest_export` from small synthetic episodes whose samples sit
mid-period ((k + 0.5) / rate, like the simulator's stamps); the simulator round trip is in
test_ingest_roundtrip.py, the "Adding a new sensor" walk-through in test_ingest_new_sensor.py.
"""

import json
import pathlib
import struct

import cv2
import numpy as np
import pytest
import yaml

from data_pipelines import slip_labels
from data_pipelines.ingest import __main__ as ingest_cli
from data_pipelines.ingest import export as ingest_export
from data_pipelines.ingest import recording as ingest
from data_pipelines.ingest import spec as recording_spec
from data_pipelines.ingest import timeline as ingest_timeline
from data_pipelines.ingest.logs import RecordingError
from data_pipelines.ingest.spec import SpecError
from data_pipelines.store import hpt_store
from data_pipelines.store.episode import Episode
from htt_jax import sensors

OPTICAL = (24, 32, 3)


@pytest.fixture(autouse=True)
def _restore_registry():
  """Sensors a spec registers stay out of other tests' registry."""
  saved = dict(sensors._REGISTRY)
  yield
  sensors._REGISTRY.clear()
  sensors._REGISTRY.update(saved)


def _episode(i: int, pair=("xela", "dtact9"), seconds=1.2, split="pretrain", wrench=False) -> Episode:
  """Episode with mid-period stamps, windows every 0.1 s, optional slip-rig wrench at 500 Hz."""
  rng = np.random.default_rng(i)
  frames, times, refs = {}, {}, {}
  for s in pair:
    spec = sensors.get(s)
    n = int(round(seconds * spec.rate_hz))
    times[s] = (np.arange(n) + 0.5) / spec.rate_hz
    if spec.is_optical:
      yy, xx = np.mgrid[:OPTICAL[0], :OPTICAL[1]]
      base = 100 + 30 * np.sin(xx / 5.0)[..., None] * np.ones(3)
      blobs = [80 * np.exp(-((yy - 12 - 4 * np.sin(k)) ** 2 + (xx - 16) ** 2) / 30.0) for k in range(n)]
      frames[s] = np.clip(np.stack([base + b[..., None] for b in blobs]), 0, 255).astype(np.uint8)
      frames[s][:, 0, 0] = (np.arange(n) % 256)[:, None]  # frame identity
      refs[s] = np.clip(base, 0, 255).astype(np.uint8)
    else:
      frames[s] = rng.standard_normal((n, spec.channels)).astype(np.float32)
      refs[s] = (0.01 * rng.standard_normal(spec.channels)).astype(np.float32)
  kw = {}
  if wrench:
    tw = (np.arange(int(seconds * 500)) + 0.5) / 500
    mu = np.where(tw < 0.6, 0.1, 0.5)
    fz = np.full(len(tw), 4.0)
    w = np.zeros((len(tw), 6), np.float32)
    w[:, 0] = mu * fz + 0.002 * rng.standard_normal(len(tw))
    w[:, 2] = -fz
    kw = dict(wrench=w, wrench_timestamps=tw, slip=slip_labels.label_slip(w))
  return Episode(episode_id=f"{split}/{i:03d}", split=split, fold="train", sensors=tuple(pair), frames=frames,
                 timestamps=times, reference=refs, window_starts=np.arange(0.0, seconds - 0.2 + 1e-9, 0.1),
                 **kw)


def _first(ep, s, start):
  return int(np.flatnonzero(ep.timestamps[s] >= start - 1e-6)[0])


def _check_same_windows(out, episodes, optical_atol=0):
  ds = hpt_store.open_dataset(out)
  by_id = {e.episode_id: e for e in episodes}
  assert ds.num_windows == sum(len(e.window_starts) for e in episodes)
  for w in range(ds.num_windows):
    win = ds.read_window(w)
    ep = by_id[win.episode_id]
    for s in ep.sensors:
      n = sensors.get(s).frames_per_window
      i = _first(ep, s, win.start_time)
      expected = ep.frames[s][i:i + n]
      if expected.dtype == np.uint8:
        np.testing.assert_allclose(win.frames[s].astype(float), expected, atol=optical_atol)
      else:
        np.testing.assert_array_equal(win.frames[s], expected)
      np.testing.assert_array_equal(win.reference[s], ep.reference[s])
  return ds


def test_images_and_csv_round_trip_exactly(tmp_path):
  episodes = [_episode(0), _episode(1, ("tac02", "gsmini"), wrench=True, split="slip")]
  spec = ingest_export.export_recording(episodes, tmp_path / "rec", optical="images")
  summary = ingest.ingest(spec, tmp_path / "out", progress=False)
  assert summary["windows"] == 22 and summary["windows_dropped"] == 0
  ds = _check_same_windows(tmp_path / "out", episodes)
  # Slip labels re-derived from the logged wrench equal the episode's own.
  slip_ep = episodes[1]
  for w in ds.windows("slip"):
    win = ds.read_window(w, label_sensor="tac02")
    last = slip_ep.timestamps["tac02"][_first(slip_ep, "tac02", win.start_time) + 39]
    k = int(np.argmin(np.abs(slip_ep.wrench_timestamps - last)))
    assert win.slip == slip_ep.slip[k]
    np.testing.assert_array_equal(win.wrench, slip_ep.wrench[k])
  assert {ds.read_window(w).slip for w in ds.windows("slip")} >= {0, 2}
  assert set(ds.manifest["norm_stats"]) == {"xela", "dtact9", "tac02", "gsmini"}
  assert ds.manifest["provenance"]["recordings"][0]["windows"] == 22


def test_nearest_selection_reproduces_jittered_samples_and_counts_gaps():
  rng = np.random.default_rng(0)
  rate = 200.0
  true = (np.arange(400) + 0.5) / rate
  times = true + rng.uniform(-0.3, 0.3, 400) / rate + 1234.5  # own clock, 30 % jitter
  stream = ingest_timeline.select_nominal(times, rate, None, None, "test", pathlib.Path("x.csv"))
  np.testing.assert_array_equal(stream.samples, np.arange(400))
  np.testing.assert_allclose(stream.times, true + 1234.5, atol=0.1 / rate)
  assert stream.gaps == 0 and stream.max_offset_s < 0.5 / rate
  # Drop samples 100..104: those ticks become gaps, no neighbour is reused, nothing is blended.
  keep = np.r_[0:100, 105:400]
  holed = ingest_timeline.select_nominal(times[keep], rate, None, None, "test", pathlib.Path("x.csv"))
  assert holed.gaps == 5
  np.testing.assert_array_equal(keep[holed.samples], np.r_[0:100, 105:400])
  assert len(np.unique(holed.samples)) == len(holed.samples)


def test_oversampled_recording_is_selected_down_and_undersampled_is_refused():
  rate = 20.0
  times = np.arange(200) / 60.0  # a 60 Hz camera registered at 20 Hz: every third frame
  stream = ingest_timeline.select_nominal(times, rate, None, None, "ep", pathlib.Path("v.mp4"))
  np.testing.assert_array_equal(stream.samples, np.arange(0, 200, 3)[:len(stream.samples)])
  with pytest.raises(RecordingError, match=r"v\.mp4: samples arrive at ~10\.0 Hz, slower than .* 20 Hz"):
    ingest_timeline.select_nominal(np.arange(50) / 10.0, rate, None, None, "ep", pathlib.Path("v.mp4"))


def test_missing_samples_drop_windows_and_are_reported(tmp_path):
  ep = _episode(3)
  spec = ingest_export.export_recording([ep], tmp_path / "rec", optical="images")
  csv_path = tmp_path / "rec" / "ep0000" / "xela.csv"
  lines = csv_path.read_text().splitlines()
  # Remove xela samples 50..52 (0.505-0.525 s): the windows at 0.4 and 0.5 s hold them.
  csv_path.write_text("\n".join(lines[:51] + lines[54:]) + "\n")
  summary = ingest.ingest(spec, tmp_path / "out", progress=False)
  spans_hole = [s for s in ep.window_starts if s <= 0.525 and s + 0.2 > 0.505]
  assert summary["windows_dropped"] == len(spans_hole) == 2
  assert summary["dropped_by_sensor"] == {"xela": 2, "dtact9": 0}
  assert summary["per_episode"][0]["gaps"]["xela"] == 3
  ds = hpt_store.open_dataset(tmp_path / "out")
  kept = sorted(ds.read_window(w).start_time for w in range(ds.num_windows))
  np.testing.assert_allclose(kept, [s for s in ep.window_starts if s not in spans_hole])


def test_grid_windows_default_and_npz_logs_with_given_slip_column(tmp_path):
  ep = _episode(4, ("xela",), seconds=2.0, split="slip", wrench=True)
  spec_path = ingest_export.export_recording([ep], tmp_path / "rec", taxel="npz", slip="column")
  spec = yaml.safe_load(spec_path.read_text())
  del spec["episodes"][0]["window_starts_s"]  # regular grid: every 0.2 s from the first tick
  spec["defaults"] = {"window_stride_s": 0.2}
  spec_path.write_text(yaml.safe_dump(spec))
  summary = ingest.ingest(spec_path, tmp_path / "out", progress=False)
  ds = hpt_store.open_dataset(tmp_path / "out")
  starts = np.sort([ds.read_window(w).start_time for w in range(ds.num_windows)])
  assert summary["windows"] == 10 == len(starts)
  np.testing.assert_allclose(np.diff(starts), 0.2, atol=1e-9)
  assert abs(starts[0] - 0.005) < 1e-3  # the first xela tick
  for w in range(ds.num_windows):
    win = ds.read_window(w)
    i = int(round((win.start_time - 0.005) * 100))  # windows start on (de-jittered) xela ticks
    np.testing.assert_array_equal(win.frames["xela"], ep.frames["xela"][i:i + 20])
    nearest = int(np.argmin(np.abs(ep.wrench_timestamps - ep.timestamps["xela"][i + 19])))
    np.testing.assert_array_equal(win.wrench, ep.wrench[nearest])


def _spec(tmp_path, episodes_yaml, **top):
  path = tmp_path / "spec.yaml"
  path.write_text(yaml.safe_dump({"name": "t", **top, "episodes": episodes_yaml}))
  return path


def test_spec_errors_name_the_key_and_episode(tmp_path):
  with pytest.raises(SpecError, match=r"episode 'e1', sensor 'xela': unknown key\(s\) \['colums'\]"):
    ingest.ingest(_spec(tmp_path, [{"id": "e1", "sensors": {"xela": {"csv": "a.csv", "colums": ["a"]}}}]),
                  tmp_path / "o", progress=False)
  with pytest.raises(SpecError, match=r"episode 'e2': unknown sensor 'nosuch'"):
    ingest.ingest(_spec(tmp_path, [{"id": "e2", "sensors": {"nosuch": {"csv": "a.csv"}}}]), tmp_path / "o",
                  progress=False)
  with pytest.raises(SpecError, match=r"episode 'e3', sensor 'dtact9': optical sensor needs video or images"):
    ingest.ingest(_spec(tmp_path, [{"id": "e3", "sensors": {"dtact9": {"csv": "a.csv"}}}]), tmp_path / "o",
                  progress=False)
  with pytest.raises(SpecError, match=r"episode 'e4': slip: derive needs an F/T log"):
    ingest.ingest(_spec(tmp_path, [{"id": "e4", "slip": "derive", "sensors": {"xela": {"csv": "a.csv"}}}]),
                  tmp_path / "o", progress=False)
  assert not (tmp_path / "o").exists()


# --- Error cases of the issue: each names the file, the episode and what is wrong; nothing is written.


def _mjpeg_avi(path: pathlib.Path, frames, fps=20):
  """A Motion-JPEG AVI written by hand, so a test can put frames of different sizes in it."""
  def chunk(tag, data):
    return tag + struct.pack("<I", len(data)) + data + (b"\0" if len(data) % 2 else b"")

  def lst(tag, data):
    return b"LIST" + struct.pack("<I", len(data) + 4) + tag + data

  jpgs = [cv2.imencode(".jpg", f)[1].tobytes() for f in frames]
  h, w = frames[0].shape[:2]
  n = len(frames)
  avih = struct.pack("<14I", 1000000 // fps, 0, 0, 0x10, n, 0, 1, 0, w, h, 0, 0, 0, 0)
  strh = b"vidsMJPG" + struct.pack("<IHHIIIIIIIIhhhh", 0, 0, 0, 0, 1, fps, 0, n, 0, 0xFFFFFFFF, 0, 0, 0, w, h)
  strf = struct.pack("<IiiHH4sIiiII", 40, w, h, 1, 24, b"MJPG", w * h * 3, 0, 0, 0, 0)
  movi, idx = b"", b""
  for j in jpgs:
    idx += b"00dc" + struct.pack("<III", 0x10, len(movi) + 4, len(j))
    movi += chunk(b"00dc", j)
  body = b"AVI " + lst(b"hdrl", chunk(b"avih", avih) + lst(b"strl", chunk(b"strh", strh) + chunk(b"strf", strf)))
  body += lst(b"movi", movi) + chunk(b"idx1", idx)
  path.write_bytes(b"RIFF" + struct.pack("<I", len(body)) + body)
  return jpgs


@pytest.fixture
def recording(tmp_path):
  """A good two-sensor recording (video + CSV) and its spec; tests break one file of it."""
  spec = ingest_export.export_recording([_episode(7)], tmp_path / "rec", optical="video")
  return tmp_path / "rec", spec


def _ingest_fails(spec, out, *pieces):
  with pytest.raises((RecordingError, SpecError)) as info:
    ingest.ingest(spec, out, progress=False)
  message = str(info.value)
  for piece in ("episode 'pretrain/007'",) + pieces:
    assert piece in message, (piece, message)
  assert not out.exists()
  assert not [p for p in out.parent.iterdir() if p.name.startswith(f".{out.name}.ingest")]
  return message


def _point_video_at(spec, path: pathlib.Path):
  d = yaml.safe_load(spec.read_text())
  d["episodes"][0]["sensors"]["dtact9"]["video"] = str(path)
  spec.write_text(yaml.safe_dump(d))


def test_error_video_that_will_not_open(recording, tmp_path):
  rec, spec = recording
  (rec / "ep0000" / "dtact9.mp4").write_bytes(b"not a video" * 100)
  _ingest_fails(spec, tmp_path / "out", "dtact9.mp4", "sensor 'dtact9'", "cannot open video")


def test_error_video_that_will_not_decode(recording, tmp_path):
  rec, spec = recording
  frames = [np.full((24, 32, 3), 10 * k, np.uint8) for k in range(24)]
  path = rec / "ep0000" / "broken.avi"
  jpgs = _mjpeg_avi(path, frames)
  data = bytearray(path.read_bytes())
  at = data.index(jpgs[10]) + 2  # wipe frame 10's JPEG data after its start marker
  data[at:at + len(jpgs[10]) - 2] = bytes(len(jpgs[10]) - 2)
  path.write_bytes(bytes(data))
  _point_video_at(spec, path)
  _ingest_fails(spec, tmp_path / "out", "broken.avi", "cannot decode video: decoded 10 of the 24 frames")


def test_error_frame_size_change_mid_video(recording, tmp_path):
  rec, spec = recording
  frames = [np.full((24, 32, 3), 10 * k, np.uint8) for k in range(24)]
  frames[13] = np.full((12, 16, 3), 99, np.uint8)
  _mjpeg_avi(rec / "ep0000" / "resized.avi", frames)
  _point_video_at(spec, rec / "ep0000" / "resized.avi")
  _ingest_fails(spec, tmp_path / "out", "resized.avi",
                "frame-size change mid-video: frame 13 is coded at 12x16, earlier frames are 24x32")


def test_error_frame_size_change_in_image_folder(tmp_path):
  spec = ingest_export.export_recording([_episode(7)], tmp_path / "rec", optical="images")
  cv2.imwrite(str(tmp_path / "rec" / "ep0000" / "dtact9" / "frame_5.png"), np.zeros((10, 10, 3), np.uint8))
  _ingest_fails(spec, tmp_path / "out", "frame_5.png", "frame-size change: image 5 is 10x10, earlier images are 24x32")


def _edit_csv(path: pathlib.Path, edit):
  lines = path.read_text().splitlines()
  edit(lines)
  path.write_text("\n".join(lines) + "\n")


def test_error_timestamps_that_go_backwards(recording, tmp_path):
  rec, spec = recording
  def swap(lines):
    lines[31], lines[32] = lines[32], lines[31]  # rows 30 and 31 of the xela log
  _edit_csv(rec / "ep0000" / "xela.csv", swap)
  _ingest_fails(spec, tmp_path / "out", "xela.csv", "sensor 'xela'",
                "timestamps go backwards: time goes backwards at row 31")
  # The same for a video's timestamps file.
  spec2 = ingest_export.export_recording([_episode(7)], tmp_path / "rec2")
  _edit_csv(tmp_path / "rec2" / "ep0000" / "dtact9_timestamps.csv", lambda l: l.__setitem__(5, "0.0"))
  _ingest_fails(spec2, tmp_path / "out", "dtact9_timestamps.csv", "timestamps go backwards")


def test_error_csv_with_missing_columns(recording, tmp_path):
  rec, spec = recording
  d = yaml.safe_load(spec.read_text())
  d["episodes"][0]["sensors"]["xela"]["columns"] = [f"c{c}" for c in range(47)] + ["c48"]
  spec.write_text(yaml.safe_dump(d))
  _ingest_fails(spec, tmp_path / "out", "xela.csv", "missing columns ['c48']")
  d["episodes"][0]["sensors"]["xela"].pop("columns")
  spec.write_text(yaml.safe_dump(d))
  good = (rec / "ep0000" / "xela.csv").read_text()
  _edit_csv(rec / "ep0000" / "xela.csv", lambda l: l.__setitem__(9, l[9].rsplit(",", 1)[0]))
  _ingest_fails(spec, tmp_path / "out", "xela.csv", "line 10 has 48 fields, the header has 49 (missing columns?)")
  (rec / "ep0000" / "xela.csv").write_text(good)
  def drop_column(lines):
    lines[:] = [",".join(l.split(",")[:-1]) for l in lines]
  _edit_csv(rec / "ep0000" / "xela.csv", drop_column)
  _ingest_fails(spec, tmp_path / "out", "xela.csv", "47 value columns, the sensor has 48 channels")


def test_error_csv_with_nans(recording, tmp_path):
  rec, spec = recording
  def blank(lines):
    cells = lines[20].split(",")
    cells[4] = ""  # c3 of row 19
    lines[20] = ",".join(cells)
  _edit_csv(rec / "ep0000" / "xela.csv", blank)
  _ingest_fails(spec, tmp_path / "out", "xela.csv", "1 NaN/empty/infinite values; first at line 21, column 'c3'")
  _edit_csv(rec / "ep0000" / "xela.csv", lambda l: l.__setitem__(20, l[20].replace(",,", ",nan,")))
  _ingest_fails(spec, tmp_path / "out", "xela.csv", "column 'c3'")


def test_error_sensors_that_never_overlap(recording, tmp_path):
  rec, spec = recording
  d = yaml.safe_load(spec.read_text())
  d["episodes"][0]["sensors"]["xela"]["time_offset_s"] += 30.0  # a wrong clock offset
  spec.write_text(yaml.safe_dump(d))
  _ingest_fails(spec, tmp_path / "out", "sensors never overlap in time", "xela covers [30.",
                "dtact9 covers [0.")


def test_failure_after_good_episodes_writes_nothing(tmp_path):
  episodes = [_episode(0), _episode(7)]
  spec = ingest_export.export_recording(episodes, tmp_path / "rec", optical="images")
  _edit_csv(tmp_path / "rec" / "ep0001" / "xela.csv", lambda l: l.__setitem__(3, l[3].replace(",", ",x", 1)))
  out = tmp_path / "out"
  message = _ingest_fails(spec, out, "ep0001/xela.csv", "is not a number")
  assert "line 4" in message


def test_cli_reports_windows_and_errors(tmp_path, capsys):
  spec = ingest_export.export_recording([_episode(2)], tmp_path / "rec", optical="images")
  assert ingest_cli.main(["--spec", str(spec), "--out", str(tmp_path / "out"), "--quiet"]) == 0
  captured = capsys.readouterr()
  summary = json.loads(captured.out)
  assert summary["windows"] == 11 and summary["windows_dropped"] == 0
  assert "11 windows, 0 dropped as not aligned" in captured.err
  # Existing output is refused, with the path; --append adds a second shard.
  assert ingest_cli.main(["--spec", str(spec), "--out", str(tmp_path / "out"), "--quiet"]) == 2
  assert "already exists" in capsys.readouterr().err
  spec2 = ingest_export.export_recording([_episode(5)], tmp_path / "rec2", optical="images", name="session2")
  assert ingest_cli.main(["--spec", str(spec2), "--out", str(tmp_path / "out"), "--append", "--quiet"]) == 0
  ds = hpt_store.open_dataset(tmp_path / "out")
  assert ds.shard_names == ["exported", "session2"] and ds.num_windows == 22
  assert [r["shard"] for r in ds.manifest["provenance"]["recordings"]] == ["exported", "session2"]


def test_sensor_registered_inline_in_the_spec_travels_with_the_data(tmp_path):
  rng = np.random.default_rng(0)
  t = (np.arange(150) + 0.5) / 50.0
  values = rng.standard_normal((150, 36)).astype(np.float32)
  np.savetxt(tmp_path / "p.csv", np.c_[t, values], fmt="%.9g", delimiter=",",
             header=",".join(["time"] + [f"p{i}" for i in range(36)]), comments="")
  sensor = {"name": "inline_pad", "family": "taxel", "rate_hz": 50, "frame_shape": [36], "patch_time": 2,
            "layout": "6x6 pressure pad"}
  spec = _spec(tmp_path, [{"id": "s0", "sensors": {"inline_pad": {"csv": "p.csv", "reference": {"frame": 0}}}}],
               sensors=[sensor])
  summary = ingest.ingest(spec, tmp_path / "out", progress=False)
  assert summary["registered_sensors"] == ["inline_pad"] and summary["windows"] == 15
  manifest = hpt_store.read_manifest(tmp_path / "out")
  assert manifest["sensors"]["inline_pad"]["spec"]["layout"] == "6x6 pressure pad"
  ds = hpt_store.open_dataset(tmp_path / "out")
  win = ds.read_window(0)
  np.testing.assert_array_equal(win.reference["inline_pad"], values[0])
  i = _first(type("E", (), {"timestamps": {"inline_pad": t}})(), "inline_pad", win.start_time)
  np.testing.assert_array_equal(win.frames["inline_pad"], values[i:i + 10])


def test_example_spec_parses_and_registers_its_sensors():
  root = pathlib.Path(__file__).resolve().parents[1]
  spec = recording_spec.load(root / "examples" / "recording.yaml")
  assert set(spec.registered) == {"press6", "pad4"} and sensors.get("press6").frames_per_window == 10
  grasp, slip, pad = spec.episodes
  assert (grasp.split, grasp.sensors, grasp.sources["xela"].time_scale) == ("pretrain", ("dtact9", "xela"), 1e-3)
  assert grasp.sources["xela"].columns[:4] == ("x0", "y0", "z0", "x1")
  assert (slip.slip, slip.ft.rate_hz, slip.sources["gsmini"].kind, slip.fold) == ("derive", 500.0, "images", "test")
  assert slip.sources["gsmini"].reference.file.name == "gsmini_background.png"
  assert pad.sources["press6"].kind == "npz" and pad.sources["press6"].reference.first_frames == 2
  assert spec.pairs == (("xela", "dtact9"),) and spec.slip_params.threshold == 8.0


def test_video_without_timestamps_file_uses_container_times_and_npy_logs(tmp_path):
  ep = _episode(8)
  spec_path = ingest_export.export_recording([ep], tmp_path / "rec", optical="video")
  spec = yaml.safe_load(spec_path.read_text())
  cam = spec["episodes"][0]["sensors"]["dtact9"]
  del cam["timestamps"]
  cam["time_offset_s"] = 0.0  # container times start at 0 s on the episode clock
  # The xela log as NPY [N, 1 + C] with time in column 0.
  csv = np.loadtxt(tmp_path / "rec" / "ep0000" / "xela.csv", delimiter=",", skiprows=1)
  np.save(tmp_path / "rec" / "ep0000" / "xela.npy", csv)
  xela = spec["episodes"][0]["sensors"]["xela"]
  xela.pop("csv"), xela.pop("time_column")
  xela["npy"] = "ep0000/xela.npy"
  del spec["episodes"][0]["window_starts_s"]
  spec_path.write_text(yaml.safe_dump(spec))
  summary = ingest.ingest(spec_path, tmp_path / "out", progress=False)
  report = summary["per_episode"][0]
  assert report["recorded"] == {"dtact9": 24, "xela": 120} and report["gaps"] == {"dtact9": 0, "xela": 0}
  assert abs(report["grid_origin_s"]["dtact9"]) < 1e-9  # frame k at k / 20 s exactly
  assert summary["windows"] == 6 and summary["windows_dropped"] == 0  # every 0.2 s from 0 s
  ds = hpt_store.open_dataset(tmp_path / "out")
  for w in range(ds.num_windows):
    win = ds.read_window(w)
    k = int(round(win.start_time * 20))
    i = _first(ep, "xela", win.start_time)
    np.testing.assert_array_equal(win.frames["xela"], ep.frames["xela"][i:i + 20])
    assert np.abs(win.frames["dtact9"].astype(float) - ep.frames["dtact9"][k:k + 4]).mean() < 5
