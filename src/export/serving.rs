//! `gse export --format peft-lora --for RUNTIME`: the LoRA export restricted to what the
//! runtime applies. Each target is named by the module path transformers builds, or,
//! where the runtime maps that name onto no module of the model it builds, by the name
//! the checkpoint stores (PaliGemma's vision tower: vLLM keeps `vision_tower.vision_model.`,
//! transformers 5 calls it `model.vision_tower.`); a target the runtime applies under
//! neither name is left out and named, before anything is written. The runtime's
//! loading is [`crate::serve::check`], the same replay as `gse check`.

use crate::error::{Error, Result};
use crate::io::checkpoint::Checkpoint;
use crate::io::TensorMeta;
use crate::serve::{Engine, Group, Runtime, Verdict};
use crate::util::progress::Reporter;

use super::lora_layout::{Item, Unit};

/// What the runtime needs to serve the export.
pub(super) struct Served {
    /// Server options, e.g. `--enable-lora --max-lora-rank 16`.
    pub(super) options: Vec<String>,
    /// Notes for the user (tower option, names, MoE).
    pub(super) notes: Vec<String>,
}

/// The verdict of the runtime on each unit named as `units` name it, served on `original`.
fn verdicts(
    rt: &'static Runtime,
    serving: &'static crate::model::family::Serving,
    model: &[TensorMeta],
    units: &[&Unit],
    rank: usize,
) -> Vec<(Verdict, Option<Group>)> {
    let tensors: Vec<TensorMeta> = units
        .iter()
        .flat_map(|u| {
            let [a, b] = u.shapes();
            [
                TensorMeta {
                    name: u.key_a.clone(),
                    dtype: safetensors::Dtype::F32,
                    shape: a.to_vec(),
                },
                TensorMeta {
                    name: u.key_b.clone(),
                    dtype: safetensors::Dtype::F32,
                    shape: b.to_vec(),
                },
            ]
        })
        .collect();
    let config = serde_json::json!({"peft_type": "LORA", "r": rank});
    let engine = Engine {
        tower: true,
        ..Engine::default()
    };
    let report = crate::serve::check(rt, serving, model, &config, &tensors, &engine);
    // A unit is applied when both its factors are.
    report
        .tensors
        .chunks(2)
        .map(|ab| {
            let bad = ab.iter().find(|f| f.verdict != Verdict::Applied);
            (
                bad.map_or(Verdict::Applied, |f| f.verdict.clone()),
                ab[0].group,
            )
        })
        .collect()
}

/// Keeps the items the runtime applies, each with whether it is named by the checkpoint's
/// names (`stored`) rather than by module path (`units`), and says what it left out.
#[allow(clippy::too_many_arguments)]
pub(super) fn restrict<'a>(
    rt: &'static Runtime,
    model_config: Option<&serde_json::Value>,
    original: &Checkpoint,
    items: Vec<Item<'a>>,
    units: Vec<Unit>,
    stored: Vec<Unit>,
    rank: usize,
    rep: &Reporter,
) -> Result<(Vec<(Item<'a>, bool)>, Served)> {
    let config = model_config.ok_or_else(|| {
        Error::Usage(format!(
            "`--for {}`: the original has no config.json, so its model family (and the runtime's names) is unknown",
            rt.name
        ))
    })?;
    let serving = rt
        .serving(config)
        .map_err(|e| Error::Usage(format!("`--for {}`: {e}", rt.name)))?;
    let max_lora_rank = rt.max_lora_rank(rank).ok_or_else(|| {
        Error::Usage(format!(
            "`--for {}`: rank {rank} is above the largest `{}` it accepts ({})",
            rt.name,
            rt.rank_option,
            rt.max_ranks.last().copied().unwrap_or(0)
        ))
    })?;
    let model = original.metas();
    let first = verdicts(rt, serving, &model, &units.iter().collect::<Vec<_>>(), rank);
    let second = verdicts(
        rt,
        serving,
        &model,
        &stored.iter().collect::<Vec<_>>(),
        rank,
    );
    let mut kept = Vec::new();
    let mut dropped: Vec<(String, String)> = Vec::new();
    let (mut renamed, mut tower, mut experts) = (0usize, 0usize, 0usize);
    for (((it, u), s), (v1, v2)) in items
        .into_iter()
        .zip(units)
        .zip(stored)
        .zip(first.into_iter().zip(second))
    {
        let (unit, group, by_stored) = match (v1, v2) {
            ((Verdict::Applied, g), _) => (u, g, false),
            (_, (Verdict::Applied, g)) => {
                renamed += 1;
                (s, g, true)
            }
            ((why, _), _) => {
                let why = match why {
                    Verdict::Ignored(w) | Verdict::Refused(w) | Verdict::Unknown(w) => w,
                    Verdict::Applied => String::new(),
                };
                dropped.push((u.pattern_key.clone(), why));
                continue;
            }
        };
        if matches!(group, Some(Group::Tower | Group::Connector)) {
            tower += 1;
        }
        if unit.experts {
            experts += 1;
        }
        kept.push((it, by_stored));
    }
    if !dropped.is_empty() {
        let mut reasons: Vec<(&str, Vec<&str>)> = Vec::new();
        for (m, w) in &dropped {
            match reasons.iter_mut().find(|(k, _)| k == w) {
                Some((_, ms)) => ms.push(m),
                None => reasons.push((w, vec![m])),
            }
        }
        for (why, ms) in reasons {
            rep.warn(&format!(
                "`--for {}`: {} targets left out of the export, {} would not apply them ({why}): {}",
                rt.name,
                ms.len(),
                rt.release,
                ms.join(", ")
            ));
        }
    }
    if kept.is_empty() {
        return Err(Error::Usage(format!(
            "`--for {}`: {} applies none of the targets",
            rt.name, rt.release
        )));
    }
    let mut options = vec![
        rt.lora_option.to_string(),
        format!("{} {max_lora_rank}", rt.rank_option),
    ];
    let mut notes = Vec::new();
    if tower > 0 {
        options.push(rt.tower_option.to_string());
        notes.push(format!(
            "{tower} targets are in the vision tower or connector: {} applies them only with `{}` (a multimodal engine with the model's processor, not `{}`; without the option they are dropped silently); `--modules language` leaves them out",
            rt.release, rt.tower_option, rt.language_only_option
        ));
    }
    if renamed > 0 {
        notes.push(format!(
            "{renamed} targets are named as the checkpoint stores them, which is what {} maps onto its modules; PEFT on transformers 5 names those modules differently and loads this adapter only without them",
            rt.release
        ));
    }
    if experts > 0 {
        notes.push(format!(
            "{experts} fused-expert LoRAs in PEFT's `target_parameters` layout, which {} reads for this family; its fused-MoE LoRA runs on its GPU builds only (Triton kernels), so gse has not run it",
            rt.release
        ));
    }
    Ok((kept, Served { options, notes }))
}

/// The runtime's verdict on exactly the units written: anything but applied is a bug of
/// [`restrict`] (the nesting of fused experts changed by what it left out), refused.
pub(super) fn confirm(
    rt: &'static Runtime,
    model_config: Option<&serde_json::Value>,
    original: &Checkpoint,
    units: &[Unit],
    rank: usize,
) -> Result<()> {
    let Some(serving) = model_config.and_then(|c| rt.serving(c).ok()) else {
        return Ok(());
    };
    let model = original.metas();
    let all: Vec<&Unit> = units.iter().collect();
    for (u, (v, _)) in units.iter().zip(verdicts(rt, serving, &model, &all, rank)) {
        if v != Verdict::Applied {
            return Err(Error::Usage(format!(
                "`--for {}`: the LoRA of `{}` would not be applied ({v:?}); leave it out with `--modules`",
                rt.name, u.pattern_key
            )));
        }
    }
    Ok(())
}
