"""Fixtures: every input is built by the real gse binary named by ``GSE_BIN``.

A missing or non-executable ``GSE_BIN`` fails every test that needs it (it is
never skipped): build it with ``cargo build --release`` and run
``GSE_BIN=target/release/gse python -m pytest python/tests``.
"""

from __future__ import annotations

import os
import subprocess
from pathlib import Path

import pytest


def _gse_bin() -> str:
    path = os.environ.get("GSE_BIN")
    if not path:
        pytest.fail("GSE_BIN is not set: point it at the gse binary (cargo build --release; target/release/gse)")
    if not (Path(path).is_file() and os.access(path, os.X_OK)):
        pytest.fail(f"GSE_BIN=`{path}` is not an executable file")
    return path


class Gse:
    def __init__(self, exe: str):
        self.exe = exe

    def run(self, *args, check=True) -> subprocess.CompletedProcess:
        proc = subprocess.run([self.exe, *map(str, args)], capture_output=True, text=True)
        if check and proc.returncode != 0:
            raise AssertionError(
                f"`gse {' '.join(map(str, args))}` exited {proc.returncode}\n"
                f"stdout:\n{proc.stdout}\nstderr:\n{proc.stderr}"
            )
        return proc


@pytest.fixture(scope="session")
def gse() -> Gse:
    return Gse(_gse_bin())


@pytest.fixture(scope="session")
def synth(gse, tmp_path_factory):
    """`gse synth --model NAME` at the size's default scale, once per name and session."""
    made = {}

    def get(name):
        if name not in made:
            out = tmp_path_factory.mktemp(name) / "model"
            gse.run("synth", "--model", name, "--out", out, "-q")
            made[name] = out
        return made[name]

    return get


@pytest.fixture(scope="session")
def model_dir(gse, tmp_path_factory) -> Path:
    """A tiny Qwen3-VL-4B-shaped checkpoint (``gse synth``)."""
    out = tmp_path_factory.mktemp("synth") / "model"
    gse.run("synth", "--model", "qwen3-vl-4b", "--out", out, "-q")
    return out


def _init(gse, model_dir, tmp_path_factory, name, *flags) -> Path:
    out = tmp_path_factory.mktemp(name) / "adapter"
    gse.run("init", model_dir, "--out", out, "-q", *flags)
    return out


@pytest.fixture(scope="session")
def init_paper(gse, model_dir, tmp_path_factory) -> Path:
    return _init(gse, model_dir, tmp_path_factory, "paper")


@pytest.fixture(scope="session")
def init_reference(gse, model_dir, tmp_path_factory) -> Path:
    return _init(gse, model_dir, tmp_path_factory, "reference", "--convention", "reference")


@pytest.fixture(scope="session")
def init_bf16(gse, model_dir, tmp_path_factory) -> Path:
    return _init(gse, model_dir, tmp_path_factory, "bf16", "--adapter-dtype", "bf16")


@pytest.fixture(scope="session")
def init_g2(gse, model_dir, tmp_path_factory) -> Path:
    """Two generalized experts, so the 1/G average is exercised."""
    return _init(gse, model_dir, tmp_path_factory, "g2", "--generalized", "2")
