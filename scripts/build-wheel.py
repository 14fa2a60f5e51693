#!/usr/bin/env python3
"""Build the `gse` wheel: the gse binary on PATH and the `gse_torch` package, one install.

Usage: python3 scripts/build-wheel.py [--binary PATH] [--out-dir DIR] [--no-strip]
                                      [--plat-name TAG] [--force]

Without --binary, runs `cargo build --release --locked` and packs target/release/gse.
Prints the wheel's path as the last line of stdout. Standard library only.

The wheel (formats/wheel.md) holds
  gse_torch/...                   python/gse_torch (modules and families/*.json)
  gse-VERSION.data/scripts/gse    the binary (stripped unless --no-strip); pip puts it in
                                  the environment's bin/ with its mode
  gse-VERSION.dist-info/          METADATA, WHEEL, LICENSE, RECORD
and is byte-identical for the same inputs: entries sorted, every timestamp
SOURCE_DATE_EPOCH (default 1980-01-01), fixed modes. Its platform tag is the binary's
architecture (`linux_x86_64`, `linux_aarch64`), read from its ELF header; a wheel for
PyPI needs a manylinux tag, which only a build in a manylinux container can claim
honestly (pass it with --plat-name there).

The wheel is written to a temporary file in DIR and renamed into place; an existing
wheel of the same name is replaced only with --force.
"""

from __future__ import annotations

import argparse
import base64
import hashlib
import os
import re
import shutil
import subprocess
import sys
import tempfile
import time
import zipfile
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
DIST = "gse"
# ELF e_machine values and the wheel architecture names (PEP 425 platform tags).
MACHINES = {0x3E: "x86_64", 0xB7: "aarch64", 0x03: "i686", 0x15: "ppc64le"}


def die(msg: str) -> "NoReturn":  # type: ignore[name-defined]
    print(f"build-wheel.py: error: {msg}", file=sys.stderr)
    sys.exit(1)


def package_field(field: str) -> str:
    """A string field of Cargo.toml's [package] table."""
    text = (REPO / "Cargo.toml").read_text(encoding="utf-8")
    table = re.search(r"^\[package\]\n(.*?)(?=^\[|\Z)", text, re.S | re.M)
    m = table and re.search(rf'^{field}\s*=\s*"([^"]*)"', table.group(1), re.M)
    if not m:
        die(f"Cargo.toml has no [package] {field}")
    return m.group(1)


def elf_arch(binary: Path) -> str:
    with binary.open("rb") as f:
        head = f.read(20)
    if len(head) < 20 or head[:4] != b"\x7fELF":
        die(f"`{binary}` is not an ELF executable")
    if head[4] != 2:
        die(f"`{binary}` is a 32-bit ELF file; gse is built for 64-bit targets")
    order = "little" if head[5] == 1 else "big"
    machine = int.from_bytes(head[18:20], order)
    if machine not in MACHINES:
        die(f"`{binary}`: unknown ELF machine {machine:#x}; pass --plat-name")
    return MACHINES[machine]


def record_hash(data: bytes) -> str:
    digest = base64.urlsafe_b64encode(hashlib.sha256(data).digest()).rstrip(b"=")
    return "sha256=" + digest.decode("ascii")


def metadata(version: str) -> bytes:
    description = package_field("description")
    readme = (REPO / "python" / "README.md").read_text(encoding="utf-8")
    lines = [
        "Metadata-Version: 2.1",
        f"Name: {DIST}",
        f"Version: {version}",
        f"Summary: {description}",
        f"License: {package_field('license')}",
        "Requires-Python: >=3.10",
        # gse_torch's own requirements (python/pyproject.toml); the binary needs none.
        "Requires-Dist: torch",
        "Requires-Dist: safetensors",
        "Requires-Dist: blake3",
        "Provides-Extra: hf",
        'Requires-Dist: transformers; extra == "hf"',
        'Requires-Dist: peft; extra == "hf"',
        "Description-Content-Type: text/markdown",
        "",
        readme,
    ]
    return "\n".join(lines).encode("utf-8")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--binary", type=Path, help="gse binary to pack (default: a cargo release build)")
    ap.add_argument("--out-dir", type=Path, default=REPO / "dist", help="directory of the wheel (default: dist/)")
    ap.add_argument("--no-strip", action="store_true", help="pack the binary with its debug information")
    ap.add_argument("--plat-name", help="platform tag (default: linux_<the binary's architecture>)")
    ap.add_argument("--force", action="store_true", help="replace a wheel of the same name")
    args = ap.parse_args()

    version = package_field("version")
    binary = args.binary
    if binary is None:
        subprocess.run(["cargo", "build", "--release", "--locked"], cwd=REPO, check=True)
        binary = REPO / "target" / "release" / "gse"
    if not binary.is_file():
        die(f"`{binary}` is not a file")
    plat = args.plat_name or f"linux_{elf_arch(binary)}"
    if not re.fullmatch(r"[a-z0-9_]+", plat):
        die(f"platform tag `{plat}`: lower-case letters, digits and `_` only")

    with tempfile.TemporaryDirectory(prefix="gse-wheel-") as tmp:
        exe = Path(tmp) / "gse"
        shutil.copyfile(binary, exe)
        if not args.no_strip:
            if shutil.which("strip") is None:
                print("build-wheel.py: warning: no `strip` on PATH; packing the binary unstripped", file=sys.stderr)
            else:
                subprocess.run(["strip", "--strip-debug", str(exe)], check=True)
        exe_bytes = exe.read_bytes()

    tag = f"py3-none-{plat}"
    data_dir = f"{DIST}-{version}.data"
    info_dir = f"{DIST}-{version}.dist-info"
    files: list[tuple[str, bytes, int]] = []
    pkg = REPO / "python" / "gse_torch"
    for p in sorted(pkg.rglob("*")):
        rel = p.relative_to(pkg.parent)
        if p.is_file() and "__pycache__" not in rel.parts and p.suffix in (".py", ".json"):
            files.append((rel.as_posix(), p.read_bytes(), 0o644))
    if not any(name.startswith("gse_torch/families/") for name, _, _ in files):
        die(f"`{pkg / 'families'}` holds no family file")
    files.append((f"{data_dir}/scripts/gse", exe_bytes, 0o755))
    wheel_file = "\n".join(
        ["Wheel-Version: 1.0", f"Generator: gse scripts/build-wheel.py {version}", "Root-Is-Purelib: false", f"Tag: {tag}", ""]
    ).encode("ascii")
    files.append((f"{info_dir}/METADATA", metadata(version), 0o644))
    files.append((f"{info_dir}/WHEEL", wheel_file, 0o644))
    files.append((f"{info_dir}/LICENSE", (REPO / "LICENSE").read_bytes(), 0o644))
    record = "".join(f"{name},{record_hash(data)},{len(data)}\n" for name, data, _ in files)
    record += f"{info_dir}/RECORD,,\n"
    files.append((f"{info_dir}/RECORD", record.encode("utf-8"), 0o644))

    epoch = int(os.environ.get("SOURCE_DATE_EPOCH", "315532800"))
    stamp = time.gmtime(max(epoch, 315532800))[:6]
    out_dir = args.out_dir
    out_dir.mkdir(parents=True, exist_ok=True)
    dest = out_dir / f"{DIST}-{version}-{tag}.whl"
    if (dest.exists() or dest.is_symlink()) and not args.force:
        die(f"`{dest}` exists; pass --force to replace it")
    if dest.is_symlink() or (dest.exists() and not dest.is_file()):
        die(f"`{dest}` is not a regular file; not replacing it")
    fd, part = tempfile.mkstemp(prefix=f".{dest.name}.", suffix=".tmp", dir=out_dir)
    try:
        with os.fdopen(fd, "wb") as raw, zipfile.ZipFile(raw, "w", zipfile.ZIP_DEFLATED, compresslevel=6) as z:
            for name, data, mode in files:
                info = zipfile.ZipInfo(name, date_time=stamp)
                info.external_attr = (0o100000 | mode) << 16
                info.compress_type = zipfile.ZIP_DEFLATED
                info.create_system = 3  # Unix, so that pip honours the mode
                z.writestr(info, data)
        os.chmod(part, 0o644)
        os.replace(part, dest)
    except BaseException:
        os.unlink(part)
        raise
    size = dest.stat().st_size
    print(f"build-wheel.py: {dest.name}: {len(files)} files, {size / 1e6:.1f} MB", file=sys.stderr)
    print(dest)


if __name__ == "__main__":
    main()
