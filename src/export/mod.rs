//! Writing an adapter in other formats: one file per format behind one seam.
//!
//! - [`dense`]: the experts folded into a dense checkpoint (`gse merge`,
//!   `gse export --format dense`);
//! - [`peft_lora`]: the change `ΔW` against the original weights as a PEFT LoRA adapter
//!   (`gse export --format peft-lora --rank R`, alias `gse merge --to-lora R`);
//! - [`vla_gse`]: the state dict of the public VLA-GSE code (`gse export --format
//!   vla-gse`), and its reader (`gse import --format vla-gse`).
//!
//! A new format is a new file here plus one variant of [`Format`]; the verb resolves
//! its flags and stages the output, the format writes into the staging directory.
pub mod dense;
pub mod peft_lora;
pub mod vla_gse;

/// The output formats of `gse export`.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Format {
    /// A dense checkpoint mirroring `DIR/base`, experts folded in.
    Dense,
    /// A PEFT LoRA adapter on the original checkpoint.
    PeftLora,
    /// The public VLA-GSE code's state dict (one safetensors file).
    VlaGse,
}

impl Format {
    pub fn name(self) -> &'static str {
        match self {
            Format::Dense => "dense",
            Format::PeftLora => "peft-lora",
            Format::VlaGse => "vla-gse",
        }
    }
}
