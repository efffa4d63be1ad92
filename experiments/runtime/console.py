"""What a program shows on the console: its own lines, warnings and errors, and no library's INFO
records unless asked with absl's `-v 0` / `--verbosity=0`. With a log directory every record,
INFO included, also goes to a file there (absl's log file: `<program>.INFO` links to the newest),
so nothing is lost.
"""

from __future__ import annotations

import shutil
from pathlib import Path

# The outermost directory `configure` made for its log file: a run that fails at start removes it
# again, so a rejected command leaves nothing behind.
_made: Path | None = None


def configure(program: str, log_dir=None) -> Path | None:
  """Call first in an absl program's `main`. Returns the log directory (None: console only).

  Under absl's `app.run` the root logger ends at INFO once jax is imported, so without this the
  console of a training run is mostly Orbax's per-save records and jax's "Unable to initialize
  backend 'tpu'".
  """
  from absl import flags, logging

  asked = flags.FLAGS["verbosity"].present
  console = logging.get_verbosity() if asked else logging.WARNING
  if log_dir is None:
    logging.set_verbosity(console)
    return None
  global _made
  log_dir = Path(log_dir).expanduser().absolute()
  _made = next((p for p in reversed((log_dir, *log_dir.parents)) if not p.exists()), None)
  log_dir.mkdir(parents=True, exist_ok=True)
  logging.get_absl_handler().use_absl_log_file(program, str(log_dir))
  logging.set_verbosity(max(console, logging.INFO))  # absl: a higher level is more verbose
  logging.set_stderrthreshold(console)
  return log_dir


class UsageError(ValueError):
  """A problem with what the user asked for (a config value, a data folder, a workdir): a program
  run through `run` shows it as one line, without a traceback."""


def run(main) -> None:
  """`absl.app.run(main)`, with a usage error or an unloadable `--config` file ending the program
  with one line `<program>: error: ...` and exit status 1."""
  import sys

  from absl import app

  program = Path(sys.argv[0]).stem  # python -m experiments.pretrain: .../experiments/pretrain.py
  if program == "__main__":  # python -m experiments.policy: .../experiments/policy/__main__.py
    program = Path(sys.argv[0]).parent.name
  try:
    app.run(main)
  except UsageError as e:
    if _made is not None:
      shutil.rmtree(_made, ignore_errors=True)
    sys.exit(f"{program}: error: {e}")
  except OSError as e:
    if "Failed loading config file" not in str(e):  # ml_collections' --config loader
      raise
    detail = [line.strip() for line in str(e).splitlines() if line.strip()][-1]
    sys.exit(f"{program}: error: --config: {detail}")
