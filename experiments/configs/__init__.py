"""Configs (ml_collections, locked; override with --config.<key>=value).

  htt_paper  every number of the paper's appendix, each with a comment naming its source
  htt_cpu    the CPU default: the paper's design scaled to 2 cores (the README's main job)
  htt_tiny   tiny shapes for the tests
"""

import importlib.util
from pathlib import Path

_REPO = Path(__file__).resolve().parents[2]


def load_file(path: str):
  """`get_config()` of a config file; a relative path is taken from the working directory, else
  from the repository root (so the README's `experiments/configs/...` works from anywhere)."""
  if not Path(path).is_file() and (_REPO / path).is_file():
    path = str(_REPO / path)
  spec = importlib.util.spec_from_file_location("_config_file", path)
  if spec is None or spec.loader is None or not Path(path).is_file():
    raise FileNotFoundError(f"{path}: not a config file")
  module = importlib.util.module_from_spec(spec)
  spec.loader.exec_module(module)
  return module.get_config()
