//! Serving runtimes: what one does with a PEFT LoRA adapter, replayed offline.
//!
//! A runtime loads an adapter by its tensor names: it maps each name onto a module of
//! the model it builds (the renames of the family file's `serve` entry,
//! [`crate::model::family::Serving`]), refuses the whole adapter for some mistakes
//! (a module suffix the model lacks, a rank above its limit) and silently drops the
//! tensors of others (a wrong prefix, a vision-tower LoRA without the option that
//! enables it). [`check`] replays that for an adapter's tensors against the tensors of
//! the checkpoint it is served on: `gse check` lists every tensor that would be
//! ignored or refused (formats/peft-lora.md, "Serving"), and `gse export --for`
//! writes only what is applied.

use std::collections::BTreeMap;

use serde::Serialize;

use crate::io::TensorMeta;
use crate::model::family::Serving;

pub mod vllm;

/// A serving runtime whose LoRA loading gse replays.
#[derive(Debug)]
pub struct Runtime {
    /// `--for` value.
    pub name: &'static str,
    /// The release the rules were read from and measured with.
    pub release: &'static str,
    /// The values the runtime's `--max-lora-rank` accepts, ascending.
    pub max_ranks: &'static [usize],
    /// The server option that enables LoRA on the vision tower and connector.
    pub tower_option: &'static str,
    /// The server options every LoRA needs.
    pub lora_option: &'static str,
    /// The option that sets the largest rank.
    pub rank_option: &'static str,
    /// The option a text-only engine is started with.
    pub language_only_option: &'static str,
    /// Its loading rules: [`check`].
    pub rules: fn(&Rules) -> Report,
}

/// The inputs of a runtime's loading rules (see [`check`]).
pub struct Rules<'a> {
    pub runtime: &'static Runtime,
    pub serving: &'static Serving,
    pub model: &'a [TensorMeta],
    pub config: &'a serde_json::Value,
    pub tensors: &'a [TensorMeta],
    pub engine: &'a Engine,
}

/// Every runtime, in the order `--help` lists them.
pub const RUNTIMES: &[&Runtime] = &[&vllm::VLLM];

/// The runtime named `name`.
pub fn lookup(name: &str) -> Option<&'static Runtime> {
    RUNTIMES.iter().copied().find(|r| r.name == name)
}

impl Runtime {
    /// The smallest `--max-lora-rank` that holds an adapter of largest rank `rank`.
    pub fn max_lora_rank(&self, rank: usize) -> Option<usize> {
        self.max_ranks.iter().copied().find(|&r| r >= rank)
    }

    /// The runtime's rules for the family of a model's `config.json`, or why there are none.
    pub fn serving(&self, config: &serde_json::Value) -> Result<&'static Serving, String> {
        let family = crate::model::family::of_config(config)?;
        family.serve.get(self.name).ok_or_else(|| {
            format!(
                "how {} ({}) loads a LoRA of family `{}` is not recorded (the family file's `serve.{}` entry, formats/family.md)",
                self.name, self.release, family.name, self.name
            )
        })
    }
}

/// How the engine the adapter is served on is started.
#[derive(Clone, Copy, Debug, Default)]
pub struct Engine {
    /// With the option that enables tower and connector LoRA.
    pub tower: bool,
    /// Text only: no vision tower is built.
    pub language_only: bool,
    /// `--max-lora-rank` (`None`: the smallest that holds the adapter).
    pub max_lora_rank: Option<usize>,
}

/// Which part of a multimodal model a module is in (the runtime's LoRA wrappers).
#[derive(Clone, Copy, Debug, PartialEq, Eq, PartialOrd, Ord, Serialize)]
#[serde(rename_all = "lowercase")]
pub enum Group {
    Language,
    Tower,
    Connector,
}

/// What the runtime does with one tensor of the adapter.
#[derive(Clone, Debug, PartialEq, Eq, Serialize)]
#[serde(tag = "verdict", content = "why", rename_all = "lowercase")]
pub enum Verdict {
    Applied,
    /// Loaded and never used: the output is as if it were not there.
    Ignored(String),
    /// The runtime refuses the whole adapter because of it.
    Refused(String),
    /// Something gse does not model; not known to be applied.
    Unknown(String),
}

/// One tensor of the adapter.
#[derive(Clone, Debug, Serialize)]
pub struct Finding {
    pub tensor: String,
    /// The runtime's module name it maps to (`None`: the name does not parse).
    pub module: Option<String>,
    pub group: Option<Group>,
    #[serde(flatten)]
    pub verdict: Verdict,
}

/// What the runtime does with an adapter.
#[derive(Clone, Debug, Serialize)]
pub struct Report {
    pub runtime: &'static str,
    pub release: &'static str,
    /// Where the family's rules were read.
    pub source: &'static str,
    /// Every tensor of the adapter, in file order.
    pub tensors: Vec<Finding>,
    /// Refusals of the whole adapter for what its `adapter_config.json` says.
    pub refusals: Vec<String>,
    /// The adapter's largest rank (`r` and `rank_pattern`).
    pub rank: usize,
    /// The smallest `--max-lora-rank` that holds it (`None`: none does).
    pub max_lora_rank: Option<usize>,
}

impl Report {
    /// Every tensor applied and nothing refused.
    pub fn ok(&self) -> bool {
        self.refusals.is_empty() && self.tensors.iter().all(|f| f.verdict == Verdict::Applied)
    }

    /// Whether the runtime refuses the adapter as a whole.
    pub fn refused(&self) -> bool {
        !self.refusals.is_empty()
            || self
                .tensors
                .iter()
                .any(|f| matches!(f.verdict, Verdict::Refused(_)))
    }

    /// Applied tensors in `group`.
    pub fn applied_in(&self, group: Group) -> usize {
        self.tensors
            .iter()
            .filter(|f| f.verdict == Verdict::Applied && f.group == Some(group))
            .count()
    }

    /// The tensors that are not applied, by verdict and reason, in file order within each.
    pub fn by_reason(&self) -> BTreeMap<(u8, &str), Vec<&Finding>> {
        let mut out: BTreeMap<(u8, &str), Vec<&Finding>> = BTreeMap::new();
        for f in &self.tensors {
            let key = match &f.verdict {
                Verdict::Applied => continue,
                Verdict::Refused(w) => (0, w.as_str()),
                Verdict::Ignored(w) => (1, w.as_str()),
                Verdict::Unknown(w) => (2, w.as_str()),
            };
            out.entry(key).or_default().push(f);
        }
        out
    }
}

/// What the runtime does with the adapter whose `adapter_config.json` is `config` and
/// whose tensors are `tensors`, served on the checkpoint whose tensors are `model`
/// (names as stored), in `engine`.
pub fn check(
    runtime: &'static Runtime,
    serving: &'static Serving,
    model: &[TensorMeta],
    config: &serde_json::Value,
    tensors: &[TensorMeta],
    engine: &Engine,
) -> Report {
    (runtime.rules)(&Rules {
        runtime,
        serving,
        model,
        config,
        tensors,
        engine,
    })
}
