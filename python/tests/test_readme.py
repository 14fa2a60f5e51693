"""The READMEs' training loops run as written (shell blocks via GSE_BIN): python/README's
"One training step" and the top-level README's "Training in PyTorch"."""

from __future__ import annotations

import re
import subprocess
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
SECTIONS = {
    "python": (ROOT / "python" / "README.md", "## One training step"),
    "top": (ROOT / "README.md", "## Training in PyTorch"),
}


def blocks(which, lang):
    readme, heading = SECTIONS[which]
    section = readme.read_text().split(heading, 1)[1].split("\n## ", 1)[0]
    return re.findall(rf"```{lang}\n(.*?)```", section, flags=re.S)


def run_shell(gse, block, cwd):
    for line in block.splitlines():
        cmd = line.split("#", 1)[0].split()
        if not cmd:
            continue
        assert cmd[0] == "gse", line
        proc = subprocess.run([gse.exe, *cmd[1:]], cwd=cwd, capture_output=True, text=True)
        assert proc.returncode == 0, f"{line}\n{proc.stdout}\n{proc.stderr}"


@pytest.mark.parametrize("which", sorted(SECTIONS))
def test_readme_example_runs(gse, tmp_path, monkeypatch, which):
    sh, py = blocks(which, "sh"), blocks(which, "python")
    assert len(sh) == 2 and len(py) == 1
    monkeypatch.chdir(tmp_path)
    run_shell(gse, sh[0], tmp_path)
    exec(compile(py[0], str(SECTIONS[which][0]), "exec"), {})
    run_shell(gse, sh[1], tmp_path)
    assert (tmp_path / "merged" / "model.safetensors").is_file()
    assert (tmp_path / "lora" / "adapter_model.safetensors").is_file()
