"""The host's memory allocator: tcmalloc where the machine has it (standard library only).

XLA's CPU client allocates a step's temporaries afresh every step (336 MB at the CPU default).
glibc serves a block that large by `mmap` and returns it by `munmap`, so every step faults the
memory in again (~84,000 minor faults, ~13 % of the step's CPU time on this project's 2-core
machine); no glibc setting keeps it (BUILD_NOTES, Performance). tcmalloc keeps freed blocks
and hands them out again. It cannot be swapped in once a process runs, so the program entry
points call `use_tcmalloc()` first: it re-executes the same command with the library in
`LD_PRELOAD`, when the machine has one (Debian/Ubuntu: `apt install libtcmalloc-minimal4`), and
does nothing otherwise. `HTT_ALLOCATOR=system` keeps glibc's malloc.
"""

from __future__ import annotations

import ctypes.util
import os
import sys

from experiments.runtime import xla_options

ENV = "HTT_ALLOCATOR"
CHOICES = ("tcmalloc", "system")
# tcmalloc's own names, the full library first (both keep freed memory for reuse).
_LIBRARIES = ("tcmalloc", "tcmalloc_minimal")
# Set in the re-executed process, so that a preload that did not take cannot loop.
_TRIED = "_HTT_TCMALLOC_PRELOADED"


def choice() -> str:
  """The allocator asked for by `HTT_ALLOCATOR` (default "tcmalloc": used where found)."""
  value = os.environ.get(ENV, "tcmalloc")
  if value not in CHOICES:
    raise ValueError(f"environment variable {ENV}={value!r} is not one of {CHOICES}")
  return value


def loaded() -> str:
  """The host allocator of this process: "tcmalloc" if its library is mapped, else "glibc"."""
  try:
    with open("/proc/self/maps") as f:
      return "tcmalloc" if "libtcmalloc" in f.read() else "glibc"
  except OSError:  # not Linux: the platform's malloc
    return "system"


def find_tcmalloc() -> str | None:
  """The file name of the machine's tcmalloc library, or None."""
  for name in _LIBRARIES:
    path = ctypes.util.find_library(name)
    if path:
      return path
  return None


def use_tcmalloc() -> None:
  """Re-executes this program with tcmalloc preloaded, unless it runs with it already,
  `HTT_ALLOCATOR=system` asks for glibc's malloc, or the machine has no tcmalloc. Call it first
  in a program's `__main__` block, before threads start; it returns only when it does nothing.
  First it sets the default XLA:CPU options (`xla_options.use_defaults`: the entry points' one
  call prepares the process for both)."""
  xla_options.use_defaults()
  try:
    wanted = choice()
  except ValueError as e:
    sys.exit(str(e))
  if wanted == "system" or os.environ.get(_TRIED) or loaded() != "glibc":
    return
  library = find_tcmalloc()
  if library is None:
    return
  env = dict(os.environ)
  env["LD_PRELOAD"] = ":".join(filter(None, (library, env.get("LD_PRELOAD"))))
  env[_TRIED] = "1"
  # tcmalloc prints a line on stderr for every allocation over 1 GiB (a large train state or
  # stream cache makes some); they are not errors.
  env.setdefault("TCMALLOC_LARGE_ALLOC_REPORT_THRESHOLD", str(2**40))
  sys.stdout.flush()
  sys.stderr.flush()
  os.execve(sys.executable, [sys.executable, *sys.orig_argv[1:]], env)
