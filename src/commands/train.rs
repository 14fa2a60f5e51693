//! `gse train`: resolve the flags into a training configuration, build the model
//! from a checkpoint (or the lab's default model, `crate::lab::default_model`),
//! generate the task, run the variants (or the gradient probe) on the worker pool,
//! write the outputs (`formats/train-log.md`) into a staging directory and commit it.

use serde_json::json;

use super::{print_json, thousands, Context, Outcome};
use crate::cli::settings::{train_config, train_plan};
use crate::cli::TrainArgs;
use crate::io::checkpoint::Checkpoint;
use crate::io::staging::Staging;
use crate::io::writer::{write_file, write_json};
use crate::lab::{
    log_csv, log_json, plot_svg, probe_gradients, train_variant, write_adapter, write_dataset,
    Backbone, Dataset, Head, ProbeRun, TrainConfig, VariantRun,
};

pub fn run(ctx: &Context, args: TrainArgs) -> crate::Result<Outcome> {
    let (variants, layout) = train_plan(&args)?;

    let inputs: Vec<std::path::PathBuf> = args.model.iter().map(Into::into).collect();
    let input_refs: Vec<&std::path::Path> = inputs.iter().map(|p| p.as_path()).collect();
    let staging = Staging::new(&args.out, &input_refs, args.force)?;
    let dir = staging.path().to_path_buf();
    let (ck, model_spec) = match &args.model {
        Some(m) => (
            Checkpoint::open_with(m, &ctx.hub(args.revision.as_deref(), args.offline))?,
            m.clone(),
        ),
        None => {
            let quiet = crate::util::progress::Reporter {
                show_progress: false,
                ..ctx.reporter
            };
            let ck = crate::lab::default_model(
                &dir.join("model"),
                args.blocks,
                ctx.seed,
                ctx.threads,
                &quiet,
            )?;
            let spec = staging.final_path().join("model");
            (ck, spec.to_string_lossy().into_owned())
        }
    };
    let router_std = crate::lab::router_std(&ck)?;
    let backbone = Backbone::from_checkpoint(&ck, args.blocks)?;
    backbone.check_rank(args.rank)?;
    let cfg = train_config(&args, ctx.seed, &layout, router_std, backbone.hidden);
    let (data_spec, train, heldout) = (cfg.data, cfg.data.train, cfg.data.heldout);
    let head = Head::init(backbone.hidden, data_spec.outputs(), ctx.seed);
    let t0 = std::time::Instant::now();
    let data = Dataset::generate(&backbone, &head, data_spec)?;
    ctx.reporter.debug(&format!(
        "data set: {} + {} samples, {} skills, input scale {:.4e}, in {:.1} s",
        train,
        heldout,
        args.skills,
        data.input_scale,
        t0.elapsed().as_secs_f64()
    ));
    write_dataset(&dir, &data, &backbone, &model_spec)?;

    if args.probe_gradients {
        let runs = run_probe(ctx, &backbone, &data, &cfg, &head, args.probe_batches)?;
        write_json(
            &dir.join("gradient_probe.json"),
            &json!({
                "schema": 1,
                "model": model_spec,
                "blocks": args.blocks,
                "config": cfg,
                "loss": "task L1 only (α = 0), at init, GSE layout with paper convention",
                "runs": runs,
            }),
        )?;
        let out = staging.commit()?;
        report_probe(ctx, &runs, &out);
        return Ok(Outcome::Ok);
    }

    let mut runs: Vec<VariantRun> = Vec::new();
    crate::util::pipeline::ordered_map(
        &variants,
        ctx.threads,
        2 * ctx.threads,
        |_, &v| train_variant(&backbone, &data, &cfg, v, &head),
        |_, _, run| {
            ctx.reporter.info(&format!(
                "{:<17} held-out L1 {:.5} → {:.5} (best {:.5}) in {:.1} s",
                run.variant.name(),
                run.evals.first().map_or(f64::NAN, |e| e.heldout_l1),
                run.final_heldout(),
                run.best_heldout(),
                run.seconds
            ));
            runs.push(run);
            Ok(())
        },
    )?;
    write_json(
        &dir.join("train_log.json"),
        &log_json(&cfg, &model_spec, &data, &runs),
    )?;
    write_file(&dir.join("train_log.csv"), log_csv(&runs).as_bytes())?;
    write_file(&dir.join("curves.svg"), plot_svg(&runs, &data).as_bytes())?;
    let mut saved = Vec::new();
    for r in runs.iter().filter(|r| r.variant.gse_format()) {
        let d = dir.join("adapters").join(r.variant.name());
        write_adapter(&d, r, &cfg, &ck, &model_spec)?;
        saved.push(r.variant.name());
    }
    let out = staging.commit()?;
    report_runs(ctx, &runs, &data, &out, &saved);
    Ok(Outcome::Ok)
}

fn run_probe(
    ctx: &Context,
    backbone: &Backbone,
    data: &Dataset,
    cfg: &TrainConfig,
    head: &Head,
    batches: usize,
) -> crate::Result<Vec<ProbeRun>> {
    let mut runs = Vec::new();
    crate::util::pipeline::ordered_map(
        &[false, true],
        ctx.threads,
        ctx.threads,
        |_, &constant| probe_gradients(backbone, data, cfg, head, constant, batches),
        |_, _, r| {
            runs.push(r);
            Ok(())
        },
    )?;
    Ok(runs)
}

fn opt(x: Option<f64>) -> String {
    x.map_or("n/a".into(), |v| format!("{v:.3}"))
}

fn report_probe(ctx: &Context, runs: &[ProbeRun], out: &std::path::Path) {
    if ctx.json {
        print_json(&json!({"schema": 1, "out": out, "runs": runs}));
        return;
    }
    let mut t = format!(
        "gradient probe at init ({} batches of {}); every column is a spread, max/min over the specialized experts of one target:\n\
         batch: mean ‖g‖²_F of the batch gradient; sample: mean per-sample ‖g‖²_F; theorem: Theorem 1's ρ_w·s·Tr(Σ Uᵀ G U) with ρ_w, G measured;\n\
         isotropic: s·Tr(Σ), the theorem with isotropic G and balanced routing; ρ_w: routing term; aniso: Tr(Σ Uᵀ G U)/Tr(Σ) (1 if G is isotropic)\n",
        runs.first().map_or(0, |r| r.batches),
        runs.first().map_or(0, |r| r.batch_size)
    );
    t += &format!(
        "{:<24} {:<13} {:>7} {:>7} {:>7} {:>7} {:>7} {:>7} {:>9} {:>7} {:>7} {:>7}\n",
        "target",
        "scaling",
        "batch A",
        "batch B",
        "smpl A",
        "smpl B",
        "thm A",
        "thm B",
        "isotropic",
        "ρ_w",
        "aniso L",
        "aniso R"
    );
    if let Some(first) = runs.first() {
        for (ti, tg) in first.targets.iter().enumerate() {
            for r in runs {
                let x = &r.targets[ti];
                // `….layers.0.mlp.up_proj` is shown from its layer index on.
                let name = tg
                    .module
                    .split_once(".layers.")
                    .map_or(tg.module.as_str(), |(_, rest)| rest);
                t += &format!(
                    "{:<24} {:<13} {:>7} {:>7} {:>7} {:>7} {:>7} {:>7} {:>9.3} {:>7} {:>7} {:>7}\n",
                    name,
                    r.scaling,
                    opt(x.spread_a),
                    opt(x.spread_b),
                    opt(x.sample_spread_a),
                    opt(x.sample_spread_b),
                    opt(x.theorem_spread_a),
                    opt(x.theorem_spread_b),
                    x.predicted_spread,
                    opt(x.rho_w_spread),
                    opt(x.anisotropy_l),
                    opt(x.anisotropy_r)
                );
            }
        }
    }
    for r in runs {
        t += &format!(
            "all targets, {:<13} batch spread A {} B {} (geometric mean over targets; max A {}, max B {})\n",
            r.scaling,
            opt(r.geomean_spread_a),
            opt(r.geomean_spread_b),
            opt(r.max_spread_a),
            opt(r.max_spread_b)
        );
    }
    print!("{t}");
    ctx.reporter.info(&format!(
        "wrote `{}`",
        out.join("gradient_probe.json").display()
    ));
}

fn report_runs(
    ctx: &Context,
    runs: &[VariantRun],
    data: &Dataset,
    out: &std::path::Path,
    saved: &[&str],
) {
    if ctx.json {
        print_json(&json!({
            "schema": 1,
            "out": out,
            "frozen_model_heldout_l1": data.frozen_l1.1,
            "variants": runs.iter().map(|r| json!({
                "name": r.variant.name(),
                "budget": r.budget,
                "initial_heldout_l1": r.evals.first().map(|e| e.heldout_l1),
                "final_heldout_l1": r.final_heldout(),
                "best_heldout_l1": r.best_heldout(),
            })).collect::<Vec<_>>(),
            "adapters": saved,
        }));
        return;
    }
    let head = runs.first().map_or(0, |r| r.budget.head);
    let mut table = format!(
        "trainable parameters (the action head, {} parameters, is the same for every variant):\n",
        thousands(head)
    );
    table += &format!(
        "{:<17} {:>9} {:>8}  {:>9} {:>9} {:>9} {:>9}\n",
        "variant", "adapters", "vs gse", "init L1", "final L1", "best L1", "skill MI"
    );
    for r in runs {
        let mi = r
            .evals
            .last()
            .map(|e| &e.skill_mi_bits)
            .filter(|m| !m.is_empty());
        let mi = mi.map_or("-".into(), |m| {
            format!("{:.3}", m.values().sum::<f64>() / m.len() as f64)
        });
        table += &format!(
            "{:<17} {:>9} {:>+7.2}%  {:>9.5} {:>9.5} {:>9.5} {:>9}\n",
            r.variant.name(),
            thousands(r.budget.adapter + r.budget.router),
            r.budget.vs_gse_percent,
            r.evals.first().map_or(f64::NAN, |e| e.heldout_l1),
            r.final_heldout(),
            r.best_heldout(),
            mi
        );
    }
    table += &format!(
        "held-out L1 of the frozen model (no adaptation): {:.5}; of the mean action: {:.5}\n\
         skill MI: mutual information (bits, mean over layers, held-out, at the end) between a sample's skill and its routed experts; at most log2({}) = {:.3}\n",
        data.frozen_l1.1,
        data.mean_action_l1,
        data.spec.skills,
        (data.spec.skills as f64).log2()
    );
    print!("{table}");
    ctx.reporter.info(&format!(
        "wrote `{}`: train_log.json, train_log.csv, curves.svg, dataset.json{}",
        out.display(),
        if saved.is_empty() {
            String::new()
        } else {
            format!(", adapters/{{{}}}", saved.join(","))
        }
    ));
}
