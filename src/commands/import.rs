//! `gse import FILE --format vla-gse --init ADAPTER --out DIR`: a trained checkpoint of
//! the public VLA-GSE code back into a gse adapter directory (`crate::export::vla_gse`),
//! so that verify, merge and the LoRA export work on it.

use serde_json::json;

use super::{print_json, staged, Context, Outcome};
use crate::cli::ImportArgs;
use crate::gse::adapter::Adapter;
use crate::gse::backbone::Backbone;
use crate::io::checkpoint::Checkpoint;

pub fn run(ctx: &Context, args: ImportArgs) -> crate::Result<Outcome> {
    let path = crate::cli::settings::import_file(&args)?;
    let init = Adapter::open(&args.init)?;
    let file = Checkpoint::open(&path.to_string_lossy(), None)?;
    let backbone = Backbone::open(&init, None, &ctx.hub(None, false))?;
    // The original an adapter-only init records is an input too: no output lands in it.
    let original = backbone.original_dir();
    let mut inputs = vec![path, args.init.as_path()];
    inputs.extend(original.as_deref());
    let (out, summary) = staged(&args.out, &inputs, args.force, |dir| {
        crate::export::vla_gse::import_vla_gse(
            &file,
            &init,
            &backbone,
            &args.prefix,
            dir,
            &ctx.reporter,
        )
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
