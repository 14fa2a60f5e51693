//! `adapter_config.json`: the format's constants, the conventions and dtypes, the config
//! and the spec init builds it from.

use super::*;

pub const FORMAT: &str = "gse";
pub const FORMAT_VERSION: u32 = 1;
pub const CONFIG_FILE: &str = "adapter_config.json";
pub const MODEL_FILE: &str = "adapter_model.safetensors";
pub const BASE_DIR: &str = "base";
pub const REPORT_FILE: &str = "init_report.json";
/// gse's config of a directory in PEFT's LoRA layout (its `adapter_config.json` is
/// PEFT's).
pub const GSE_CONFIG_FILE: &str = "gse_init.json";
/// A trained directory's copy of its init's `adapter_model.safetensors` (the initial
/// factors, byte for byte), which the LoRA export subtracts (formats/gse-adapter.md).
pub const INIT_MODEL_FILE: &str = "init_adapter_model.safetensors";

/// The public PyTorch code's constants (docs/gse-math.md, convention `reference`).
pub const REFERENCE_RHO: f64 = 10.0;
pub const REFERENCE_ETA: f64 = 1.0;
pub const REFERENCE_INIT_COF: f64 = 1.0;

#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Convention {
    Paper,
    Reference,
}

#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum SpecializedScaling {
    TraceInverse,
    Constant,
    /// Reference convention: √(3ηn/d).
    Sqrt3EtaNOverR,
}

#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Init {
    /// SVD-initialized experts (the method).
    Svd,
    /// Ablation "w/o SVD initialization": B Gaussian, A zero, W0 untouched.
    NoSvd,
    /// OLoRA: `B = Q[:, :r]`, `A = R[:r]` of a Householder QR `W0 = QR` (one
    /// generalized expert).
    Qr,
}

impl Init {
    /// Whether the init moves part of W0 into the experts, so that the backbone is
    /// `W̃0 = W0 − E[ΔW]` rather than W0.
    pub fn adjusts(self) -> bool {
        matches!(self, Init::Svd | Init::Qr)
    }
}

/// How the directory's files are laid out.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum FileLayout {
    /// gse's own (the module header's table).
    #[default]
    Gse,
    /// PEFT's plain LoRA (one generalized expert, no specialized ones).
    PeftLora,
}

impl FileLayout {
    fn is_gse(&self) -> bool {
        *self == FileLayout::Gse
    }
}

/// Where each `W̃0` is stored: in its input's dtype (`same`), or in f32.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum BaseDtype {
    Same,
    F32,
}

impl BaseDtype {
    /// The dtype `W̃0` is stored in, `None` for its input's.
    pub fn dtype(self) -> Option<FloatDtype> {
        match self {
            BaseDtype::Same => None,
            BaseDtype::F32 => Some(FloatDtype::F32),
        }
    }
}

/// The storage dtype of the expert factors and the router: f32 or bf16 (f16's range
/// is too narrow for the scaled factors).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum AdapterDtype {
    F32,
    Bf16,
}

impl AdapterDtype {
    pub fn dtype(self) -> FloatDtype {
        match self {
            AdapterDtype::F32 => FloatDtype::F32,
            AdapterDtype::Bf16 => FloatDtype::Bf16,
        }
    }
}

impl std::fmt::Display for AdapterDtype {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        self.dtype().fmt(f)
    }
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct SvdSettings {
    pub method: SvdMethod,
    pub tol: f64,
    pub max_passes: usize,
}

/// `adapter_config.json`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct AdapterConfig {
    /// `"GSE_TORCH"`: the PEFT method name (`gse_torch` registers it with PEFT, so
    /// `PeftModel.from_pretrained` loads the directory; without the import PEFT's
    /// `KeyError: 'GSE_TORCH'` names the package). gse itself ignores it.
    #[serde(default = "peft_type")]
    pub peft_type: String,
    pub format: String,
    pub format_version: u32,
    pub gse_version: String,
    pub convention: Convention,
    pub init: Init,
    pub rank: usize,
    pub num_experts: usize,
    pub num_generalized_experts: usize,
    pub num_specialized_experts: usize,
    pub generalized_rank: usize,
    pub specialized_rank: usize,
    pub top_k: usize,
    pub s_g: f64,
    pub s_base: f64,
    pub specialized_scaling: SpecializedScaling,
    pub router_std: f64,
    pub router_init: String,
    pub adapter_dtype: AdapterDtype,
    pub base_dtype: BaseDtype,
    pub svd: SvdSettings,
    pub seed: u64,
    pub base_model: String,
    pub target_modules: Vec<String>,
    /// Reference convention only.
    #[serde(skip_serializing_if = "Option::is_none", default)]
    pub rho: Option<f64>,
    #[serde(skip_serializing_if = "Option::is_none", default)]
    pub eta: Option<f64>,
    #[serde(skip_serializing_if = "Option::is_none", default)]
    pub init_cof: Option<f64>,
    /// `true` for an init output; `gse train` writes `false`.
    #[serde(default = "yes")]
    pub at_init: bool,
    /// `peft-lora` for a PiSSA or OLoRA init (omitted for gse's own layout).
    #[serde(default, skip_serializing_if = "FileLayout::is_gse")]
    pub file_layout: FileLayout,
    /// `(module path, checkpoint)` prefix pairs of the model's family that rename some
    /// target in PEFT's files (`peft-lora` layout only; empty and omitted when the
    /// checkpoint's names are the module paths): PEFT keys a LoRA by the module path
    /// transformers builds, Qwen2.5-VL's `model.layers.…` is `model.language_model.layers.…`.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub module_prefixes: Vec<(String, String)>,
    /// Present when the directory has no `base/` (`gse init --no-base`): the original
    /// checkpoint that `W̃0` is rebuilt from, and the hash of each of its tensors.
    #[serde(skip_serializing_if = "Option::is_none", default)]
    pub original: Option<OriginalRecord>,
}

fn yes() -> bool {
    true
}

/// The PEFT method name written into every gse `adapter_config.json`.
pub const PEFT_TYPE: &str = "GSE_TORCH";

fn peft_type() -> String {
    PEFT_TYPE.into()
}

/// What defines an adapter before its targets are known: the method's choices.
/// [`AdapterConfig::new`] derives every other field from it, so `gse init` and the
/// reference lab write configs by one rule.
#[derive(Clone, Debug)]
pub struct AdapterSpec {
    pub convention: Convention,
    pub init: Init,
    pub layout: ExpertLayout,
    pub s_g: f64,
    pub s_base: f64,
    pub specialized_scaling: SpecializedScaling,
    pub router_std: f64,
    pub adapter_dtype: AdapterDtype,
    pub base_dtype: BaseDtype,
    pub svd: SvdOptions,
    pub seed: u64,
    pub base_model: String,
    pub file_layout: FileLayout,
}

impl AdapterConfig {
    /// The config of an adapter made by `spec` over `target_modules` (storage order).
    pub fn new(spec: &AdapterSpec, target_modules: Vec<String>, at_init: bool) -> AdapterConfig {
        let l = &spec.layout;
        let reference = spec.convention == Convention::Reference;
        AdapterConfig {
            peft_type: PEFT_TYPE.into(),
            format: FORMAT.into(),
            format_version: FORMAT_VERSION,
            gse_version: env!("CARGO_PKG_VERSION").into(),
            convention: spec.convention,
            init: spec.init,
            rank: l.rank,
            num_experts: l.num_experts,
            num_generalized_experts: l.num_generalized,
            num_specialized_experts: l.num_specialized,
            generalized_rank: l.generalized_rank,
            specialized_rank: l.specialized_rank,
            top_k: l.top_k,
            s_g: spec.s_g,
            s_base: spec.s_base,
            specialized_scaling: spec.specialized_scaling,
            router_std: spec.router_std,
            router_init: if reference {
                "uniform(-1/sqrt(n), 1/sqrt(n))".into()
            } else {
                "normal(0, router_std)".into()
            },
            adapter_dtype: spec.adapter_dtype,
            base_dtype: spec.base_dtype,
            svd: SvdSettings {
                method: spec.svd.method,
                tol: spec.svd.tol,
                max_passes: spec.svd.max_passes,
            },
            seed: spec.seed,
            base_model: spec.base_model.clone(),
            target_modules,
            rho: reference.then_some(REFERENCE_RHO),
            eta: reference.then_some(REFERENCE_ETA),
            init_cof: reference.then_some(REFERENCE_INIT_COF),
            at_init,
            file_layout: spec.file_layout,
            module_prefixes: Vec::new(),
            original: None,
        }
    }

    /// The module path PEFT names target `module` by in this directory's files.
    pub fn peft_module<'a>(&self, module: &'a str) -> std::borrow::Cow<'a, str> {
        crate::model::family::module_path(&self.module_prefixes, module)
    }

    /// The expert layout the config's fields describe (not validated: see
    /// [`ExpertLayout::new`] for the rules a usable layout follows).
    pub fn layout(&self) -> ExpertLayout {
        ExpertLayout {
            rank: self.rank,
            num_experts: self.num_experts,
            num_generalized: self.num_generalized_experts,
            num_specialized: self.num_specialized_experts,
            generalized_rank: self.generalized_rank,
            specialized_rank: self.specialized_rank,
            top_k: self.top_k,
        }
    }

    /// The rules every adapter config follows (formats/gse-adapter.md): the format and
    /// version, a layout `ExpertLayout::new` accepts with these very ranks, positive
    /// finite scales and tolerances, an adapter dtype of `f32`/`bf16`, a base dtype of
    /// `same`/`f32`, the reference convention's constants exactly when it is used, and
    /// at least one target, none listed twice. The first violation is the message.
    pub fn validate(&self) -> std::result::Result<(), String> {
        if self.format != FORMAT || self.format_version != FORMAT_VERSION {
            return Err(format!(
                "format `{}` version {} is not `{FORMAT}` version {FORMAT_VERSION}",
                self.format, self.format_version
            ));
        }
        let (g, e) = (self.num_generalized_experts, self.num_specialized_experts);
        if self.num_experts != g + e {
            return Err(format!(
                "`num_experts` {} is not G + E = {g} + {e}",
                self.num_experts
            ));
        }
        let k = self.top_k;
        if e == 0 && k != 0 {
            return Err(format!(
                "`top_k` {k} routes specialized experts, but `num_specialized_experts` is 0"
            ));
        }
        if e > 0 && !(1..=e).contains(&k) {
            return Err(format!(
                "`top_k` {k} must be between 1 and `num_specialized_experts` = {e}"
            ));
        }
        let layout = ExpertLayout::new(self.rank, self.num_experts, g, k).map_err(|err| {
            format!(
                "`rank` {} over `num_experts` {}: {err}",
                self.rank, self.num_experts
            )
        })?;
        if layout != self.layout() {
            return Err(format!(
                "expert ranks (r_g {}, d {}) and counts do not follow the even split r/(G+E) = {} of rank {} over {} experts",
                self.generalized_rank, self.specialized_rank, layout.generalized_rank, self.rank, self.num_experts
            ));
        }
        for (k, v) in [
            ("s_g", self.s_g),
            ("s_base", self.s_base),
            ("svd.tol", self.svd.tol),
        ] {
            if !(v.is_finite() && v >= f64::from(f32::MIN_POSITIVE)) {
                return Err(format!(
                    "`{k}` {v} must be a positive, normal, finite number"
                ));
            }
        }
        if !(self.router_std.is_finite() && self.router_std >= 0.0) {
            return Err(format!(
                "`router_std` {} must be a finite number ≥ 0",
                self.router_std
            ));
        }
        match self.convention {
            Convention::Reference => {
                for (k, v) in [
                    ("rho", self.rho),
                    ("eta", self.eta),
                    ("init_cof", self.init_cof),
                ] {
                    if !v.is_some_and(|x| x.is_finite() && x > 0.0) {
                        return Err(format!(
                            "convention `reference` needs a positive `{k}`, got {v:?}"
                        ));
                    }
                }
            }
            Convention::Paper => {
                if self.specialized_scaling == SpecializedScaling::Sqrt3EtaNOverR {
                    return Err(
                        "`specialized_scaling` `sqrt3-eta-n-over-r` belongs to convention `reference`"
                            .into(),
                    );
                }
                if let Some(k) = [
                    ("rho", self.rho),
                    ("eta", self.eta),
                    ("init_cof", self.init_cof),
                ]
                .iter()
                .find(|(_, v)| v.is_some())
                {
                    return Err(format!("`{}` belongs to convention `reference`", k.0));
                }
            }
        }
        let plain = self.num_specialized_experts == 0
            && self.num_generalized_experts == 1
            && self.init.adjusts()
            && self.convention == Convention::Paper;
        if self.file_layout == FileLayout::PeftLora && !plain {
            return Err(format!(
                "`file_layout` `peft-lora` holds the one generalized expert of a PiSSA or OLoRA init (convention `paper`), not init `{:?}` with {} generalized and {} specialized experts",
                self.init, self.num_generalized_experts, self.num_specialized_experts
            ));
        }
        if self.init == Init::Qr && self.file_layout != FileLayout::PeftLora {
            return Err("init `qr` (OLoRA) is stored in `file_layout` `peft-lora`".into());
        }
        if self.target_modules.is_empty() {
            return Err("`target_modules` is empty: an adapter has at least one target".into());
        }
        if let Some(o) = &self.original {
            if o.hash != HASH {
                return Err(format!("`original.hash` is `{}`, not `{HASH}`", o.hash));
            }
            if o.source.is_empty() {
                return Err("`original.source` is empty".into());
            }
            let hex64 = |h: &str| h.len() == 64 && h.bytes().all(|b| b.is_ascii_hexdigit());
            match o.init_adapter.as_deref() {
                Some(h) if hex64(h) => {}
                Some(h) => {
                    return Err(format!(
                        "`original.init_adapter` is `{h}`, not a 64-hex-digit hash"
                    ))
                }
                None => return Err(
                    "`original.init_adapter` is missing: the initial factors of an adapter-only directory are hash-checked (re-run `gse init --no-base`)"
                        .into(),
                ),
            }
            if let Some((name, _)) = o.tensors.iter().find(|(_, v)| {
                !v.as_str()
                    .is_some_and(|h| h.len() == 64 && h.bytes().all(|b| b.is_ascii_hexdigit()))
            }) {
                return Err(format!(
                    "`original.tensors` holds no 64-hex-digit hash for `{name}`"
                ));
            }
        }
        let mut seen = std::collections::HashSet::new();
        if let Some(m) = self
            .target_modules
            .iter()
            .find(|m| !seen.insert(m.as_str()))
        {
            return Err(format!("target `{m}` is listed twice in `target_modules`"));
        }
        Ok(())
    }

    /// ρ of the reference convention, 1 for the paper's.
    pub fn rho(&self) -> f64 {
        self.rho.unwrap_or(1.0)
    }
}
