"""Fixtures of the tests that run in the vLLM venv (``scripts/vllm-env.sh``): the same
``gse`` fixture as ``python/tests`` (the binary named by ``GSE_BIN``)."""

from __future__ import annotations

import os

# vLLM's engine core in this process (no multiprocessing fork of the test runner).
os.environ.setdefault("VLLM_ENABLE_V1_MULTIPROCESSING", "0")

from tests.conftest import gse, synth  # noqa: E402,F401
