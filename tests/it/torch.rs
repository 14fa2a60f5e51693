//! The PyTorch round trip in the real stack: builds (once) the pinned venv of
//! `scripts/python-env.sh` (torch, transformers, peft at exact versions, under
//! `$HOME/.cache/gse`, pip `--no-cache-dir`), then runs `python/tests` with pytest
//! against this build's `gse` binary (`GSE_BIN`). Offline: no hub access.
//!
//! It fails, never skips: a venv that cannot be built, a pytest that cannot run, a
//! failing or skipped Python test each fail this test.

use std::path::Path;
use std::process::Command;

#[test]
fn python_suite_passes_in_the_pinned_venv() {
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    let py = crate::common::venv_python();
    let out = Command::new(py)
        .args([
            "-m",
            "pytest",
            "-q",
            "-rs",
            "-p",
            "no:cacheprovider",
            "tests",
        ])
        .current_dir(root.join("python"))
        .env("GSE_BIN", env!("CARGO_BIN_EXE_gse"))
        .env("HF_HUB_OFFLINE", "1")
        .env("TRANSFORMERS_OFFLINE", "1")
        .env("PYTHONDONTWRITEBYTECODE", "1")
        .output()
        .expect("the venv's python runs");
    let text = format!(
        "{}\n{}",
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
    assert!(
        out.status.success(),
        "pytest failed (exit {:?}):\n{text}",
        out.status.code()
    );
    let summary = text
        .lines()
        .rev()
        .find(|l| l.contains(" passed"))
        .unwrap_or_else(|| panic!("no pytest summary line:\n{text}"));
    assert!(
        !summary.contains("skipped")
            && !summary.contains("xfail")
            && !summary.contains("deselected"),
        "python tests must not be skipped: {summary}\n{text}"
    );
    eprintln!("python/tests: {summary}");
}
