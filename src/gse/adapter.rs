//! The gse adapter format (`formats/gse-adapter.md`): `adapter_config.json`, the
//! tensor key scheme of `adapter_model.safetensors`, and a reader of both.
//!
//! For a target `P.weight` of shape `[m, n]` (out × in), with G generalized experts
//! of rank r_g and E specialized experts of rank d:
//!
//! | key | shape | dtype |
//! |---|---|---|
//! | `P.gse.generalized.lora_A` | `[G, r_g, n]` | adapter dtype |
//! | `P.gse.generalized.lora_B` | `[G, m, r_g]` | adapter dtype |
//! | `P.gse.specialized.lora_A` | `[E, d, n]` | adapter dtype |
//! | `P.gse.specialized.lora_B` | `[E, m, d]` | adapter dtype |
//! | `P.gse.router.weight` | `[E, n]` | adapter dtype |
//! | `P.gse.scaling` | `[G + E]` | F32 |
//! | `P.gse.singular_values` | `[r]` | F32 |
//!
//! Expert e's effective weight is `s_e · B_e · A_e` (`[m, n]`).

use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

use crate::error::{Error, Result};
use crate::io::checkpoint::Checkpoint;
use crate::io::dtype::FloatDtype;

pub const FORMAT: &str = "gse";
pub const FORMAT_VERSION: u32 = 1;
pub const CONFIG_FILE: &str = "adapter_config.json";
pub const MODEL_FILE: &str = "adapter_model.safetensors";
pub const BASE_DIR: &str = "base";
pub const REPORT_FILE: &str = "init_report.json";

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
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct SvdSettings {
    pub method: String,
    pub tol: f64,
    pub max_passes: usize,
}

/// `adapter_config.json`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct AdapterConfig {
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
    pub adapter_dtype: FloatDtype,
    pub base_dtype: String,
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
}

fn yes() -> bool {
    true
}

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

/// `__metadata__` of `adapter_model.safetensors`.
pub fn file_metadata() -> std::collections::HashMap<String, String> {
    [
        ("format".to_string(), FORMAT.to_string()),
        ("format_version".to_string(), FORMAT_VERSION.to_string()),
    ]
    .into_iter()
    .collect()
}

impl TargetFactors {
    /// The target's seven tensors in the format's key order, encoded for
    /// `adapter_model.safetensors`: factors and router in the adapter dtype (rounded
    /// once), scaling and singular values in F32.
    pub fn encode(&self, cfg: &AdapterConfig) -> Vec<(crate::io::TensorMeta, Vec<u8>)> {
        let values = [
            &self.gen_a,
            &self.gen_b,
            &self.spec_a,
            &self.spec_b,
            &self.router,
            &self.scaling,
            &self.sigma,
        ];
        let keys = Keys::new(&self.module);
        keys.with_shapes(cfg, self.m, self.n)
            .into_iter()
            .zip(values)
            .enumerate()
            .map(|(i, ((key, shape), v))| {
                let dt = if i < 5 {
                    cfg.adapter_dtype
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

/// An adapter directory opened for reading.
pub struct Adapter {
    pub dir: PathBuf,
    pub config: AdapterConfig,
    pub tensors: Checkpoint,
}

impl Adapter {
    pub fn open(dir: &Path) -> Result<Adapter> {
        let cfg_path = dir.join(CONFIG_FILE);
        let text = crate::io::file::read_to_string(&cfg_path)?;
        let config: AdapterConfig = serde_json::from_str(&text).map_err(|e| Error::BadConfig {
            path: cfg_path.clone(),
            reason: format!("not a gse adapter config: {e}"),
        })?;
        if config.format != FORMAT || config.format_version != FORMAT_VERSION {
            return Err(Error::BadConfig {
                path: cfg_path,
                reason: format!(
                    "format `{}` version {} is not `{FORMAT}` version {FORMAT_VERSION}",
                    config.format, config.format_version
                ),
            });
        }
        let model = dir.join(MODEL_FILE);
        let tensors = Checkpoint::open(&model.to_string_lossy(), None)?;
        Ok(Adapter {
            dir: dir.to_path_buf(),
            config,
            tensors,
        })
    }

    /// Reads and shape-checks one target's tensors; `m`, `n` come from the base weight.
    pub fn factors(&self, module: &str, m: usize, n: usize) -> Result<TargetFactors> {
        let keys = Keys::new(module);
        let mut vals: Vec<Vec<f32>> = Vec::with_capacity(7);
        for (key, shape) in keys.with_shapes(&self.config, m, n) {
            let t = self.tensors.require(key)?;
            if t.shape != shape {
                return Err(Error::Shape {
                    tensor: key.to_string(),
                    path: self.tensors.shard_path(t).to_path_buf(),
                    expected: shape,
                    got: t.shape.clone(),
                });
            }
            vals.push(self.tensors.read_f32(t)?);
        }
        let mut it = vals.into_iter();
        let mut next = || it.next().unwrap_or_default();
        Ok(TargetFactors {
            module: module.to_string(),
            m,
            n,
            gen_a: next(),
            gen_b: next(),
            spec_a: next(),
            spec_b: next(),
            router: next(),
            scaling: next(),
            sigma: next(),
        })
    }
}
