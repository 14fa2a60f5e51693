//! Files (the reference lab, [`super`]).

#![allow(clippy::needless_range_loop)]

use super::*;

pub(super) fn f32_bytes(v: impl IntoIterator<Item = f64>) -> Vec<u8> {
    v.into_iter()
        .flat_map(|x| (x as f32).to_le_bytes())
        .collect()
}

/// `dataset.json` (the definition) and `dataset.safetensors` (the samples, the
/// skill means and the teacher's hidden changes, rounded to f32; training uses the
/// f64 values the definition generates).
pub fn write_dataset(
    dir: &std::path::Path,
    data: &Dataset,
    backbone: &Backbone,
    model: &str,
) -> Result<()> {
    use safetensors::Dtype;
    let spec = &data.spec;
    let (hd, outs, q) = (data.hidden, spec.outputs(), spec.teacher_rank);
    let mut tensors = Vec::new();
    for (name, split) in [("train", &data.train), ("heldout", &data.heldout)] {
        tensors.push((
            format!("{name}.inputs"),
            Dtype::F32,
            vec![split.len, hd],
            f32_bytes(split.x.iter().copied()),
        ));
        tensors.push((
            format!("{name}.actions"),
            Dtype::F32,
            vec![split.len, outs],
            f32_bytes(split.actions.iter().copied()),
        ));
        tensors.push((
            format!("{name}.skill"),
            Dtype::I64,
            vec![split.len],
            split
                .skill
                .iter()
                .flat_map(|&c| (c as i64).to_le_bytes())
                .collect(),
        ));
    }
    tensors.push((
        "skill_means".into(),
        Dtype::F32,
        vec![spec.skills, hd],
        f32_bytes(data.means.iter().copied()),
    ));
    let mut targets = serde_json::Map::new();
    for (d, t) in data.deltas.iter().zip(backbone.targets()) {
        tensors.push((
            format!("teacher.{}.u", d.module),
            Dtype::F32,
            vec![spec.skills, t.m, q],
            f32_bytes(d.u.iter().flatten().copied()),
        ));
        tensors.push((
            format!("teacher.{}.v", d.module),
            Dtype::F32,
            vec![spec.skills, t.n, q],
            f32_bytes(d.v.iter().flatten().copied()),
        ));
        targets.insert(
            d.module.clone(),
            json!({"shape": [t.m, t.n], "sigma1": d.sigma1, "delta_scale": d.delta_scale}),
        );
    }
    let tensors: Vec<_> = tensors
        .into_iter()
        .map(|(name, dtype, shape, bytes)| (crate::io::TensorMeta { name, dtype, shape }, bytes))
        .collect();
    crate::io::writer::write_safetensors(
        &dir.join("dataset.safetensors"),
        Some(
            [("format".to_string(), "gse-dataset".to_string())]
                .into_iter()
                .collect(),
        ),
        &tensors,
    )?;
    let def = json!({
        "schema": 1,
        "kind": "multi-skill-control",
        "model": model,
        "blocks": backbone.blocks.iter().map(|b| b.prefix.clone()).collect::<Vec<_>>(),
        "hidden_size": hd,
        "spec": spec,
        "inputs": {
            "definition": "x = scale · (μ_c + noise · ξ); skill c uniform over the skills, μ_c and ξ ~ N(0, I_H)",
            "scale": data.input_scale,
            "scale_definition": "scale = residual_ratio · RMS(o(z)) / RMS(z) over the training inputs z = μ_c + noise·ξ, o = the first frozen MLP block's output (on z, where RMSNorm's ε is negligible)",
            "actual_ratio": data.actual_ratio,
            "actual_ratio_definition": "RMS(x) / RMS(o(x)) on the training inputs x: differs from residual_ratio where mean(x²) is comparable to RMSNorm's ε",
        },
        "teacher": {
            "definition": "a = head₀(h_K) of the frozen model (W0 in every target, the OFT head at its seeded init) with W0 + ΔW_c in every target for a sample of skill c",
            "delta": "ΔW_c = delta_scale · U_c V_cᵀ, U_c [m, q] ~ N(0, 1/m), V_c [n, q] ~ N(0, 1/n), delta_scale = teacher_strength · σ₁(W0)",
            "rank": q,
            "targets": targets,
        },
        "actions": {"chunk": spec.chunk, "action_dim": spec.action_dim, "outputs": outs},
        "reference_l1": {
            "frozen_model_train": data.frozen_l1.0,
            "frozen_model_heldout": data.frozen_l1.1,
            "mean_action_heldout": data.mean_action_l1,
        },
        "random_streams": "Rng::for_tensor(seed, NAME, PURPOSE): skill means (`skill_means`, `data`), samples (`train` / `heldout`, `data`), teacher changes (`P.weight`, `teacher`), σ₁ start (`P.weight`, `teacher-svd`), head (`head.*`, `head`), batches (`train`, `batches`)",
        "tensors": {
            "file": "dataset.safetensors",
            "{split}.inputs": "[N, H] F32",
            "{split}.actions": "[N, chunk·action_dim] F32",
            "{split}.skill": "[N] I64",
            "skill_means": "[C, H] F32 (μ_c, before scale)",
            "teacher.{P}.u": "[C, m, q] F32",
            "teacher.{P}.v": "[C, n, q] F32",
        },
    });
    crate::io::writer::write_json(&dir.join("dataset.json"), &def)
}

/// Writes a trained variant of the gse layout as an adapter directory `dir`
/// (`formats/routing-stats.md`, "A trained adapter directory"):
/// `adapter_config.json` (`at_init: false`, `base_dtype` `f32`),
/// `adapter_model.safetensors` (the keys and shapes of `gse init`, F32), `base/` (a
/// mirror of `ck`, the checkpoint the model was built from, with the frozen `W̃0` of
/// the trained targets in F32 under their names `P.weight` and every other tensor
/// and file unchanged) and `routing_stats.json` (module → `E_x[w_i(x)]` on the
/// training split, summing to 1).
pub fn write_adapter(
    dir: &std::path::Path,
    run: &VariantRun,
    cfg: &TrainConfig,
    ck: &Checkpoint,
    base_model: &str,
) -> Result<()> {
    use crate::gse::adapter::{AdapterConfig, AdapterSpec, Init, SpecializedScaling};
    use safetensors::Dtype;
    let sh = &cfg.shape;
    let (g, e) = (sh.generalized, sh.specialized());
    let d = sh.expert_rank();
    for l in run.model.layers() {
        let uniform = l.generalized.len() == g
            && l.specialized.len() == e
            && l.generalized
                .iter()
                .chain(&l.specialized)
                .all(|x| x.rank == d);
        if !uniform {
            return Err(Error::Usage(format!(
                "variant `{}` does not have the gse adapter layout, so it cannot be saved as one",
                run.variant.name()
            )));
        }
    }
    std::fs::create_dir_all(dir.join(crate::gse::adapter::BASE_DIR))
        .map_err(|err| Error::io("create directory", dir, err))?;
    let (init, scaling) = match run.plans.first().map(|p| p.init) {
        Some(InitRule::NoSvd { .. }) => (Init::NoSvd, SpecializedScaling::Constant),
        Some(InitRule::Svd {
            spec: SpecScale::Constant { .. },
            ..
        }) => (Init::Svd, SpecializedScaling::Constant),
        _ => (Init::Svd, SpecializedScaling::TraceInverse),
    };
    let spec = AdapterSpec {
        convention: Convention::Paper,
        init,
        layout: sh.layout(),
        s_g: sh.s_g,
        s_base: sh.s_base,
        specialized_scaling: scaling,
        router_std: sh.router_std,
        adapter_dtype: crate::gse::adapter::AdapterDtype::F32,
        base_dtype: crate::gse::adapter::BaseDtype::F32,
        svd: SvdOptions::default(),
        seed: cfg.seed,
        base_model: base_model.to_string(),
        file_layout: crate::gse::adapter::FileLayout::Gse,
    };
    let targets = run.model.layers().map(|l| l.module.clone()).collect();
    let config = AdapterConfig::new(&spec, targets, false);
    let mut base: std::collections::HashMap<String, Vec<u8>> = std::collections::HashMap::new();
    let f32s = |v: &mut dyn Iterator<Item = f64>| -> Vec<f32> { v.map(|x| x as f32).collect() };
    let encode = |model: &crate::lab::model::Model| {
        let mut tensors = Vec::new();
        for (l, sigma) in model.layers().zip(&run.sigma) {
            let factors = crate::gse::adapter::TargetFactors {
                module: l.module.clone(),
                m: l.m,
                n: l.n,
                gen_a: f32s(&mut l.generalized.iter().flat_map(|x| x.a.iter().copied())),
                gen_b: f32s(&mut l.generalized.iter().flat_map(|x| x.b.iter().copied())),
                spec_a: f32s(&mut l.specialized.iter().flat_map(|x| x.a.iter().copied())),
                spec_b: f32s(&mut l.specialized.iter().flat_map(|x| x.b.iter().copied())),
                router: f32s(&mut l.router.iter().copied()),
                scaling: f32s(&mut l.generalized.iter().chain(&l.specialized).map(|x| x.scale)),
                sigma: f32s(&mut sigma.iter().copied()),
            };
            tensors.extend(factors.encode(&config));
        }
        tensors
    };
    let tensors = encode(&run.model);
    for l in run.model.layers() {
        base.insert(
            format!("{}.weight", l.module),
            f32_bytes(l.base.iter().copied()),
        );
    }
    crate::io::writer::write_safetensors(
        &dir.join(crate::gse::adapter::MODEL_FILE),
        Some(crate::gse::adapter::file_metadata()),
        &tensors,
    )?;
    // The initial factors, for the LoRA export's ΔW (formats/gse-adapter.md).
    crate::io::writer::write_safetensors(
        &dir.join(crate::gse::adapter::INIT_MODEL_FILE),
        Some(crate::gse::adapter::file_metadata()),
        &encode(&run.init_model),
    )?;
    crate::io::writer::write_mirror(
        ck,
        &dir.join(crate::gse::adapter::BASE_DIR),
        |t| {
            if base.contains_key(&t.name) {
                Dtype::F32
            } else {
                t.dtype
            }
        },
        |t| {
            Ok(match base.get(&t.name) {
                Some(b) => std::borrow::Cow::Owned(b.clone()),
                None => std::borrow::Cow::Borrowed(ck.bytes(t)),
            })
        },
    )?;
    crate::io::writer::write_json(
        &dir.join(crate::gse::adapter::CONFIG_FILE),
        &serde_json::to_value(&config).unwrap_or_default(),
    )?;
    let stats: serde_json::Map<String, Value> = run
        .final_train
        .routing
        .iter()
        .filter(|r| !r.w_mean.is_empty())
        .map(|r| (r.module.clone(), json!(r.w_mean)))
        .collect();
    crate::io::writer::write_json(
        &dir.join(crate::gse::routing::ROUTING_STATS_FILE),
        &Value::Object(stats),
    )
}
