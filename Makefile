# Convenience targets; the README's two commands need nothing but Python 3.11+.
PY := .venv/bin/python

.venv/installed: pyproject.toml
	python3 -m venv .venv && .venv/bin/pip install -q -e '.[dev]' && touch $@

pretrain: .venv/installed
	$(PY) -m experiments.pretrain --config experiments/configs/htt_cpu.py --workdir runs/htt_cpu

lint: .venv/installed
	.venv/bin/ruff check .

test: .venv/installed
	$(PY) -m pytest -q

test-slow: .venv/installed
	$(PY) -m pytest -q -m slow

.PHONY: pretrain lint test test-slow
