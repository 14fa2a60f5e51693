//! `gse forward`: run one target's GSE layer (`crate::gse::layer`) of an adapter
//! directory on a batch of inputs and write golden vectors (`formats/forward-io.md`).

use safetensors::Dtype;
use serde_json::json;

use super::{print_json, Context, Outcome};
use crate::cli::ForwardArgs;
use crate::error::Error;
use crate::gse::adapter::Adapter;
use crate::gse::backbone::Backbone;
use crate::gse::layer::GseLayer;
use crate::io::checkpoint::Checkpoint;
use crate::io::TensorMeta;

pub fn run(ctx: &Context, args: ForwardArgs) -> crate::Result<Outcome> {
    let adapter = Adapter::open(&args.dir)?;
    let base = Backbone::open(&adapter, None, &ctx.hub(None, false))?;
    if !adapter.config.target_modules.contains(&args.module) {
        let known = &adapter.config.target_modules;
        return Err(Error::Usage(format!(
            "`{}` is not a target of the adapter `{}` ({} targets{})",
            args.module,
            args.dir.display(),
            known.len(),
            known
                .first()
                .map(|k| format!(", e.g. `{k}`"))
                .unwrap_or_default()
        )));
    }
    let layer = GseLayer::from_adapter(&adapter, &base, &args.module)?;

    let input = Checkpoint::open(&args.input.to_string_lossy(), None)?;
    if input.tensors.len() != 1 {
        return Err(Error::bad_safetensors(
            &args.input,
            format!(
                "holds {} tensors; `gse forward` reads exactly one, [..., n]",
                input.tensors.len()
            ),
        ));
    }
    let xt = &input.tensors[0];
    // Any leading dimensions, as nn.Linear: [..., n] is that many tokens of n features.
    if xt.shape.last() != Some(&layer.n) {
        let mut expected = xt.shape.clone();
        match expected.last_mut() {
            Some(last) => *last = layer.n,
            None => expected.push(layer.n),
        }
        return Err(Error::Shape {
            tensor: xt.name.clone(),
            path: args.input.clone(),
            expected,
            got: xt.shape.clone(),
        });
    }
    let lead = &xt.shape[..xt.shape.len() - 1];
    let tokens: usize = lead.iter().product();
    let with_last = |last: usize| -> Vec<usize> {
        let mut s = lead.to_vec();
        s.push(last);
        s
    };
    let x: Vec<f64> = input
        .read_f32_finite(xt)?
        .iter()
        .map(|&v| v as f64)
        .collect();

    crate::io::staging::refuse_overlap(&args.out, &[&args.input, &args.dir])?;
    match std::fs::symlink_metadata(&args.out) {
        Err(_) => {}
        Ok(m) if !m.file_type().is_file() => {
            return Err(Error::Usage(format!(
                "output `{}` is {}, not a regular file; gse replaces only files it can write",
                args.out.display(),
                crate::io::file::kind_of(&m)
            )))
        }
        Ok(_) if !args.force => {
            return Err(Error::Usage(format!(
                "output `{}` exists; pass `--force` to replace it",
                args.out.display()
            )))
        }
        Ok(_) => {}
    }
    let (y, cache) = layer.forward(&x, tokens);
    let r = &cache.routing;
    let (e, k) = (r.experts, r.top_k);
    let f32s =
        |v: &[f64]| -> Vec<u8> { v.iter().flat_map(|x| (*x as f32).to_le_bytes()).collect() };
    let tensors: Vec<(&str, Dtype, Vec<usize>, Vec<u8>)> = vec![
        ("y", Dtype::F32, with_last(layer.m), f32s(&y)),
        (
            "topk_indices",
            Dtype::I64,
            with_last(k),
            r.topk
                .iter()
                .flat_map(|&i| (i as i64).to_le_bytes())
                .collect(),
        ),
        ("topk_weights", Dtype::F32, with_last(k), f32s(&r.weights)),
        ("f", Dtype::F32, vec![e], f32s(&r.f)),
        ("P", Dtype::F32, vec![e], f32s(&r.p_mean)),
        ("l_bal", Dtype::F32, vec![1], f32s(&[r.l_bal])),
    ];
    let metadata = [
        ("format", "gse-forward".to_string()),
        ("module", args.module.clone()),
        (
            "convention",
            format!("{:?}", adapter.config.convention).to_lowercase(),
        ),
        ("top_k", k.to_string()),
        ("bias", layer.bias.is_some().to_string()),
    ]
    .into_iter()
    .map(|(a, b)| (a.to_string(), b))
    .collect();
    let tensors: Vec<_> = tensors
        .into_iter()
        .map(|(name, dtype, shape, bytes)| {
            (
                TensorMeta {
                    name: name.to_string(),
                    dtype,
                    shape,
                },
                bytes,
            )
        })
        .collect();
    crate::io::writer::write_safetensors_atomically(&args.out, Some(metadata), &tensors)?;

    if ctx.json {
        print_json(&json!({
            "schema": 1,
            "out": args.out,
            "module": args.module,
            "tokens": tokens,
            "in_features": layer.n,
            "out_features": layer.m,
            "specialized_experts": e,
            "top_k": k,
            "bias": layer.bias.is_some(),
            "f": r.f,
            "P": r.p_mean,
            "l_bal": r.l_bal,
        }));
    } else {
        ctx.reporter.info(&format!(
            "wrote `{}`: `{}` on {tokens} tokens ([{}, {}], {e} routed experts, top-{k}{}), L_bal = {:.6}",
            args.out.display(),
            args.module,
            layer.m,
            layer.n,
            if layer.bias.is_some() { ", bias" } else { "" },
            r.l_bal
        ));
    }
    Ok(Outcome::Ok)
}
