"""The entry points' switch to tcmalloc: re-executes the same command once, or not at all."""

import json
import os
import subprocess
import sys

import pytest

from experiments.runtime import allocator
from tests.conftest import REPO

# Prints what the process sees after `use_tcmalloc` returned; `find_tcmalloc` may be replaced
# first (FIND), in the first process and in the re-executed one alike.
SCRIPT = """
import json, os, sys
from experiments.runtime import allocator
{find}
allocator.use_tcmalloc()
print(json.dumps({{"argv": sys.argv[1:], "loaded": allocator.loaded(),
                  "preload": os.environ.get("LD_PRELOAD", ""),
                  "tried": os.environ.get(allocator._TRIED, "")}}))
"""


def _run(find: str = "", **env) -> dict:
  full = {k: v for k, v in os.environ.items() if k not in ("LD_PRELOAD", allocator._TRIED)}
  full.update(env, PYTHONPATH=str(REPO))
  out = subprocess.run([sys.executable, "-c", SCRIPT.format(find=find), "a", "--b=c"],
                       env=full, cwd=REPO, capture_output=True, text=True, timeout=60)
  assert out.returncode == 0, out.stderr
  return json.loads(out.stdout.strip().splitlines()[-1])


def test_a_preload_that_does_not_take_runs_the_command_once_more_and_stops():
  # A library that is not tcmalloc: the process is re-executed with it preloaded and the same
  # arguments, and the re-executed process, still on glibc, must not execute itself again.
  res = _run(find="allocator.find_tcmalloc = lambda: 'libm.so.6'")
  assert res == {"argv": ["a", "--b=c"], "loaded": "glibc", "preload": "libm.so.6", "tried": "1"}


def test_without_a_library_or_when_told_the_process_is_left_alone():
  assert _run(find="allocator.find_tcmalloc = lambda: None") == {
      "argv": ["a", "--b=c"], "loaded": "glibc", "preload": "", "tried": ""}
  assert _run(find="allocator.find_tcmalloc = lambda: 'libm.so.6'", HTT_ALLOCATOR="system") == {
      "argv": ["a", "--b=c"], "loaded": "glibc", "preload": "", "tried": ""}


@pytest.mark.skipif(allocator.find_tcmalloc() is None, reason="this machine has no tcmalloc")
def test_where_the_machine_has_tcmalloc_the_process_runs_on_it():
  res = _run()
  assert res["loaded"] == "tcmalloc" and res["argv"] == ["a", "--b=c"]
  assert os.path.basename(res["preload"]).startswith("libtcmalloc")


def test_an_unknown_choice_names_the_variable(monkeypatch):
  monkeypatch.setenv("HTT_ALLOCATOR", "jemalloc")
  with pytest.raises(ValueError, match="HTT_ALLOCATOR='jemalloc'"):
    allocator.choice()
  with pytest.raises(SystemExit, match="HTT_ALLOCATOR"):
    allocator.use_tcmalloc()
