//! The report of `gse verify` (formats/verify-json.md): failures by [`Check`], per
//! target numbers, the reference convention's gap.

use serde::Serialize;

/// The checks of `gse verify`, named as in formats/verify-json.md (the `check` field
/// of a failure).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize)]
#[serde(rename_all = "kebab-case")]
pub enum Check {
    Config,
    Missing,
    Extra,
    Shape,
    Dtype,
    Layout,
    Untouched,
    NonWeightFile,
    ParamCount,
    Finite,
    SingularValues,
    SvdCertificate,
    FactorNorm,
    ScaleRule,
    Rounding,
    Invariant,
    ReferenceGap,
    RoutingStats,
}

impl Check {
    /// Every check, in the order of formats/verify-json.md.
    pub const ALL: [Check; 18] = [
        Check::Config,
        Check::Missing,
        Check::Extra,
        Check::Shape,
        Check::Dtype,
        Check::Layout,
        Check::Untouched,
        Check::NonWeightFile,
        Check::ParamCount,
        Check::Finite,
        Check::SingularValues,
        Check::SvdCertificate,
        Check::FactorNorm,
        Check::ScaleRule,
        Check::Rounding,
        Check::Invariant,
        Check::ReferenceGap,
        Check::RoutingStats,
    ];

    /// The name in the report.
    pub fn name(self) -> &'static str {
        match self {
            Check::Config => "config",
            Check::Missing => "missing",
            Check::Extra => "extra",
            Check::Shape => "shape",
            Check::Dtype => "dtype",
            Check::Layout => "layout",
            Check::Untouched => "untouched",
            Check::NonWeightFile => "non-weight-file",
            Check::ParamCount => "param-count",
            Check::Finite => "finite",
            Check::SingularValues => "singular-values",
            Check::SvdCertificate => "svd-certificate",
            Check::FactorNorm => "factor-norm",
            Check::ScaleRule => "scale-rule",
            Check::Rounding => "rounding",
            Check::Invariant => "invariant",
            Check::ReferenceGap => "reference-gap",
            Check::RoutingStats => "routing-stats",
        }
    }
}

impl std::fmt::Display for Check {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

/// One check that did not hold.
#[derive(Clone, Debug, Serialize)]
pub struct Failure {
    /// Which check failed.
    pub check: Check,
    /// The tensor (or file) at fault.
    pub tensor: String,
    /// The file holding it.
    pub file: String,
    /// Module path of the target it belongs to, if any.
    pub target: Option<String>,
    pub message: String,
}

/// `W̃0 − (W0 − W_res)`: the one rounding init cannot avoid, and its bound.
#[derive(Clone, Debug, Default, Serialize)]
pub struct Storage {
    pub max_abs: f64,
    /// `‖·‖_F / ‖W0‖_F`.
    pub rel_fro: f64,
    /// Largest per-element bound `½ulp(W̃0)`.
    pub bound_max_abs: f64,
    /// `‖½ulp(W̃0)‖_F / ‖W0‖_F`.
    pub bound_rel_fro: f64,
    /// Largest `|error| / bound` over the elements (≤ 1 when the bound holds).
    pub worst_ratio: f64,
    /// Elements over their bound.
    pub violations: u64,
    /// Elements of `W̃0` more than one ulp from `round(W0 − W_res)`.
    pub rounding_mismatches: u64,
}

/// The SVD certificate of one target.
#[derive(Clone, Debug, Default, Serialize)]
pub struct Certificate {
    pub max_residual: f64,
    pub bound: f64,
}

/// The convention's expected gap `W0 − E[W_eq]` of one target.
#[derive(Clone, Debug, Default, Serialize)]
pub struct Gap {
    pub fro: f64,
    pub rel_fro: f64,
    pub max_abs: f64,
}

/// What verify found for one target.
#[derive(Clone, Debug, Default, Serialize)]
pub struct TargetCheck {
    pub module: String,
    pub kind: String,
    pub shape: [usize; 2],
    /// Dtype of `W̃0` in `DIR/base`.
    pub base_dtype: String,
    pub ok: bool,
    /// `max |E[W_eq] − W0|` (at init).
    pub max_abs_error: Option<f64>,
    /// `‖E[W_eq] − W0‖_F / ‖W0‖_F` (at init).
    pub rel_fro_error: Option<f64>,
    pub storage: Option<Storage>,
    pub certificate: Option<Certificate>,
    pub gap: Option<Gap>,
}

/// The parameter count of the adapter's tensors against `gse budget`'s.
#[derive(Clone, Debug, Default, Serialize)]
pub struct Params {
    /// Elements of every factor and router tensor of the adapter.
    pub counted: u64,
    /// `Budget::gse_params` for the adapter's targets and layout.
    pub budget: Option<u64>,
    pub equal: bool,
}

#[derive(Clone, Debug, Default, Serialize)]
pub struct Untouched {
    /// Non-target tensors of the base model.
    pub tensors: usize,
    /// Of those, byte-identical in `DIR/base`.
    pub identical: usize,
}

/// The reference convention's gap per target kind.
#[derive(Clone, Debug, Default, Serialize)]
pub struct KindGap {
    pub kind: String,
    pub targets: usize,
    /// `sqrt(Σ‖gap‖²_F / Σ‖W0‖²_F)` over the kind's targets.
    pub rel_fro: f64,
    pub max_rel_fro: f64,
    pub max_abs: f64,
}

#[derive(Clone, Debug, Default, Serialize)]
pub struct ReferenceGap {
    pub formula: String,
    pub rho: f64,
    pub by_kind: Vec<KindGap>,
    pub max_rel_fro: f64,
}

/// The whole report (formats/verify-json.md).
#[derive(Clone, Debug, Default, Serialize)]
pub struct Report {
    pub schema: u32,
    pub ok: bool,
    pub dir: String,
    pub base_model: String,
    pub convention: String,
    pub init: String,
    pub at_init: bool,
    pub strict: bool,
    /// Targets of `adapter_config.json`.
    pub targets: usize,
    /// Tensors of the base model.
    pub tensors: usize,
    pub failures: Vec<Failure>,
    pub warnings: Vec<String>,
    pub max_rel_error: Option<f64>,
    pub max_abs_error: Option<f64>,
    pub worst_target: Option<String>,
    pub max_storage_ratio: Option<f64>,
    pub max_svd_residual: Option<f64>,
    pub svd_residual_bound: Option<f64>,
    pub params: Params,
    pub untouched: Untouched,
    pub reference_gap: Option<ReferenceGap>,
    pub per_target: Vec<TargetCheck>,
    pub bytes_read: u64,
    pub seconds: f64,
    pub read_mb_per_s: f64,
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The check names are exactly the rows of the table in formats/verify-json.md.
    #[test]
    fn check_names_match_the_format_spec() {
        let spec = include_str!("../../formats/verify-json.md");
        let mut documented: Vec<String> = spec
            .lines()
            .filter(|l| l.starts_with("| `") && !l.starts_with("| `check` |"))
            .take_while(|l| !l.starts_with("| `ok`"))
            .flat_map(|l| {
                let first = l.split('|').nth(1).unwrap_or("");
                first
                    .split('/')
                    .map(|c| c.trim().trim_matches('`').to_string())
                    .collect::<Vec<_>>()
            })
            .collect();
        documented.sort();
        let mut ours: Vec<String> = Check::ALL.iter().map(|c| c.name().to_string()).collect();
        ours.sort();
        assert_eq!(ours, documented);
        for c in Check::ALL {
            assert_eq!(serde_json::to_value(c).unwrap(), c.name());
        }
    }
}
