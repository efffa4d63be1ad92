"""The layers import one way (benchmarks -> experiments -> data_pipelines -> htt_jax), and a model
user's `import htt_jax` stays light."""

import ast
import json
import subprocess
import sys
from pathlib import Path

import pytest

from tests.conftest import REPO

# A package may import the packages below it, never one above.
LAYERS = ("htt_jax", "data_pipelines", "experiments", "benchmarks")


def upward_imports(root: Path) -> list[str]:
  """Every import (top-level or inside a function) of a higher layer, as 'file:line: a -> b'."""
  found = []
  for rank, package in enumerate(LAYERS):
    for path in sorted((root / package).rglob("*.py")):
      tree = ast.parse(path.read_text(), filename=str(path))
      for node in ast.walk(tree):
        if isinstance(node, ast.Import):
          targets = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
          targets = [node.module]
        else:
          continue
        for target in targets:
          top = target.split(".")[0]
          if top in LAYERS and LAYERS.index(top) > rank:
            found.append(f"{path.relative_to(root)}:{node.lineno}: {package} -> {target}")
  return found


def test_imports_go_one_way():
  assert upward_imports(REPO) == []


@pytest.mark.parametrize("package,statement,line", [
    ("htt_jax", "from data_pipelines import pipeline", 2),
    ("htt_jax", "def f():\n  import experiments.training.trainer", 3),
    ("data_pipelines", "from benchmarks.step import measure", 2),
])
def test_an_upward_import_is_found(tmp_path, package, statement, line):
  for p in LAYERS:
    (tmp_path / p).mkdir()
    (tmp_path / p / "__init__.py").write_text("import htt_jax\n")
  (tmp_path / package / "sub").mkdir()
  (tmp_path / package / "sub" / "bad.py").write_text(f"import numpy\n{statement}\n")
  found = upward_imports(tmp_path)
  assert len(found) == 1 and found[0].startswith(f"{package}/sub/bad.py:{line}: "), found


def _modules_after(code: str) -> list[str]:
  r = subprocess.run([sys.executable, "-c", code + "\nimport json, sys\nprint(json.dumps(sorted(sys.modules)))"],
                     cwd=REPO, capture_output=True, text=True, env={"JAX_PLATFORMS": "cpu", "PATH": "/usr/bin:/bin"})
  assert r.returncode == 0, r.stderr[-2000:]
  return json.loads(r.stdout.splitlines()[-1])


def _outside_the_model_library(modules):
  return [m for m in modules if m.split(".")[0] in ("data_pipelines", "experiments", "benchmarks", "grain",
                                                     "optax", "tensorboardX", "matplotlib")]


def test_import_htt_jax_is_light():
  assert "jax" not in _modules_after("import htt_jax")
  modules = _modules_after("import htt_jax\nf = htt_jax.encode\nb = htt_jax.load_backbone\n"
                           "import sys, htt_jax.encode\n"
                           "assert f is sys.modules['htt_jax.encode'].encode and callable(htt_jax.encode)")
  assert _outside_the_model_library(modules) == []
  assert not [m for m in modules if m.startswith("orbax")], "Orbax before a backbone is loaded"
  assert not [m for m in modules if m.startswith("htt_jax.pretraining")]


def test_loading_and_encoding_pull_in_only_orbax_for_the_restore():
  fixture = REPO / "tests" / "fixtures" / "v0_layout"
  modules = _modules_after(
      "import numpy as np, htt_jax\n"
      f"bb = htt_jax.load_backbone({str(fixture / 'backbone')!r})\n"
      "z = htt_jax.encode(bb, 'xela', np.zeros((20, 48), np.float32), reference=np.zeros(48, np.float32))\n"
      "assert z.shape == (bb.model.config.dim,)")
  assert _outside_the_model_library(modules) == []
  assert "orbax.checkpoint" in modules
  assert not [m for m in modules if m.startswith("htt_jax.pretraining")]


def _package_dirs():
  return sorted(p.parent for layer in LAYERS[:3] for p in (REPO / layer).rglob("__init__.py"))


@pytest.mark.parametrize("package", _package_dirs(), ids=lambda p: str(p.relative_to(REPO)))
def test_each_package_docstring_names_its_files(package):
  """The tree is described where a reader meets it: a new file or folder must be named there."""
  doc = ast.get_docstring(ast.parse((package / "__init__.py").read_text())) or ""
  parts = [p.stem for p in package.glob("*.py") if p.stem not in ("__init__", "__main__")]
  parts += [p.name for p in package.iterdir() if (p / "__init__.py").exists()]
  missing = [name for name in parts if name not in doc]
  assert not missing, f"{package.relative_to(REPO)}/__init__.py does not name {missing}"


def test_readme_layout_names_every_subpackage():
  readme = (REPO / "README.md").read_text()
  layout = readme[readme.index("## Layout"):].split("```")[1]
  missing = [f"{p.name}/" for p in _package_dirs() if p.parent != REPO and f"{p.name}/" not in layout]
  assert not missing, missing


def test_config_paths_resolve_from_the_repository_anywhere(tmp_path, monkeypatch):
  """Programs accept configs as README paths (experiments/configs/...) from any directory."""
  from experiments.evaluation.probe import run as probes
  from experiments.evaluation.reproduce import run as reproduce

  monkeypatch.chdir(tmp_path)
  assert probes.model_config_from_file("experiments/configs/htt_tiny.py").dim > 0
  assert reproduce.load_config("experiments/configs/htt_tiny.py", tmp_path).model.dim > 0
