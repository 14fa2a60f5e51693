//! Serving in the real runtime: builds (once) the pinned vLLM venv of
//! `scripts/vllm-env.sh` (vLLM's CPU build, torch 2.13, transformers and PEFT at exact
//! versions, under `$HOME/.cache/gse`), then runs `python/tests_vllm` with pytest
//! against this build's `gse` binary: a gse-trained tiny Qwen3-VL served with its
//! `gse export --for vllm` LoRA equals the merged model and transformers + PEFT, and
//! `gse check` predicts what vLLM drops. Offline.
//!
//! It fails, never skips, like `torch.rs`.

#[test]
fn vllm_suite_passes_in_the_pinned_vllm_venv() {
    crate::common::pytest_passes(crate::common::vllm_python(), "tests_vllm");
}
