//! What gse reads from any model's `config.json`, whatever its family: the router's
//! default std (`initializer_range`), the language model's hidden size (which sizes an
//! action head), the RMSNorm ε. Multimodal configs keep these in `text_config`, plain
//! language models at the top level; a value that is present but not what it must be
//! is an error naming the key.

use serde_json::Value;

/// `initializer_range` of a config (top level, else `text_config`), any architecture.
/// A value that is present but not a finite number ≥ 0 is an error message naming the
/// field.
pub fn initializer_range(cfg: &Value) -> Result<Option<f64>, String> {
    if !cfg.is_object() {
        return Err("not a JSON object".into());
    }
    let (key, v) = match cfg.get("initializer_range") {
        Some(v) => ("initializer_range", v),
        None => match cfg
            .get("text_config")
            .and_then(|t| t.get("initializer_range"))
        {
            Some(v) => ("text_config.initializer_range", v),
            None => return Ok(None),
        },
    };
    match v.as_f64() {
        Some(x) if (0.0..=1e3).contains(&x) => Ok(Some(x)),
        _ => Err(format!(
            "`{key}` is {v}, not a standard deviation (a finite number from 0 to 1000)"
        )),
    }
}

/// The language model's hidden size: `text_config.hidden_size`, else a top-level
/// `hidden_size` (single-tower models); `Err` names the keys when neither is a
/// positive integer.
pub fn hidden_size(cfg: &Value) -> Result<usize, String> {
    cfg.get("text_config")
        .and_then(|t| t.get("hidden_size"))
        .or_else(|| cfg.get("hidden_size"))
        .and_then(Value::as_u64)
        .filter(|&h| h > 0)
        .map(|h| h as usize)
        .ok_or_else(|| {
            "`text_config.hidden_size` (or `hidden_size`) is missing or not a positive integer"
                .into()
        })
}

/// The RMSNorm ε of the language model: `text_config.rms_norm_eps`, else a top-level
/// `rms_norm_eps`, else `None`.
pub fn rms_norm_eps(cfg: &Value) -> Option<f64> {
    cfg.get("text_config")
        .and_then(|t| t.get("rms_norm_eps"))
        .or_else(|| cfg.get("rms_norm_eps"))
        .and_then(Value::as_f64)
}
