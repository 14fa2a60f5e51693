//! `gse forward`: run one target's GSE layer (`crate::layer`) of an adapter
//! directory on a batch of inputs and write golden vectors (`formats/forward-io.md`).

use std::path::{Path, PathBuf};

use safetensors::Dtype;
use serde_json::json;

use super::{print_json, Context, Outcome};
use crate::adapter::{Adapter, BASE_DIR};
use crate::checkpoint::Checkpoint;
use crate::cli::ForwardArgs;
use crate::error::{Error, IoContext};
use crate::layer::GseLayer;
use crate::plan::TensorMeta;
use crate::writer::SafetensorsWriter;

pub fn run(ctx: &Context, args: ForwardArgs) -> crate::Result<Outcome> {
    let adapter = Adapter::open(&args.dir)?;
    let base_dir = args.dir.join(BASE_DIR);
    let base = Checkpoint::open(&base_dir.to_string_lossy(), None)?;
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
                "holds {} tensors; `gse forward` reads exactly one, [T, n]",
                input.tensors.len()
            ),
        ));
    }
    let xt = &input.tensors[0];
    if xt.shape.len() != 2 || xt.shape[1] != layer.n {
        return Err(Error::Shape {
            tensor: xt.name.clone(),
            path: args.input.clone(),
            expected: vec![xt.shape.first().copied().unwrap_or(0), layer.n],
            got: xt.shape.clone(),
        });
    }
    let tokens = xt.shape[0];
    let x: Vec<f64> = input
        .read_f32_finite(xt)?
        .iter()
        .map(|&v| v as f64)
        .collect();

    refuse_overwrite(&args.out, &[&args.input, &args.dir])?;
    let (y, cache) = layer.forward(&x, tokens);
    let r = &cache.routing;
    let (e, k) = (r.experts, r.top_k);
    let f32s =
        |v: &[f64]| -> Vec<u8> { v.iter().flat_map(|x| (*x as f32).to_le_bytes()).collect() };
    let tensors: Vec<(&str, Dtype, Vec<usize>, Vec<u8>)> = vec![
        ("y", Dtype::F32, vec![tokens, layer.m], f32s(&y)),
        (
            "topk_indices",
            Dtype::I64,
            vec![tokens, k],
            r.topk
                .iter()
                .flat_map(|&i| (i as i64).to_le_bytes())
                .collect(),
        ),
        (
            "topk_weights",
            Dtype::F32,
            vec![tokens, k],
            f32s(&r.weights),
        ),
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
    write_atomically(&args.out, metadata, tensors)?;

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

fn absolute(p: &Path) -> PathBuf {
    std::fs::canonicalize(p).unwrap_or_else(|_| {
        let parent = p
            .parent()
            .filter(|q| !q.as_os_str().is_empty())
            .unwrap_or(Path::new("."));
        std::fs::canonicalize(parent)
            .unwrap_or_else(|_| parent.to_path_buf())
            .join(p.file_name().unwrap_or_default())
    })
}

/// The output may be neither the input file nor a file inside the adapter directory.
fn refuse_overwrite(out: &Path, inputs: &[&Path]) -> crate::Result<()> {
    let o = absolute(out);
    for input in inputs {
        let i = absolute(input);
        let relation = if o == i {
            Some("the same path as")
        } else if o.starts_with(&i) {
            Some("inside")
        } else {
            None
        };
        if let Some(relation) = relation {
            return Err(Error::OutputOverlapsInput {
                out: out.to_path_buf(),
                input: input.to_path_buf(),
                relation,
            });
        }
    }
    if o.is_dir() {
        return Err(Error::Usage(format!(
            "output `{}` is a directory",
            out.display()
        )));
    }
    Ok(())
}

/// Writes the file beside its final name and renames it into place.
fn write_atomically(
    out: &Path,
    metadata: std::collections::HashMap<String, String>,
    tensors: Vec<(&str, Dtype, Vec<usize>, Vec<u8>)>,
) -> crate::Result<()> {
    let name = out
        .file_name()
        .ok_or_else(|| Error::Usage(format!("`{}` is not a file name", out.display())))?
        .to_string_lossy()
        .into_owned();
    let tmp = out.with_file_name(format!(".{name}.gse-partial"));
    if let Some(parent) = out.parent().filter(|p| !p.as_os_str().is_empty()) {
        std::fs::create_dir_all(parent).at("create directory", parent)?;
    }
    let specs = tensors
        .iter()
        .map(|(n, d, s, _)| TensorMeta {
            name: n.to_string(),
            dtype: *d,
            shape: s.clone(),
        })
        .collect();
    let result = (|| {
        let mut w = SafetensorsWriter::create(&tmp, Some(metadata), specs)?;
        for (n, _, _, bytes) in &tensors {
            w.write(n, bytes)?;
        }
        w.finish()?;
        std::fs::rename(&tmp, out).at("rename into place", out)
    })();
    if result.is_err() {
        let _ = std::fs::remove_file(&tmp);
    }
    result
}
