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
//!
//! A plain-LoRA init (`gse init --method pissa|olora`, one generalized expert and no
//! specialized ones) is stored in PEFT's LoRA layout instead ([`FileLayout::PeftLora`],
//! formats/pissa.md): `adapter_config.json` is PEFT's, `adapter_model.safetensors` holds
//! `base_model.model.P.lora_A.weight [r, n]` and `….lora_B.weight [m, r]` (F32), the
//! scaling is `lora_alpha / r`, and gse's own config is [`GSE_CONFIG_FILE`]. Every verb
//! reads both layouts through [`Adapter::open`] into the same [`TargetFactors`].
//!
//! `config` (the config and its types), `keys` (the key scheme and the decoded factors),
//! and here the reader of a directory, either layout.

use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

use crate::error::{Error, Result};
use crate::gse::layout::ExpertLayout;
use crate::gse::original::{OriginalRecord, HASH};
use crate::io::checkpoint::Checkpoint;
use crate::io::dtype::FloatDtype;
use crate::svd::{SvdMethod, SvdOptions};

mod config;
mod keys;

pub use config::*;
pub use keys::*;

/// Whether `path` is a PEFT LoRA `adapter_config.json` (`peft_type` `LORA`).
fn is_peft_lora(path: &Path) -> bool {
    crate::io::file::read_text_capped(path, crate::io::file::JSON_CAP)
        .ok()
        .and_then(|t| serde_json::from_str::<serde_json::Value>(&t).ok())
        .is_some_and(|v| v.get("peft_type").and_then(|p| p.as_str()) == Some("LORA"))
}

/// Checks that PEFT's `adapter_config.json` of a directory in PEFT's LoRA layout says
/// what gse's config says: `peft_type` `LORA`, `r`, `lora_alpha = s_g·r`, the targets,
/// and no option that changes the forward (`use_dora`, `use_rslora`, patterns).
fn check_peft_config(path: &Path, cfg: &AdapterConfig) -> Result<()> {
    let text = crate::io::file::read_text_capped(path, crate::io::file::JSON_CAP)?;
    let bad = |reason: String| Error::BadConfig {
        path: path.to_path_buf(),
        reason,
    };
    let v: serde_json::Value =
        serde_json::from_str(&text).map_err(|e| bad(format!("not a PEFT adapter config: {e}")))?;
    let get = |k: &str| v.get(k).cloned().unwrap_or(serde_json::Value::Null);
    if get("peft_type") != "LORA" {
        return Err(bad(format!(
            "`peft_type` is {}, not \"LORA\"",
            get("peft_type")
        )));
    }
    if get("r").as_u64() != Some(cfg.rank as u64) {
        return Err(bad(format!(
            "`r` is {}, but `{GSE_CONFIG_FILE}` says rank {}",
            get("r"),
            cfg.rank
        )));
    }
    let alpha = get("lora_alpha").as_f64().unwrap_or(f64::NAN);
    if (alpha / cfg.rank as f64) as f32 != cfg.s_g as f32 {
        return Err(bad(format!(
            "`lora_alpha` {} over `r` {} is not the scaling {} of `{GSE_CONFIG_FILE}`",
            get("lora_alpha"),
            cfg.rank,
            cfg.s_g
        )));
    }
    // PEFT saves `target_modules` as it matches them: a list of names, each a module
    // path or a suffix after a `.` (it shortens the list on save), or one regex that
    // must match the whole path. Every target must be one of them.
    let targets = get("target_modules");
    let matches: Box<dyn Fn(&str) -> bool> = match &targets {
        serde_json::Value::String(re) => {
            let re = regex::Regex::new(&format!("^(?:{re})$"))
                .map_err(|e| bad(format!("`target_modules` is not a regex: {e}")))?;
            Box::new(move |m: &str| re.is_match(m))
        }
        serde_json::Value::Array(a) => {
            let names: Vec<String> = a
                .iter()
                .filter_map(|x| x.as_str().map(String::from))
                .collect();
            Box::new(move |m: &str| {
                names
                    .iter()
                    .any(|t| m == t || m.ends_with(&format!(".{t}")))
            })
        }
        other => {
            return Err(bad(format!(
                "`target_modules` is {other}, not a list or a regex"
            )))
        }
    };
    if let Some(m) = cfg
        .target_modules
        .iter()
        .find(|m| !matches(&cfg.peft_module(m)))
    {
        return Err(bad(format!(
            "`target_modules` does not name `{m}`, a target of `{GSE_CONFIG_FILE}`"
        )));
    }
    for k in ["use_dora", "use_rslora"] {
        if get(k) == true {
            return Err(bad(format!(
                "`{k}` is true: the factors were made for a plain LoRA"
            )));
        }
    }
    for k in ["rank_pattern", "alpha_pattern"] {
        if get(k).as_object().is_some_and(|o| !o.is_empty()) {
            return Err(bad(format!(
                "`{k}` is not empty: every target has rank `r` and alpha `lora_alpha`"
            )));
        }
    }
    Ok(())
}

/// An adapter directory opened for reading.
pub struct Adapter {
    pub dir: PathBuf,
    pub config: AdapterConfig,
    pub tensors: Checkpoint,
    /// A directory trained by PEFT from a PiSSA or OLoRA init ([`Adapter::open_with`]):
    /// that init, which holds the record, the initial factors and `base/`.
    pub trained_from: Option<PathBuf>,
}

impl Adapter {
    /// Opens and validates an adapter directory: [`AdapterConfig::validate`], then the
    /// tensor file against it (`__metadata__` exactly [`file_metadata`], exactly the
    /// seven tensors of every target in the format's dtypes and mutually consistent
    /// shapes, nothing else). Every verb reads adapters through here, so one set of
    /// rules decides what a valid directory is; a violation is an error (exit 2)
    /// naming the file and the tensor or field.
    pub fn open(dir: &Path) -> Result<Adapter> {
        let peft = crate::io::file::is_regular(&dir.join(GSE_CONFIG_FILE))?;
        let cfg_path = dir.join(if peft { GSE_CONFIG_FILE } else { CONFIG_FILE });
        let text = crate::io::file::read_text_capped(&cfg_path, crate::io::file::JSON_CAP)?;
        let bad_config = |reason: String| Error::BadConfig {
            path: cfg_path.clone(),
            reason,
        };
        let value: serde_json::Value = serde_json::from_str(&text)
            .map_err(|e| bad_config(format!("not a gse adapter config: {e}")))?;
        let (format, version) = (value.get("format"), value.get("format_version"));
        if format.and_then(|f| f.as_str()) != Some(FORMAT)
            || version.and_then(|v| v.as_u64()) != Some(u64::from(FORMAT_VERSION))
        {
            let show =
                |v: Option<&serde_json::Value>| v.map_or("(none)".to_string(), |v| v.to_string());
            let peft = value.get("peft_type").and_then(|p| p.as_str()) == Some("LORA");
            return Err(bad_config(format!(
                "format {} version {} is not `{FORMAT}` version {FORMAT_VERSION}{}",
                show(format),
                show(version),
                if peft {
                    " (a PEFT LoRA config: a directory PEFT trained from a `gse init --method pissa|olora` init is read with `--init INIT`)"
                } else {
                    ""
                }
            )));
        }
        let config: AdapterConfig = serde_path_to_error::deserialize(value).map_err(|e| {
            bad_config(format!(
                "not a gse adapter config: `{}`: {}",
                e.path(),
                e.inner()
            ))
        })?;
        config.validate().map_err(bad_config)?;
        if peft != (config.file_layout == FileLayout::PeftLora) {
            return Err(bad_config(format!(
                "`file_layout` `{}` does not fit a directory {} `{GSE_CONFIG_FILE}`",
                if peft { "gse" } else { "peft-lora" },
                if peft { "with" } else { "without" }
            )));
        }
        if peft {
            check_peft_config(&dir.join(CONFIG_FILE), &config)?;
        }
        let model = dir.join(MODEL_FILE);
        let tensors = Checkpoint::open(&model.to_string_lossy(), None)?;
        let adapter = Adapter {
            dir: dir.to_path_buf(),
            config,
            tensors,
            trained_from: None,
        };
        adapter.validate_tensors()?;
        Ok(adapter)
    }

    /// [`Adapter::open`], or, for a plain PEFT LoRA directory (no gse config) trained
    /// from the PiSSA or OLoRA init `init`, that directory read with the init's record
    /// (`at_init: false`): its `adapter_config.json` must say what the record says and
    /// its tensors be PEFT's two per target; the initial factors and `base/` are the
    /// init's. Without `init` such a directory is an error saying to pass it.
    pub fn open_with(dir: &Path, init: Option<&Path>) -> Result<Adapter> {
        let gse_config = crate::io::file::is_regular(&dir.join(GSE_CONFIG_FILE))?;
        if gse_config || !is_peft_lora(&dir.join(CONFIG_FILE)) {
            return Adapter::open(dir);
        }
        let Some(init) = init else {
            return Err(Error::Usage(format!(
                "`{}` is a PEFT LoRA directory without gse's record (`{GSE_CONFIG_FILE}`)\nhint: if PEFT trained it from a `gse init --method pissa|olora` directory, pass that directory as `--init INIT`",
                dir.display()
            )));
        };
        let from = Adapter::open(init)?;
        if from.config.file_layout != FileLayout::PeftLora || !from.config.at_init {
            return Err(Error::Usage(format!(
                "`--init {}` is not a PiSSA or OLoRA init (`gse init --method pissa|olora`), which `{}` would have been trained from",
                init.display(),
                dir.display()
            )));
        }
        let mut config = from.config.clone();
        config.at_init = false;
        check_peft_config(&dir.join(CONFIG_FILE), &config)?;
        let model = dir.join(MODEL_FILE);
        let adapter = Adapter {
            dir: dir.to_path_buf(),
            config,
            tensors: Checkpoint::open(&model.to_string_lossy(), None)?,
            trained_from: Some(init.to_path_buf()),
        };
        adapter.validate_tensors()?;
        Ok(adapter)
    }

    /// Where the backbone is stored: `DIR/base/`, or the init's for a directory
    /// PEFT trained from it.
    pub fn base_dir(&self) -> PathBuf {
        self.trained_from
            .as_deref()
            .unwrap_or(&self.dir)
            .join(BASE_DIR)
    }

    /// `[m, n]` of a target, from its stored factors (`lora_B [G, m, r_g]`,
    /// `lora_A [G, r_g, n]`; present even when `G = 0`). Validated by [`Adapter::open`].
    pub fn target_shape(&self, module: &str) -> Result<[usize; 2]> {
        let keys = Keys::of(module, &self.config);
        let a = self.tensors.require(&keys.gen_a)?;
        let b = self.tensors.require(&keys.gen_b)?;
        match (&a.shape[..], &b.shape[..], self.config.file_layout) {
            ([_, _, n], [_, m, _], FileLayout::Gse) => Ok([*m, *n]),
            ([_, n], [m, _], FileLayout::PeftLora) => Ok([*m, *n]),
            _ => Err(Error::Shape {
                tensor: keys.gen_a.clone(),
                path: self.tensors.shard_path(a).to_path_buf(),
                expected: vec![
                    self.config.num_generalized_experts,
                    self.config.generalized_rank,
                    0,
                ],
                got: a.shape.clone(),
            }),
        }
    }

    fn validate_tensors(&self) -> Result<()> {
        let file = self.tensors.shards[0].path.clone();
        let bad = |reason: String| Error::BadConfig {
            path: file.clone(),
            reason,
        };
        let want = file_metadata_of(self.config.file_layout);
        match &self.tensors.shards[0].metadata {
            Some(m) if *m == want => {}
            Some(m) => {
                let mut got: Vec<String> = m.iter().map(|(k, v)| format!("{k:?}: {v:?}")).collect();
                got.sort();
                return Err(bad(format!(
                    "`__metadata__` is {{{}}}, not {{\"format\": \"{FORMAT}\", \"format_version\": \"{FORMAT_VERSION}\"}}",
                    got.join(", ")
                )));
            }
            None => {
                return Err(bad(format!(
                    "`__metadata__` is missing (a gse adapter file has {{\"format\": \"{FORMAT}\", \"format_version\": \"{FORMAT_VERSION}\"}})"
                )))
            }
        }
        let cfg = &self.config;
        let mut expected = std::collections::HashSet::new();
        for module in &cfg.target_modules {
            let [m, n] = self.target_shape(module)?;
            for (i, (key, shape)) in Keys::of(module, cfg)
                .stored(cfg, m, n)
                .into_iter()
                .enumerate()
            {
                let t = self.tensors.require(key)?;
                let dtype = if i < 5 {
                    cfg.adapter_dtype.dtype().to_safetensors()
                } else {
                    safetensors::Dtype::F32
                };
                if t.shape != shape {
                    return Err(Error::Shape {
                        tensor: key.to_string(),
                        path: file.clone(),
                        expected: shape,
                        got: t.shape.clone(),
                    });
                }
                if t.dtype != dtype {
                    return Err(bad(format!(
                        "tensor `{key}` has dtype {}, expected {} (`adapter_dtype` {})",
                        crate::io::dtype::dtype_name(t.dtype),
                        crate::io::dtype::dtype_name(dtype),
                        cfg.adapter_dtype
                    )));
                }
                expected.insert(key.to_string());
            }
        }
        if let Some(t) = self
            .tensors
            .tensors
            .iter()
            .find(|t| !expected.contains(&t.name))
        {
            return Err(bad(format!(
                "tensor `{}` is not one of the tensors of a target in `target_modules`",
                t.name
            )));
        }
        Ok(())
    }

    /// Reads and shape-checks one target's tensors; `m`, `n` come from the base weight.
    pub fn factors(&self, module: &str, m: usize, n: usize) -> Result<TargetFactors> {
        let keys = Keys::of(module, &self.config);
        let mut vals: Vec<Vec<f32>> = Vec::with_capacity(7);
        for (key, shape) in keys.stored(&self.config, m, n) {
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
        if self.config.file_layout == FileLayout::PeftLora {
            // The one generalized expert; its scale is the config's `lora_alpha / r`
            // (`s_g`), the spectrum is in the report.
            let cfg = &self.config;
            vals.extend([
                Vec::new(),
                Vec::new(),
                Vec::new(),
                vec![cfg.s_g as f32],
                Vec::new(),
            ]);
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

impl Adapter {
    /// The factors this adapter started from: the `gse init` directory `init` when
    /// given (or that directory's own `INIT_MODEL_FILE` when it is itself trained), else
    /// this directory's `INIT_MODEL_FILE`, else `None` for an adapter at init (its own
    /// factors are the initial ones). A trained adapter with neither is an error.
    /// The init must have the same targets and expert layout.
    pub fn initial(&self, init: Option<&Path>) -> Result<Option<Adapter>> {
        let found = match init.or(self.trained_from.as_deref()) {
            Some(dir) => {
                let a = Adapter::open(dir)?;
                if a.config.at_init {
                    a
                } else {
                    a.own_init()?.ok_or_else(|| Error::Usage(format!(
                        "`{}` is a trained adapter without `{INIT_MODEL_FILE}`: `--init` names the `gse init` directory",
                        dir.display()
                    )))?
                }
            }
            None => match self.own_init()? {
                Some(a) => a,
                None if self.config.at_init => return Ok(None),
                None => {
                    return Err(Error::Usage(format!(
                        "`{}` is a trained adapter (`at_init: false`) without `{INIT_MODEL_FILE}`, so its initial factors are unknown\nhint: pass `--init INIT`, the `gse init` directory it was trained from",
                        self.dir.display()
                    )))
                }
            },
        };
        let (a, b) = (&found.config, &self.config);
        if a.target_modules != b.target_modules || a.layout() != b.layout() {
            return Err(Error::BadConfig {
                path: found.dir.join(CONFIG_FILE),
                reason: format!(
                    "the init's targets or expert layout differ from `{}`'s",
                    self.dir.display()
                ),
            });
        }
        Ok(Some(found))
    }

    /// `DIR/INIT_MODEL_FILE` opened with this config marked at init, if present.
    fn own_init(&self) -> Result<Option<Adapter>> {
        let p = self.dir.join(INIT_MODEL_FILE);
        if !p.is_file() {
            return Ok(None);
        }
        let tensors = Checkpoint::open(&p.to_string_lossy(), None)?;
        let mut config = self.config.clone();
        config.at_init = true;
        Ok(Some(Adapter {
            dir: self.dir.clone(),
            config,
            tensors,
            trained_from: None,
        }))
    }

    /// [`Adapter::factors`], rejecting the first non-finite value, naming its tensor.
    pub fn finite_factors(&self, module: &str, m: usize, n: usize) -> Result<TargetFactors> {
        let f = self.factors(module, m, n)?;
        if let Some((key, index, value)) = f.non_finite().into_iter().next() {
            let t = self.tensors.require(&key)?;
            return Err(Error::NonFinite {
                path: self.tensors.shard_path(t).to_path_buf(),
                tensor: key,
                index,
                value,
            });
        }
        Ok(f)
    }
}

/// A paper-convention config with `g` generalized and `e` specialized experts of rank
/// `d`, top-1, F32 factors, targets `a` and `b`: the fixture of unit tests.
#[cfg(test)]
pub(crate) fn test_config(g: usize, e: usize, d: usize) -> AdapterConfig {
    let spec = AdapterSpec {
        convention: Convention::Paper,
        init: Init::Svd,
        layout: ExpertLayout {
            rank: (g + e) * d,
            num_experts: g + e,
            num_generalized: g,
            num_specialized: e,
            generalized_rank: d,
            specialized_rank: d,
            top_k: 1,
        },
        s_g: 2.0,
        s_base: 2.0,
        specialized_scaling: SpecializedScaling::TraceInverse,
        router_std: 0.02,
        adapter_dtype: AdapterDtype::F32,
        base_dtype: BaseDtype::Same,
        svd: SvdOptions::default(),
        seed: 0,
        base_model: String::new(),
        file_layout: crate::gse::adapter::FileLayout::Gse,
    };
    AdapterConfig::new(&spec, vec!["a".into(), "b".into()], true)
}
