//! The Hugging Face DINOv2 checkpoint layout: which tensor names mean what, the
//! architecture they imply, and the check that a file holds exactly one DINOv2.
//!
//! Names are accepted as the hub publishes them (`encoder.layer.N.attention.attention.query`,
//! `attention.output.dense`) and as `transformers` 5 names its modules (`attention.q_proj`,
//! `attention.o_proj`), optionally under a `dinov2.` prefix (classification checkpoints,
//! whose `classifier.*` head is ignored, as is the pre-training `mask_token`).

use std::collections::{BTreeMap, BTreeSet, HashMap};

use serde::Serialize;

/// The architecture a checkpoint holds.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct DinoConfig {
    /// Hidden size = feature channels (ViT-S 384, ViT-B 768).
    pub hidden: usize,
    pub layers: usize,
    pub heads: usize,
    pub mlp_hidden: usize,
    pub patch: usize,
    /// Register tokens (0 for plain DINOv2, 4 for the `-with-registers` checkpoints).
    pub registers: usize,
    /// Side of the square grid the positional embeddings were trained on (37 at 518 px).
    pub pos_grid: usize,
    pub layer_norm_eps: f64,
    /// Resample positions with antialiasing (`transformers`' register variant does).
    pub antialias_positions: bool,
}

impl DinoConfig {
    /// E.g. "ViT-S/14 (384 channels, 12 layers, 6 heads), 4 registers".
    pub fn describe(&self) -> String {
        let size = match self.hidden {
            384 => "ViT-S",
            768 => "ViT-B",
            1024 => "ViT-L",
            1536 => "ViT-g",
            _ => "ViT",
        };
        format!(
            "{size}/{} ({} channels, {} layers, {} heads){}",
            self.patch,
            self.hidden,
            self.layers,
            self.heads,
            if self.registers > 0 { format!(", {} registers", self.registers) } else { String::new() }
        )
    }
}

/// The logical key of a checkpoint tensor name (`None`: ignored), or an error for a name
/// that does not belong to a DINOv2.
fn logical(name: &str) -> Result<Option<String>, ()> {
    let n = name.strip_prefix("dinov2.").unwrap_or(name);
    if n.starts_with("classifier.") || n == "embeddings.mask_token" {
        return Ok(None);
    }
    let fixed = match n {
        "embeddings.patch_embeddings.projection.weight" => Some("patch.weight"),
        "embeddings.patch_embeddings.projection.bias" => Some("patch.bias"),
        "embeddings.cls_token" => Some("cls"),
        "embeddings.register_tokens" => Some("registers"),
        "embeddings.position_embeddings" => Some("pos"),
        "layernorm.weight" => Some("norm.weight"),
        "layernorm.bias" => Some("norm.bias"),
        _ => None,
    };
    if let Some(k) = fixed {
        return Ok(Some(k.to_string()));
    }
    let rest = n.strip_prefix("encoder.layer.").ok_or(())?;
    let (i, part) = rest.split_once('.').ok_or(())?;
    let i: usize = i.parse().map_err(|_| ())?;
    let (module, param) = part.rsplit_once('.').ok_or(())?;
    let key = match (module, param) {
        ("attention.attention.query" | "attention.q_proj", p @ ("weight" | "bias")) => format!("q.{p}"),
        ("attention.attention.key" | "attention.k_proj", p @ ("weight" | "bias")) => format!("k.{p}"),
        ("attention.attention.value" | "attention.v_proj", p @ ("weight" | "bias")) => format!("v.{p}"),
        ("attention.output.dense" | "attention.o_proj", p @ ("weight" | "bias")) => format!("o.{p}"),
        ("layer_scale1", "lambda1") => "scale1".into(),
        ("layer_scale2", "lambda1") => "scale2".into(),
        (m @ ("norm1" | "norm2" | "mlp.fc1" | "mlp.fc2"), p @ ("weight" | "bias")) => {
            format!("{}.{p}", m.trim_start_matches("mlp."))
        }
        _ => return Err(()),
    };
    Ok(Some(format!("layer.{i}.{key}")))
}

/// The hub's name for a logical key (for messages about missing tensors).
fn hub_name(key: &str) -> String {
    let fixed = match key {
        "patch.weight" => "embeddings.patch_embeddings.projection.weight",
        "patch.bias" => "embeddings.patch_embeddings.projection.bias",
        "cls" => "embeddings.cls_token",
        "registers" => "embeddings.register_tokens",
        "pos" => "embeddings.position_embeddings",
        "norm.weight" => "layernorm.weight",
        "norm.bias" => "layernorm.bias",
        _ => "",
    };
    if !fixed.is_empty() {
        return fixed.into();
    }
    let Some((i, part)) = key.strip_prefix("layer.").and_then(|r| r.split_once('.')) else {
        return key.into();
    };
    let part = match part.split_once('.') {
        Some(("q", p)) => format!("attention.attention.query.{p}"),
        Some(("k", p)) => format!("attention.attention.key.{p}"),
        Some(("v", p)) => format!("attention.attention.value.{p}"),
        Some(("o", p)) => format!("attention.output.dense.{p}"),
        Some((m @ ("fc1" | "fc2"), p)) => format!("mlp.{m}.{p}"),
        Some((m, p)) => format!("{m}.{p}"),
        None => format!("layer_{part}.lambda1"),
    };
    format!("encoder.layer.{i}.{part}")
}

/// Checks that `tensors` (name, shape) are one DINOv2 in the Hugging Face layout and infers
/// its architecture (`config`: the `config.json` beside the weights, when there). Returns
/// the architecture and each logical key's tensor name; the error says what is missing,
/// extra or misshapen.
pub fn check_layout(
    tensors: &[(String, Vec<usize>)],
    config: Option<&serde_json::Value>,
) -> Result<(DinoConfig, HashMap<String, String>), String> {
    let mut by_key: BTreeMap<String, (String, Vec<usize>)> = BTreeMap::new();
    let mut unknown = Vec::new();
    for (name, shape) in tensors {
        match logical(name) {
            Ok(Some(key)) => {
                if let Some((other, _)) = by_key.insert(key.clone(), (name.clone(), shape.clone())) {
                    return Err(format!("tensors `{other}` and `{name}` are the same weight"));
                }
            }
            Ok(None) => {}
            Err(()) => unknown.push(name.as_str()),
        }
    }
    if !unknown.is_empty() {
        let swiglu = unknown.iter().any(|n| n.contains("weights_in") || n.contains("gate_proj"));
        let shown: Vec<_> = unknown.iter().take(4).map(|n| format!("`{n}`")).collect();
        return Err(format!(
            "not a DINOv2 checkpoint in the Hugging Face layout: {} unexpected tensors ({}{}){}",
            unknown.len(),
            shown.join(", "),
            if unknown.len() > 4 { ", ..." } else { "" },
            if swiglu { "; SwiGLU MLPs (ViT-g/14) are not supported" } else { "" }
        ));
    }
    let shape = |key: &str| by_key.get(key).map(|(_, s)| s.as_slice());
    let cls = shape("cls").ok_or("no `embeddings.cls_token`: not a DINOv2 checkpoint")?;
    let hidden = match cls {
        [1, 1, c] => *c,
        s => return Err(format!("`embeddings.cls_token` has shape {s:?}, expected [1, 1, C]")),
    };
    let patch = match shape("patch.weight") {
        Some([c, 3, p, q]) if *c == hidden && p == q => *p,
        Some(s) => return Err(format!("the patch embedding has shape {s:?}, expected [{hidden}, 3, P, P]")),
        None => return Err("no `embeddings.patch_embeddings.projection.weight`".into()),
    };
    let indices: BTreeSet<usize> =
        by_key.keys().filter_map(|k| k.strip_prefix("layer.")?.split('.').next()?.parse::<usize>().ok()).collect();
    let highest = *indices.last().ok_or("no `encoder.layer.*` tensors")?;
    // the layers are numbered 0.. without a gap (a name with a huge index is an error here,
    // not a loop over that many expected layers)
    if let Some(gap) = (0..=highest).find(|i| !indices.contains(i)) {
        return Err(format!("no tensors for `encoder.layer.{gap}` although `encoder.layer.{highest}` has some"));
    }
    let layers = highest + 1;
    let mlp_hidden = match shape("layer.0.fc1.weight") {
        Some([m, c]) if *c == hidden => *m,
        Some(s) => return Err(format!("`encoder.layer.0.mlp.fc1.weight` has shape {s:?}, expected [M, {hidden}]")),
        None => return Err("no `encoder.layer.0.mlp.fc1.weight`".into()),
    };
    let registers = match shape("registers") {
        Some([1, r, c]) if *c == hidden => *r,
        Some(s) => return Err(format!("`embeddings.register_tokens` has shape {s:?}, expected [1, R, {hidden}]")),
        None => 0,
    };
    let pos_grid = match shape("pos") {
        Some([1, n, c]) if *c == hidden && *n > 1 => {
            let g = ((n - 1) as f64).sqrt().round() as usize;
            if g * g != n - 1 {
                return Err(format!("`embeddings.position_embeddings` has {n} positions, not 1 + a square grid"));
            }
            g
        }
        Some(s) => {
            return Err(format!("`embeddings.position_embeddings` has shape {s:?}, expected [1, 1 + G^2, {hidden}]"));
        }
        None => return Err("no `embeddings.position_embeddings`".into()),
    };
    let cfg_usize = |k: &str| config.and_then(|c| c.get(k)).and_then(serde_json::Value::as_u64).map(|v| v as usize);
    let cfg_str = |k: &str| config.and_then(|c| c.get(k)).and_then(serde_json::Value::as_str);
    if let Some(act) = cfg_str("hidden_act")
        && act != "gelu"
    {
        return Err(format!("config.json: hidden_act `{act}` (this encoder implements `gelu`)"));
    }
    if config.and_then(|c| c.get("use_swiglu_ffn")).and_then(serde_json::Value::as_bool) == Some(true) {
        return Err("config.json: use_swiglu_ffn (ViT-g/14) is not supported".into());
    }
    let heads = cfg_usize("num_attention_heads").unwrap_or(hidden / 64).max(1);
    if hidden % heads != 0 {
        return Err(format!("{hidden} channels do not split into {heads} heads"));
    }
    let layer_norm_eps =
        config.and_then(|c| c.get("layer_norm_eps")).and_then(serde_json::Value::as_f64).unwrap_or(1e-6);
    let antialias_positions = match cfg_str("model_type") {
        Some(t) => t == "dinov2_with_registers",
        None => registers > 0,
    };
    let cfg = DinoConfig {
        hidden,
        layers,
        heads,
        mlp_hidden,
        patch,
        registers,
        pos_grid,
        layer_norm_eps,
        antialias_positions,
    };

    // Every expected tensor with its exact shape; nothing left over.
    let mut expected: Vec<(String, Vec<usize>)> = vec![
        ("patch.weight".into(), vec![hidden, 3, patch, patch]),
        ("patch.bias".into(), vec![hidden]),
        ("cls".into(), vec![1, 1, hidden]),
        ("pos".into(), vec![1, 1 + pos_grid * pos_grid, hidden]),
        ("norm.weight".into(), vec![hidden]),
        ("norm.bias".into(), vec![hidden]),
    ];
    if registers > 0 {
        expected.push(("registers".into(), vec![1, registers, hidden]));
    }
    for i in 0..layers {
        for (k, s) in [
            ("q.weight", vec![hidden, hidden]),
            ("q.bias", vec![hidden]),
            ("k.weight", vec![hidden, hidden]),
            ("k.bias", vec![hidden]),
            ("v.weight", vec![hidden, hidden]),
            ("v.bias", vec![hidden]),
            ("o.weight", vec![hidden, hidden]),
            ("o.bias", vec![hidden]),
            ("scale1", vec![hidden]),
            ("scale2", vec![hidden]),
            ("norm1.weight", vec![hidden]),
            ("norm1.bias", vec![hidden]),
            ("norm2.weight", vec![hidden]),
            ("norm2.bias", vec![hidden]),
            ("fc1.weight", vec![mlp_hidden, hidden]),
            ("fc1.bias", vec![mlp_hidden]),
            ("fc2.weight", vec![hidden, mlp_hidden]),
            ("fc2.bias", vec![hidden]),
        ] {
            expected.push((format!("layer.{i}.{k}"), s));
        }
    }
    let mut names = HashMap::new();
    let mut missing = Vec::new();
    for (key, want) in &expected {
        match by_key.remove(key) {
            Some((name, got)) if &got == want => {
                names.insert(key.clone(), name);
            }
            Some((name, got)) => return Err(format!("`{name}` has shape {got:?}, expected {want:?}")),
            None => missing.push(key.clone()),
        }
    }
    if !missing.is_empty() {
        return Err(format!(
            "incomplete DINOv2 checkpoint ({}): {} tensors missing, e.g. {}",
            cfg.describe(),
            missing.len(),
            missing.iter().take(3).map(|k| format!("`{}`", hub_name(k))).collect::<Vec<_>>().join(", ")
        ));
    }
    if let Some((_, (name, _))) = by_key.into_iter().next() {
        return Err(format!("`{name}` does not belong to a {}-layer DINOv2", cfg.layers));
    }
    Ok((cfg, names))
}
