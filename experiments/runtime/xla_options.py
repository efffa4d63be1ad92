"""XLA:CPU compiler options the programs turn on by default (standard library only).

XLA reads `XLA_FLAGS` once, when a process first uses a device, so the options are set before
anything else: `use_defaults()` adds `DEFAULT` to `XLA_FLAGS`, and `allocator.use_tcmalloc()`,
which every `experiments.*` and `benchmarks.*` entry point calls first, calls it. An option is in
`DEFAULT` only where it kept the numbers: the losses of 50 CPU-default steps within 1e-5
relative of XLA's own defaults (tests/test_xla_options.py, `-m slow`); BUILD_NOTES
(Performance) gives each option tried and what it did to the step.

`HTT_XLA_OPTIONS=none` keeps XLA's defaults; a flag already named in `XLA_FLAGS` is left as
given there (the user's value wins). The options name the CPU backend only; on an accelerator
they change nothing but the host's own computations.
"""

from __future__ import annotations

import os

ENV = "HTT_XLA_OPTIONS"
CHOICES = ("default", "none")
# Empty so far: of the options tried (benchmarks.xla_options, BUILD_NOTES), none is yet known to
# make the step faster. `--xla_cpu_use_onednn=true` (issue 20: "+6.6 %") changes no result bit of
# a block's gradient in this jaxlib (0.10.2) -- it is not in effect here, so its gain was noise.
DEFAULT: tuple[str, ...] = ()


def choice() -> str:
  """The choice asked for by `HTT_XLA_OPTIONS` (default "default": use `DEFAULT`)."""
  value = os.environ.get(ENV, "default")
  if value not in CHOICES:
    raise ValueError(f"environment variable {ENV}={value!r} is not one of {CHOICES}")
  return value


def _name(flag: str) -> str:
  return flag.split("=", 1)[0]


def merged(xla_flags: str, options=None) -> str:
  """`xla_flags` with every option of `options` (default: DEFAULT) whose flag it does not already
  name appended."""
  options = DEFAULT if options is None else options
  given = {_name(f) for f in xla_flags.split()}
  return " ".join([xla_flags.strip()] + [o for o in options if _name(o) not in given]).strip()


def use_defaults() -> None:
  """Adds `DEFAULT` to this process's `XLA_FLAGS` (inherited by its children), unless
  `HTT_XLA_OPTIONS=none`. Call it before the process first uses jax."""
  try:
    wanted = choice()
  except ValueError as e:
    raise SystemExit(str(e)) from e
  if wanted == "default":
    os.environ["XLA_FLAGS"] = merged(os.environ.get("XLA_FLAGS", ""))
