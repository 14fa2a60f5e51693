//! Unit tests of the flag resolution.

use super::*;
use crate::cli::{Cli, Command};
use clap::Parser;

fn parse(args: &[&str]) -> Command {
    let mut all = vec!["gse"];
    all.extend_from_slice(args);
    Cli::try_parse_from(all).unwrap().command
}

fn init_args(extra: &[&str]) -> InitArgs {
    let mut a = vec!["init", "m", "--out", "o"];
    a.extend_from_slice(extra);
    match parse(&a) {
        Command::Init(a) => a,
        _ => unreachable!(),
    }
}

#[test]
fn init_spec_applies_ablations_and_config_defaults() {
    let cfg = serde_json::json!({"text_config": {"initializer_range": 0.05}});
    // The paper's defaults: rank 16 = 1 + 7 experts of rank 2, top-2, std from the config.
    let s = init_spec(&init_args(&[]), Some(&cfg), 7).unwrap();
    assert_eq!((s.layout.num_generalized, s.layout.num_specialized), (1, 7));
    assert_eq!((s.layout.specialized_rank, s.layout.top_k), (2, 2));
    assert_eq!((s.router_std, s.seed), (0.05, 7));
    assert_eq!(s.specialized_scaling, SpecializedScaling::TraceInverse);
    // `--router-std` wins and the config is not read (even an invalid one).
    let bad = serde_json::json!({"initializer_range": "big"});
    let s = init_spec(&init_args(&["--router-std", "0.1"]), Some(&bad), 0).unwrap();
    assert_eq!(s.router_std, 0.1);
    assert!(init_spec(&init_args(&[]), Some(&bad), 0)
        .unwrap_err()
        .to_string()
        .contains("--router-std"));
    // No config: 0.02.
    assert_eq!(
        init_spec(&init_args(&[]), None, 0).unwrap().router_std,
        0.02
    );
    // no-specialized: every expert generalized, nothing routed.
    let s = init_spec(&init_args(&["--ablation", "no-specialized"]), None, 0).unwrap();
    assert_eq!((s.layout.num_generalized, s.layout.top_k), (8, 0));
    // no-generalized: every expert specialized.
    let s = init_spec(&init_args(&["--ablation", "no-generalized"]), None, 0).unwrap();
    assert_eq!(s.layout.num_specialized, 8);
    // no-svd: no spectrum to balance, the convention's constant scales.
    let s = init_spec(&init_args(&["--ablation", "no-svd"]), None, 0).unwrap();
    assert_eq!(
        (s.init, s.specialized_scaling),
        (Init::NoSvd, SpecializedScaling::Constant)
    );
    let s = init_spec(
        &init_args(&["--ablation", "no-svd", "--convention", "reference"]),
        None,
        0,
    )
    .unwrap();
    assert_eq!(s.specialized_scaling, SpecializedScaling::Sqrt3EtaNOverR);
    let s = init_spec(
        &init_args(&["--convention", "reference", "--gradient-scale-balancing"]),
        None,
        0,
    )
    .unwrap();
    assert_eq!(s.specialized_scaling, SpecializedScaling::TraceInverse);
}

#[test]
fn init_spec_refuses_values_out_of_range() {
    for (flags, want) in [
        (&["--s-g", "0"][..], "--s-g"),
        (&["--s-base", "1e31"][..], "--s-base"),
        (&["--svd-tol", "1"][..], "--svd-tol"),
        (&["--router-std", "1e4"][..], "--router-std"),
        (&["--gradient-scale-balancing"][..], "reference` only"),
        (&["--rank", "15"][..], "rank"),
        (
            &["--ablation", "no-specialized", "--top-k", "5"][..],
            "`--top-k 5` routes",
        ),
    ] {
        let e = init_spec(&init_args(flags), None, 0)
            .unwrap_err()
            .to_string();
        assert!(e.contains(want), "{flags:?}: {e}");
    }
}

#[test]
fn parts_are_bounded_before_anything_is_sized_by_them() {
    let none = |_: &str| None;
    assert_eq!(shard("3/4", 356, none).unwrap(), (3, 4));
    assert!(shard("4/4", 356, none)
        .unwrap_err()
        .to_string()
        .contains("not below N = 4"));
    for huge in ["0/18446744073709551615", "0/1000000000", "0/357"] {
        let e = shard(huge, 356, none).unwrap_err().to_string();
        assert!(e.contains("more than the 356 targets"), "{huge}: {e}");
    }
    assert!(shard("0/18446744073709551616", 356, none).is_err());
    assert!(shard("x/2", 356, none)
        .unwrap_err()
        .to_string()
        .contains("`x`"));
    assert!(shard("2", 356, none)
        .unwrap_err()
        .to_string()
        .contains("I/N"));
    // env/N: a Kubernetes index, else a SLURM array's id less its minimum.
    let k8s = |k: &str| (k == "JOB_COMPLETION_INDEX").then(|| "2".to_string());
    assert_eq!(shard("env/4", 356, k8s).unwrap(), (2, 4));
    let slurm = |k: &str| match k {
        "SLURM_ARRAY_TASK_ID" => Some("11".to_string()),
        "SLURM_ARRAY_TASK_MIN" => Some("10".to_string()),
        "SLURM_ARRAY_TASK_COUNT" => Some("4".to_string()),
        _ => None,
    };
    assert_eq!(shard("env/4", 356, slurm).unwrap(), (1, 4));
    assert!(shard("env/3", 356, slurm)
        .unwrap_err()
        .to_string()
        .contains("4 tasks"));
    assert!(shard("env/3", 356, none)
        .unwrap_err()
        .to_string()
        .contains("neither"));
}

#[test]
fn routing_needs_its_stats_and_specialized_experts() {
    let cfg = AdapterConfig::new(
        &init_spec(&init_args(&[]), None, 0).unwrap(),
        vec!["a".into()],
        true,
    );
    assert!(matches!(
        routing(RoutingArg::Uniform, None, &cfg),
        Ok(Routing::Uniform)
    ));
    let e = routing(RoutingArg::Stats, None, &cfg)
        .unwrap_err()
        .to_string();
    assert!(e.contains("--stats FILE"), "{e}");
    let e = routing(RoutingArg::Uniform, Some(Path::new("s.json")), &cfg)
        .unwrap_err()
        .to_string();
    assert!(e.contains("only read with `--routing stats`"), "{e}");
    let mut all_generalized = cfg.clone();
    all_generalized.num_generalized_experts = 8;
    all_generalized.num_specialized_experts = 0;
    let e = routing(
        RoutingArg::Stats,
        Some(Path::new("s.json")),
        &all_generalized,
    )
    .unwrap_err()
    .to_string();
    assert!(e.contains("no specialized experts"), "{e}");
}

#[test]
fn exports_name_their_format_from_the_registry() {
    let Command::Merge(m) = parse(&["merge", "a", "--out", "o", "--to-lora", "8"]) else {
        unreachable!()
    };
    let r = ExportRequest::from_merge(&m).unwrap();
    assert_eq!((r.format.name(), r.options.rank), ("peft-lora", Some(8)));
    let Command::Merge(m) = parse(&["merge", "a", "--out", "o", "--dtype", "bf16"]) else {
        unreachable!()
    };
    let r = ExportRequest::from_merge(&m).unwrap();
    assert_eq!(
        (r.format.name(), r.options.dtype),
        ("dense", Some(FloatDtype::Bf16))
    );
    // The old spelling of --original still works.
    let Command::Export(e) = parse(&[
        "export",
        "a",
        "--format",
        "vla-gse",
        "--out",
        "o",
        "--base-model",
        "M",
    ]) else {
        unreachable!()
    };
    let r = ExportRequest::from_export(&e).unwrap();
    assert_eq!(
        (r.format.name(), r.options.original.as_deref()),
        ("vla-gse", Some("M"))
    );
    assert!(Cli::try_parse_from(["gse", "export", "a", "--format", "gguf", "--out", "o"]).is_err());
}

#[test]
fn budget_inputs_and_gate() {
    let budget_of = |a: &[&str]| {
        let mut all = vec!["budget"];
        all.extend_from_slice(a);
        match parse(&all) {
            Command::Budget(b) => budget(&b),
            _ => unreachable!(),
        }
    };
    assert_eq!(
        budget_of(&["a/Config.JSON"]).unwrap().input,
        BudgetInput::Config("a/Config.JSON".into())
    );
    assert_eq!(
        budget_of(&["Org/M"]).unwrap().input,
        BudgetInput::Checkpoint("Org/M".into())
    );
    let r = budget_of(&["m", "--action-head", "oft", "--action-dim", "14"]).unwrap();
    assert_eq!(r.action_dim, Some(14));
    assert!(budget_of(&["c.json", "--revision", "v1"])
        .unwrap_err()
        .to_string()
        .contains("--revision"));
    assert!(budget_of(&["m", "--max-trainable-percent=-1"]).is_err());
    assert!(budget_of(&["m", "--max-trainable-percent", "NaN"]).is_err());
}

#[test]
fn train_variants_are_parsed_once_each() {
    let Command::Train(t) = parse(&[
        "train",
        "--out",
        "o",
        "--variant",
        "lora",
        "--variant",
        "gse",
        "--variant",
        "lora",
    ]) else {
        unreachable!()
    };
    let (v, layout) = train_plan(&t).unwrap();
    assert_eq!(v, [lab::Variant::Lora, lab::Variant::Gse]);
    assert_eq!(layout.rank, 16);
    let Command::Train(t) = parse(&["train", "--out", "o"]) else {
        unreachable!()
    };
    assert_eq!(train_plan(&t).unwrap().0, lab::Variant::DEFAULT.to_vec());
    let Command::Train(t) = parse(&["train", "--out", "o", "--variant", "dora"]) else {
        unreachable!()
    };
    assert!(train_plan(&t)
        .unwrap_err()
        .to_string()
        .contains("unknown variant `dora`"));
    let Command::Train(t) = parse(&["train", "--out", "o", "--lr-head", "0"]) else {
        unreachable!()
    };
    assert!(train_plan(&t)
        .unwrap_err()
        .to_string()
        .contains("--lr-head"));
    // `lora-moe` (a default variant) needs specialized experts: known from the
    // flags, so refused before any checkpoint is read.
    let all_generalized = [
        "train",
        "--out",
        "o",
        "--experts",
        "4",
        "--generalized",
        "4",
        "--top-k",
        "0",
    ];
    let Command::Train(t) = parse(&all_generalized) else {
        unreachable!()
    };
    assert!(train_plan(&t)
        .unwrap_err()
        .to_string()
        .contains("variant `lora-moe` needs specialized experts"));
    let Command::Train(t) = parse(&[&all_generalized[..], &["--variant", "gse"]].concat()) else {
        unreachable!()
    };
    assert_eq!(train_plan(&t).unwrap().1.num_specialized, 0);
}
