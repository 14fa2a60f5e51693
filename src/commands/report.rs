//! `gse report ADAPTER --out FILE.html`: the adapter's page (`crate::report`), written
//! as one staged file.

use std::io::Write;

use serde_json::json;

use super::{print_json, Context, Outcome};
use crate::cli::ReportArgs;
use crate::error::IoContext;
use crate::io::staging::Staging;

pub fn run(ctx: &Context, args: ReportArgs) -> crate::Result<Outcome> {
    let data = crate::report::collect(&args.dir)?;
    let page = crate::report::render(&data);
    let (staging, mut file) = Staging::file(&args.out, &[&args.dir], args.force)?;
    file.write_all(page.as_bytes())
        .and_then(|()| file.sync_all())
        .at("write", staging.path())?;
    drop(file);
    let out = staging.commit()?;
    let targets = data["targets"].as_array().map_or(0, Vec::len);
    if ctx.json {
        print_json(&json!({"schema": 1, "out": out, "targets": targets, "bytes": page.len()}));
    } else {
        ctx.reporter.info(&format!(
            "wrote the report of {targets} targets to file://{}",
            out.display()
        ));
    }
    Ok(Outcome::Ok)
}
