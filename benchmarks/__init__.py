"""Benchmarks: programs that print numbers and JSON (`python -m benchmarks.<name>`), never tests.

The top layer: may import `experiments`, `data_pipelines` and `htt_jax`.
"""
