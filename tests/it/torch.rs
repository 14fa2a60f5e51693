//! The PyTorch round trip in the real stack: builds (once) the pinned venv of
//! `scripts/python-env.sh` (torch, transformers, peft at exact versions, under
//! `$HOME/.cache/gse`, pip `--no-cache-dir`), then runs `python/tests` with pytest
//! against this build's `gse` binary (`GSE_BIN`). Offline: no hub access.
//!
//! It fails, never skips: a venv that cannot be built, a pytest that cannot run, a
//! failing or skipped Python test each fail this test.

#[test]
fn python_suite_passes_in_the_pinned_venv() {
    crate::common::pytest_passes(crate::common::venv_python(), "tests");
}
