//! `gse import FILE --format vla-gse --init ADAPTER --out DIR`: a trained checkpoint of
//! the public VLA-GSE code back into a gse adapter directory (`crate::export::vla_gse`),
//! so that verify, merge and the LoRA export work on it.

use serde_json::json;

use super::{print_json, staged, Context, Outcome};
use crate::cli::{ImportArgs, ImportFormatArg};
use crate::gse::adapter::Adapter;
use crate::io::checkpoint::Checkpoint;

pub fn run(ctx: &Context, args: ImportArgs) -> crate::Result<Outcome> {
    let ImportFormatArg::VlaGse = args.format;
    let ext = args.file.extension().and_then(|e| e.to_str()).unwrap_or("");
    if matches!(ext, "pt" | "pth" | "bin" | "ckpt") {
        return Err(crate::error::Error::Usage(format!(
            "`{}` is a torch.save file; gse reads safetensors\nhint: python -c \"from gse_torch.vla_gse import pt_to_safetensors; pt_to_safetensors('{}', 'ckpt.safetensors')\" (drops the alias keys), then import ckpt.safetensors",
            args.file.display(),
            args.file.display()
        )));
    }
    let init = Adapter::open(&args.init)?;
    let file = Checkpoint::open(&args.file.to_string_lossy(), None)?;
    let (out, summary) = staged(&args.out, &[&args.file, &args.init], args.force, |dir| {
        crate::export::vla_gse::import_vla_gse(&file, &init, &args.prefix, dir)
    })?;
    if ctx.json {
        print_json(&json!({
            "schema": 1,
            "format": "vla-gse",
            "out": out,
            "init": args.init,
            "prefix": args.prefix,
            "summary": summary,
        }));
    } else {
        ctx.reporter.info(&format!(
            "imported {} targets ({} GSE keys read, {} other keys ignored, {} converted to the init's dtypes) into `{}`",
            summary.targets,
            summary.keys_read,
            summary.keys_ignored,
            summary.converted,
            out.display()
        ));
    }
    Ok(Outcome::Ok)
}
