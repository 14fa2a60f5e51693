//! The tensors of one target: their keys in `adapter_model.safetensors` and the decoded
//! factors every verb reads.

use super::*;

/// The keys of one target's tensors.
pub struct Keys {
    pub gen_a: String,
    pub gen_b: String,
    pub spec_a: String,
    pub spec_b: String,
    pub router: String,
    pub scaling: String,
    pub sigma: String,
}

impl Keys {
    pub fn new(module: &str) -> Keys {
        Keys {
            gen_a: format!("{module}.gse.generalized.lora_A"),
            gen_b: format!("{module}.gse.generalized.lora_B"),
            spec_a: format!("{module}.gse.specialized.lora_A"),
            spec_b: format!("{module}.gse.specialized.lora_B"),
            router: format!("{module}.gse.router.weight"),
            scaling: format!("{module}.gse.scaling"),
            sigma: format!("{module}.gse.singular_values"),
        }
    }

    /// The keys of a target in `cfg`'s file layout. In PEFT's, the generalized
    /// expert's factors are PEFT's `lora_A`/`lora_B`; the other five are not stored
    /// (their names say where the values come from, for messages).
    pub fn of(module: &str, cfg: &AdapterConfig) -> Keys {
        match cfg.file_layout {
            FileLayout::Gse => Keys::new(module),
            FileLayout::PeftLora => Keys {
                gen_a: crate::gse::peft::peft_key(&cfg.peft_module(module), "lora_A"),
                gen_b: crate::gse::peft::peft_key(&cfg.peft_module(module), "lora_B"),
                spec_a: format!("{module} (no specialized experts)"),
                spec_b: format!("{module} (no specialized experts)"),
                router: format!("{module} (no router)"),
                scaling: format!("{module}: lora_alpha / r of {CONFIG_FILE}"),
                sigma: format!("{module}: singular_values of {REPORT_FILE}"),
            },
        }
    }

    /// The stored keys with their shapes for a target `[m, n]`: the seven of gse's
    /// layout (in [`TargetFactors::values`] order), or PEFT's two, `lora_A [r, n]` and
    /// `lora_B [m, r]`.
    pub fn stored(&self, cfg: &AdapterConfig, m: usize, n: usize) -> Vec<(&str, Vec<usize>)> {
        match cfg.file_layout {
            FileLayout::Gse => self.with_shapes(cfg, m, n),
            FileLayout::PeftLora => vec![
                (&self.gen_a, vec![cfg.rank, n]),
                (&self.gen_b, vec![m, cfg.rank]),
            ],
        }
    }

    /// Every key with its expected shape for a target `[m, n]`.
    pub fn with_shapes(&self, cfg: &AdapterConfig, m: usize, n: usize) -> Vec<(&str, Vec<usize>)> {
        let (g, e) = (cfg.num_generalized_experts, cfg.num_specialized_experts);
        let (rg, d) = (cfg.generalized_rank, cfg.specialized_rank);
        vec![
            (&self.gen_a, vec![g, rg, n]),
            (&self.gen_b, vec![g, m, rg]),
            (&self.spec_a, vec![e, d, n]),
            (&self.spec_b, vec![e, m, d]),
            (&self.router, vec![e, n]),
            (&self.scaling, vec![g + e]),
            (&self.sigma, vec![cfg.rank]),
        ]
    }
}

/// One target's factors, decoded to f32, row-major in their stored shapes.
#[derive(Clone, Debug)]
pub struct TargetFactors {
    pub module: String,
    pub m: usize,
    pub n: usize,
    pub gen_a: Vec<f32>,
    pub gen_b: Vec<f32>,
    pub spec_a: Vec<f32>,
    pub spec_b: Vec<f32>,
    pub router: Vec<f32>,
    pub scaling: Vec<f32>,
    pub sigma: Vec<f32>,
}

/// `__metadata__` of `adapter_model.safetensors` in gse's layout.
pub fn file_metadata() -> std::collections::HashMap<String, String> {
    [
        ("format".to_string(), FORMAT.to_string()),
        ("format_version".to_string(), FORMAT_VERSION.to_string()),
    ]
    .into_iter()
    .collect()
}

/// `__metadata__` of `adapter_model.safetensors` in `layout`: gse's, or PEFT's
/// `{"format": "pt"}` (what `save_pretrained` writes).
pub fn file_metadata_of(layout: FileLayout) -> std::collections::HashMap<String, String> {
    match layout {
        FileLayout::Gse => file_metadata(),
        FileLayout::PeftLora => [("format".to_string(), "pt".to_string())]
            .into_iter()
            .collect(),
    }
}

impl TargetFactors {
    /// The target's seven tensors in the format's key order, encoded for
    /// `adapter_model.safetensors`: factors and router in the adapter dtype (rounded
    /// once), scaling and singular values in F32.
    pub fn encode(&self, cfg: &AdapterConfig) -> Vec<(crate::io::TensorMeta, Vec<u8>)> {
        let values = self.values();
        let keys = Keys::of(&self.module, cfg);
        keys.stored(cfg, self.m, self.n)
            .into_iter()
            .zip(values)
            .enumerate()
            .map(|(i, ((key, shape), v))| {
                let dt = if i < 5 {
                    cfg.adapter_dtype.dtype()
                } else {
                    FloatDtype::F32
                };
                let meta = crate::io::TensorMeta {
                    name: key.to_string(),
                    dtype: dt.to_safetensors(),
                    shape,
                };
                (meta, dt.encode(v))
            })
            .collect()
    }

    /// The seven tensors' values in the format's key order.
    pub fn values(&self) -> [&Vec<f32>; 7] {
        [
            &self.gen_a,
            &self.gen_b,
            &self.spec_a,
            &self.spec_b,
            &self.router,
            &self.scaling,
            &self.sigma,
        ]
    }

    /// The first non-finite element of each tensor that has one: `(key, index, value)`.
    pub fn non_finite(&self) -> Vec<(String, usize, f32)> {
        let keys = Keys::new(&self.module);
        let names = [
            &keys.gen_a,
            &keys.gen_b,
            &keys.spec_a,
            &keys.spec_b,
            &keys.router,
            &keys.scaling,
            &keys.sigma,
        ];
        names
            .into_iter()
            .zip(self.values())
            .filter_map(|(key, v)| {
                v.iter()
                    .enumerate()
                    .find(|(_, x)| !x.is_finite())
                    .map(|(i, x)| (key.clone(), i, *x))
            })
            .collect()
    }

    /// `(A [rank, n], B [m, rank], s)` of expert `e` (generalized first, then specialized).
    pub fn expert(&self, cfg: &AdapterConfig, e: usize) -> (&[f32], &[f32], f32) {
        let g = cfg.num_generalized_experts;
        if e < g {
            let r = cfg.generalized_rank;
            (
                &self.gen_a[e * r * self.n..(e + 1) * r * self.n],
                &self.gen_b[e * self.m * r..(e + 1) * self.m * r],
                self.scaling[e],
            )
        } else {
            let (i, d) = (e - g, cfg.specialized_rank);
            (
                &self.spec_a[i * d * self.n..(i + 1) * d * self.n],
                &self.spec_b[i * self.m * d..(i + 1) * self.m * d],
                self.scaling[e],
            )
        }
    }
}
