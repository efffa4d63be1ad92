"""Every program's help lists each of its flags with a one-line meaning.

The programs are found by scanning data_pipelines/, benchmarks/ and experiments/ for modules
with an `if __name__ == "__main__":` block, so a new program is covered without editing this
file. Each module's flags come from its source (`ast`): argparse `add_argument(...)` calls, and
absl `flags.DEFINE_*(...)` / `config_flags.DEFINE_config_*(...)` calls. Every flag must have a
non-empty help string in the source, and `python -m <module> --help` (argparse) or
`--helpshort` (absl: only the module's own flags) must list the flag with that text after it.
The programs run in parallel subprocesses, two at a time.
"""

from __future__ import annotations

import ast
import concurrent.futures
import dataclasses
import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
ROOTS = ("data_pipelines", "benchmarks", "experiments")
TIMEOUT_S = 120

# absl DEFINE_* functions whose help is not the third positional argument.
_ABSL_HELP_INDEX = {"DEFINE_enum": 3, "DEFINE_multi_enum": 3, "DEFINE_enum_class": 3,
                    "DEFINE_multi_enum_class": 3}
_ABSL_NO_HELP = {"DEFINE_flag", "DEFINE_alias"}  # a Flag object / another flag's alias


@dataclasses.dataclass(frozen=True)
class Flag:
  name: str  # as shown in the help: "--x" (argparse option), "x" (positional), "x" (absl)
  help: ast.expr | None  # the help argument's expression, None where there is none
  line: int


@dataclasses.dataclass(frozen=True)
class Program:
  module: str
  path: Path
  kind: str  # "argparse", "absl" or "none" (a __main__ block without a command line)
  flags: tuple[Flag, ...]


def _is_main_guard(node: ast.stmt) -> bool:
  if not (isinstance(node, ast.If) and isinstance(node.test, ast.Compare) and len(node.test.ops) == 1
          and isinstance(node.test.ops[0], ast.Eq)):
    return False
  sides = [node.test.left, node.test.comparators[0]]
  return (any(isinstance(s, ast.Name) and s.id == "__name__" for s in sides)
          and any(isinstance(s, ast.Constant) and s.value == "__main__" for s in sides))


def _const_str(node: ast.expr | None) -> str | None:
  try:
    value = ast.literal_eval(node) if node is not None else None
  except ValueError:
    return None
  return value if isinstance(value, str) else None


def _argparse_flags(tree: ast.Module) -> list[Flag]:
  out = []
  for node in ast.walk(tree):
    if not (isinstance(node, ast.Call) and isinstance(node.func, ast.Attribute)
            and node.func.attr == "add_argument"):
      continue
    kw = {k.arg: k.value for k in node.keywords}
    help_ = kw.get("help")
    if isinstance(help_, ast.Attribute) and help_.attr == "SUPPRESS":
      continue  # hidden on purpose (argparse.SUPPRESS)
    names = [s for s in (_const_str(a) for a in node.args) if s]
    assert names, f"line {node.lineno}: add_argument without a literal flag name"
    options = [n for n in names if n.startswith("--")] or [n for n in names if n.startswith("-")]
    if options:
      name = options[0]
    else:  # a positional: shown under its metavar, else its name
      name = _const_str(kw.get("metavar")) or names[0]
    out.append(Flag(name, help_, node.lineno))
  return out


def _absl_flags(tree: ast.Module) -> list[Flag]:
  out = []
  for node in ast.walk(tree):
    if not (isinstance(node, ast.Call) and isinstance(node.func, ast.Attribute)
            and node.func.attr.startswith("DEFINE_") and node.func.attr not in _ABSL_NO_HELP):
      continue
    kw = {k.arg: k.value for k in node.keywords}
    name = _const_str(node.args[0] if node.args else kw.get("name"))
    assert name, f"line {node.lineno}: {node.func.attr} without a literal flag name"
    index = _ABSL_HELP_INDEX.get(node.func.attr, 2)
    help_ = node.args[index] if len(node.args) > index else kw.get("help", kw.get("help_string"))
    out.append(Flag(name, help_, node.lineno))
  return out


def _uses_absl(tree: ast.Module) -> bool:
  for node in ast.walk(tree):
    if isinstance(node, ast.ImportFrom) and node.module and node.module.split(".")[0] == "absl":
      return True
    if isinstance(node, ast.Import) and any(a.name.split(".")[0] == "absl" for a in node.names):
      return True
  return False


def discover() -> list[Program]:
  programs = []
  for root in ROOTS:
    for path in sorted((REPO / root).rglob("*.py")):
      if "__pycache__" in path.parts:
        continue
      tree = ast.parse(path.read_text(), filename=str(path))
      if not any(_is_main_guard(n) for n in tree.body):
        continue
      parts = path.relative_to(REPO).with_suffix("").parts
      module = ".".join(parts[:-1] if parts[-1] == "__main__" else parts)
      absl_flags, argparse_flags = _absl_flags(tree), _argparse_flags(tree)
      if absl_flags or _uses_absl(tree):
        kind, found = "absl", absl_flags
      elif argparse_flags or "argparse" in path.read_text():
        kind, found = "argparse", argparse_flags
      else:
        kind, found = "none", []
      programs.append(Program(module, path, kind, tuple(found)))
  return programs


PROGRAMS = discover()


def _run(program: Program) -> subprocess.CompletedProcess:
  env = dict(os.environ, JAX_PLATFORMS="cpu", HTT_ALLOCATOR="system")
  arg = "--helpshort" if program.kind == "absl" else "--help"
  return subprocess.run([sys.executable, "-m", program.module, arg], cwd=REPO, env=env,
                        capture_output=True, text=True, timeout=TIMEOUT_S)


@pytest.fixture(scope="module")
def helps():
  """module -> future of its help run; all are submitted at once, two run at a time."""
  with concurrent.futures.ThreadPoolExecutor(max_workers=2) as pool:
    futures = {p.module: pool.submit(_run, p) for p in PROGRAMS}
    yield futures
    for f in futures.values():
      f.cancel()


def _squash(text: str) -> str:
  """Without whitespace: help text is wrapped (and broken at hyphens) to the terminal width."""
  return re.sub(r"\s+", "", text)


def _argparse_entries(out: str) -> dict[str, str]:
  """Flag -> its help text, from argparse's option and positional sections."""
  entries, current, in_sections = {}, None, False
  for line in out.splitlines():
    if line and not line[0].isspace():  # a section title ("options:"); before it: usage, description
      in_sections = line.rstrip().endswith(":") and not line.startswith("usage:")
      current = None
      continue
    if not in_sections or not line.strip():
      continue
    if re.match(r"  \S", line):  # an entry: "  --x X      help" or "  --long_name LONG_NAME"
      invocation, *rest = re.split(r"\s{2,}", line.strip(), maxsplit=1)
      current = [rest[0] if rest else ""]
      for part in invocation.split(", "):
        entries[part.split()[0]] = current
    elif current is not None:  # the help's continuation lines
      current.append(line.strip())
  return {k: " ".join(v).strip() for k, v in entries.items()}


def _absl_entries(out: str) -> dict[str, tuple[str, str]]:
  """Flag -> (text after "--flag:" on its line, that text with its continuation lines)."""
  entries, current = {}, None
  for line in out.splitlines():
    m = re.match(r"(\s+)--(?:\[no\])?([\w.-]+):(.*)$", line)
    if m:
      current = (len(m.group(1)), m.group(2), [m.group(3).strip()])
      entries[current[1]] = current
    elif current is not None and line.strip() and len(line) - len(line.lstrip()) > current[0]:
      current[2].append(line.strip())
    else:
      current = None
  return {name: (lines[0], " ".join(lines)) for _, name, lines in entries.values()}


def test_discovery_finds_the_programs():
  roots = {p.module.split(".")[0] for p in PROGRAMS}
  assert roots == set(ROOTS), f"programs found only under {sorted(roots)}"
  assert any(p.kind == "absl" for p in PROGRAMS) and any(p.kind == "argparse" for p in PROGRAMS)
  assert all(p.flags for p in PROGRAMS if p.kind != "none"), [p.module for p in PROGRAMS if not p.flags]


@pytest.mark.timeout(TIMEOUT_S * len(PROGRAMS))
@pytest.mark.parametrize("program", PROGRAMS, ids=[p.module for p in PROGRAMS])
def test_help_lists_every_flag(program: Program, helps):
  where = program.path.relative_to(REPO)
  for flag in program.flags:  # the source first: each flag has a non-empty help string
    text = _const_str(flag.help)
    assert flag.help is not None and text != "", f"{where}:{flag.line}: {flag.name} has no help string"
    assert text is None or text.strip(), f"{where}:{flag.line}: {flag.name} has an empty help string"

  proc = helps[program.module].result()
  out = proc.stdout + proc.stderr
  assert "Traceback" not in out, f"{program.module} --help:\n{out[-3000:]}"
  if program.kind == "none":  # a __main__ block that only points elsewhere: it must say something
    assert out.strip(), f"{program.module} printed nothing"
    return
  if program.kind == "absl":  # absl's --help / --helpshort exit with status 1 by design
    assert proc.returncode in (0, 1) and "--helpfull" in proc.stdout, f"rc {proc.returncode}:\n{out[-3000:]}"
    entries = _absl_entries(proc.stdout)
  else:
    assert proc.returncode == 0, f"{program.module} --help: rc {proc.returncode}:\n{out[-3000:]}"
    entries = {k: (v, v) for k, v in _argparse_entries(proc.stdout).items()}

  for flag in program.flags:
    assert flag.name in entries, f"{where}:{flag.line}: {flag.name} is not in the help:\n{proc.stdout}"
    first, whole = entries[flag.name]
    assert (first if program.kind == "absl" else whole), f"{flag.name} has no text in the help:\n{proc.stdout}"
    text = _const_str(flag.help)
    if text and "%" in text:  # argparse fills in %(default)s and the like
      text = text.split("%")[0]
    if text and text.strip():
      assert _squash(text) in _squash(whole), (
          f"{where}:{flag.line}: the help of {flag.name} is {whole!r}, not {text!r}")
