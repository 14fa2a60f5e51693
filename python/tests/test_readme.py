"""The README's one-training-step example runs as written (shell blocks via GSE_BIN)."""

from __future__ import annotations

import re
import subprocess
from pathlib import Path

README = Path(__file__).resolve().parents[1] / "README.md"


def blocks(lang):
    text = README.read_text()
    section = text.split("## One training step", 1)[1].split("\n## ", 1)[0]
    return re.findall(rf"```{lang}\n(.*?)```", section, flags=re.S)


def run_shell(gse, block, cwd):
    for line in block.splitlines():
        cmd = line.split("#", 1)[0].split()
        if not cmd:
            continue
        assert cmd[0] == "gse", line
        proc = subprocess.run([gse.exe, *cmd[1:]], cwd=cwd, capture_output=True, text=True)
        assert proc.returncode == 0, f"{line}\n{proc.stdout}\n{proc.stderr}"


def test_readme_example_runs(gse, tmp_path, monkeypatch):
    sh, py = blocks("sh"), blocks("python")
    assert len(sh) == 2 and len(py) == 1
    monkeypatch.chdir(tmp_path)
    run_shell(gse, sh[0], tmp_path)
    exec(compile(py[0], str(README), "exec"), {})
    run_shell(gse, sh[1], tmp_path)
    assert (tmp_path / "merged" / "model.safetensors").is_file()
