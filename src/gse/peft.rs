//! PEFT's plain LoRA conventions, shared by every writer of that layout (the LoRA
//! export, `gse extract`, a PiSSA or OLoRA init): the tensor keys, the task type, and
//! `adapter_config.json` (formats/peft-lora.md).

/// PEFT key of a LoRA factor: `base_model.model.P.lora_A.weight`.
pub fn peft_key(module: &str, factor: &str) -> String {
    format!("base_model.model.{module}.{factor}.weight")
}

/// PEFT's task type for a model whose `config.json` has `architectures`, and the
/// `auto_mapping` PEFT's `AutoPeftModel` builds the base model from when there is none:
/// `…ForCausalLM` → `CAUSAL_LM`, `…ForSequenceClassification` → `SEQ_CLS`,
/// `…ForTokenClassification` → `TOKEN_CLS`, `…ForQuestionAnswering` → `QUESTION_ANS`,
/// an encoder-decoder's `…ForConditionalGeneration` → `SEQ_2_SEQ_LM`. Anything else
/// (a bare encoder such as `BertModel`, a vision-language
/// `Qwen3VLForConditionalGeneration`) has no PEFT task type that fits: `task_type` is
/// `null`, so `PeftModel.from_pretrained` builds a plain `PeftModel`, and
/// `auto_mapping` names the architecture for `AutoPeftModel`.
pub fn task_type(
    config: Option<&serde_json::Value>,
) -> (Option<&'static str>, Option<serde_json::Value>) {
    let Some(cfg) = config else {
        return (None, None);
    };
    let arch = cfg
        .get("architectures")
        .and_then(|a| a.as_array())
        .and_then(|a| a.first())
        .and_then(|a| a.as_str());
    let Some(arch) = arch else {
        return (None, None);
    };
    let enc_dec = cfg.get("is_encoder_decoder").and_then(|v| v.as_bool()) == Some(true);
    let t = if arch.ends_with("ForCausalLM") {
        Some("CAUSAL_LM")
    } else if arch.ends_with("ForSequenceClassification") {
        Some("SEQ_CLS")
    } else if arch.ends_with("ForTokenClassification") {
        Some("TOKEN_CLS")
    } else if arch.ends_with("ForQuestionAnswering") {
        Some("QUESTION_ANS")
    } else if enc_dec && arch.ends_with("ForConditionalGeneration") {
        Some("SEQ_2_SEQ_LM")
    } else {
        None
    };
    let auto = t
        .is_none()
        .then(|| serde_json::json!({"base_model_class": arch, "parent_library": "transformers"}));
    (t, auto)
}

/// What a PEFT LoRA `adapter_config.json` says.
pub struct LoraConfig<'a> {
    pub r: usize,
    pub alpha: f64,
    pub target_modules: &'a [&'a str],
    /// Fused expert tensors (PEFT's `ParamWrapper`); the key is left out when empty.
    pub target_parameters: &'a [&'a str],
    pub rank_pattern: &'a serde_json::Map<String, serde_json::Value>,
    pub alpha_pattern: &'a serde_json::Map<String, serde_json::Value>,
    /// `null` when empty.
    pub modules_to_save: &'a [&'a str],
    pub base_model_name: &'a str,
    /// The model's `config.json` (its `architectures` give `task_type`).
    pub model_config: Option<&'a serde_json::Value>,
}

/// The `adapter_config.json` of a plain PEFT LoRA: the one the LoRA export,
/// `gse extract` and a PiSSA or OLoRA init write (`init_lora_weights: true`: the
/// factors are in the file, PEFT computes nothing at load).
pub fn lora_config(c: &LoraConfig) -> serde_json::Value {
    let (r, target_modules, target_parameters, modules_to_save) = (
        c.r,
        c.target_modules,
        c.target_parameters,
        c.modules_to_save,
    );
    let (task, auto_mapping) = task_type(c.model_config);
    // An integral α is written as an integer, as PEFT writes its default.
    let alpha = if c.alpha.fract() == 0.0 && c.alpha.abs() < 1e15 {
        serde_json::json!(c.alpha as i64)
    } else {
        serde_json::json!(c.alpha)
    };
    let (base_model_name, pattern, alpha_pattern) =
        (c.base_model_name, c.rank_pattern, c.alpha_pattern);
    let mut config = serde_json::json!({
        "peft_type": "LORA",
        "task_type": task,
        "auto_mapping": auto_mapping,
        "base_model_name_or_path": base_model_name,
        "revision": null,
        "r": r,
        "lora_alpha": alpha,
        "lora_dropout": 0.0,
        "target_modules": target_modules,
        "bias": "none",
        "fan_in_fan_out": false,
        "use_rslora": false,
        "use_dora": false,
        "init_lora_weights": true,
        "inference_mode": true,
        "modules_to_save": if modules_to_save.is_empty() { serde_json::Value::Null } else { serde_json::json!(modules_to_save) },
        "layers_to_transform": null,
        "layers_pattern": null,
        "rank_pattern": pattern,
        "alpha_pattern": alpha_pattern,
    });
    if !target_parameters.is_empty() {
        config["target_parameters"] = serde_json::json!(target_parameters);
    }
    config
}
