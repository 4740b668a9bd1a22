//! The DINOv2 encoder against `transformers` (the fixture `scripts/dino-fixture.py` wrote:
//! small random DINOv2 and DINOv2-with-registers models in the Hugging Face layout, an image
//! and their patch features), and the loader against every full-size layout.
#![allow(clippy::unwrap_used)]

use std::path::{Path, PathBuf};

use candle_core::{Device, Tensor};
use modar_core::dino::{Dinov2, check_layout};

fn fixture(rel: &str) -> PathBuf {
    Path::new(env!("MODAR_ROOT")).join("tests/fixtures/dino").join(rel)
}

fn read_tensor(file: &Path, name: &str) -> Tensor {
    let mut all = candle_core::safetensors::load(file, &Device::Cpu).unwrap();
    all.remove(name).unwrap_or_else(|| panic!("{} has no `{name}`", file.display()))
}

/// The fixture image `[H, W, 3]` bytes.
fn image() -> (Vec<u8>, usize, usize) {
    let t = read_tensor(&fixture("image.safetensors"), "image");
    let (h, w, _) = t.dims3().unwrap();
    (t.flatten_all().unwrap().to_vec1::<u8>().unwrap(), h, w)
}

fn max_diff(a: &[f32], b: &[f32]) -> f32 {
    assert_eq!(a.len(), b.len());
    a.iter().zip(b).map(|(x, y)| (x - y).abs()).fold(0.0, f32::max)
}

#[test]
fn patch_features_match_transformers_with_and_without_registers() {
    let (rgb, h, w) = image();
    for (variant, registers, antialias) in [("small", 0, false), ("small-reg4", 4, true)] {
        let enc = Dinov2::load(&fixture(&format!("{variant}/model.safetensors")), &Device::Cpu).unwrap();
        let cfg = enc.config();
        assert_eq!((cfg.hidden, cfg.layers, cfg.heads, cfg.patch, cfg.pos_grid), (32, 2, 4, 14, 37));
        assert_eq!((cfg.registers, cfg.antialias_positions), (registers, antialias));
        let expected = read_tensor(&fixture(&format!("{variant}/expected.safetensors")), "features");
        assert_eq!(expected.dims(), &[32, 12, 16]);
        let expected = expected.flatten_all().unwrap().to_vec1::<f32>().unwrap();
        let got = enc.encode_rgb(&[&rgb, &rgb], h, w, [12, 16]).unwrap();
        assert_eq!(got.len(), 2);
        let d = max_diff(&got[0], &expected);
        println!("{variant}: max |candle - transformers| = {d:.2e}");
        assert!(d < 1e-4, "{variant}: max difference {d}");
        // The batch does not mix frames.
        assert_eq!(got[0], got[1]);
    }
}

#[test]
fn the_parity_test_would_catch_a_wrong_interpolation_or_a_missing_register() {
    // The register variant's weights with a config.json that does not name the model type
    // still antialias (the registers say which model it is); forcing the plain variant's interpolation on the
    // same weights moves the output well past the tolerance.
    let dir = std::env::temp_dir().join(format!("modar-dino-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let weights = dir.join("model.safetensors");
    std::fs::copy(fixture("small-reg4/model.safetensors"), &weights).unwrap();
    std::fs::write(dir.join("config.json"), r#"{"num_attention_heads": 4}"#).unwrap();
    let (rgb, h, w) = image();
    let expected = read_tensor(&fixture("small-reg4/expected.safetensors"), "features");
    let expected = expected.flatten_all().unwrap().to_vec1::<f32>().unwrap();
    let enc = Dinov2::load(&weights, &Device::Cpu).unwrap();
    assert!(enc.config().antialias_positions);
    assert!(max_diff(&enc.encode_rgb(&[&rgb], h, w, [12, 16]).unwrap()[0], &expected) < 1e-4);
    // With a config that says "plain DINOv2", the positions are resampled without antialiasing.
    std::fs::write(dir.join("config.json"), r#"{"model_type": "dinov2", "num_attention_heads": 4}"#).unwrap();
    let plain = Dinov2::load(&weights, &Device::Cpu).unwrap();
    let d = max_diff(&plain.encode_rgb(&[&rgb], h, w, [12, 16]).unwrap()[0], &expected);
    assert!(d > 1e-2, "interpolation changes the output by only {d}");
    // Wrong head count (no config: hidden / 64 = 1 head) changes attention.
    std::fs::remove_file(dir.join("config.json")).unwrap();
    std::fs::copy(fixture("small/model.safetensors"), &weights).unwrap();
    let one_head = Dinov2::load(&weights, &Device::Cpu).unwrap();
    assert_eq!(one_head.config().heads, 1);
    let expected = read_tensor(&fixture("small/expected.safetensors"), "features");
    let expected = expected.flatten_all().unwrap().to_vec1::<f32>().unwrap();
    let d = max_diff(&one_head.encode_rgb(&[&rgb], h, w, [12, 16]).unwrap()[0], &expected);
    assert!(d > 1e-2, "the head count changes the output by only {d}");
}

#[test]
fn every_full_size_layout_is_accepted_and_broken_ones_are_named() {
    let text = std::fs::read_to_string(fixture("layouts.json")).unwrap();
    let layouts: serde_json::Value = serde_json::from_str(&text).unwrap();
    let want = [("vits14", 384, 6, 0), ("vits14-reg4", 384, 6, 4), ("vitb14", 768, 12, 0), ("vitb14-reg4", 768, 12, 4)];
    for (name, hidden, heads, registers) in want {
        let l = &layouts[name];
        let tensors: Vec<(String, Vec<usize>)> = l["tensors"]
            .as_object()
            .unwrap()
            .iter()
            .map(|(k, v)| (k.clone(), v.as_array().unwrap().iter().map(|d| d.as_u64().unwrap() as usize).collect()))
            .collect();
        // With its config.json and without (heads inferred as hidden / 64).
        for config in [Some(&l["config"]), None] {
            let (cfg, names) = check_layout(&tensors, config).unwrap_or_else(|e| panic!("{name}: {e}"));
            assert_eq!((cfg.hidden, cfg.layers, cfg.heads, cfg.registers), (hidden, 12, heads, registers), "{name}");
            assert_eq!((cfg.patch, cfg.pos_grid, cfg.mlp_hidden), (14, 37, 4 * hidden));
            assert_eq!(cfg.antialias_positions, registers > 0);
            // Every tensor but the pre-training mask token is used.
            assert_eq!(names.len(), tensors.len() - 1, "{name}");
        }
        // transformers 5's module names and a classification checkpoint's prefix load too.
        let renamed: Vec<(String, Vec<usize>)> = tensors
            .iter()
            .map(|(k, s)| {
                let k = k
                    .replace("attention.attention.query", "attention.q_proj")
                    .replace("attention.output.dense", "attention.o_proj");
                (format!("dinov2.{k}"), s.clone())
            })
            .chain([("classifier.weight".to_string(), vec![1000, 2 * hidden])])
            .collect();
        assert_eq!(check_layout(&renamed, None).unwrap().0.hidden, hidden);
        // Broken files say what is wrong.
        let mut missing = tensors.clone();
        missing.retain(|(k, _)| k != "encoder.layer.7.mlp.fc2.weight");
        let e = check_layout(&missing, None).unwrap_err();
        assert!(e.contains("missing") && e.contains("`encoder.layer.7.mlp.fc2.weight`"), "{e}");
        let mut wrong = tensors.clone();
        wrong.iter_mut().find(|(k, _)| k == "encoder.layer.3.norm1.weight").unwrap().1 = vec![hidden + 1];
        let e = check_layout(&wrong, None).unwrap_err();
        assert!(e.contains("encoder.layer.3.norm1.weight") && e.contains("shape"), "{e}");
        let mut extra = tensors.clone();
        extra.push(("decoder.head.weight".into(), vec![3]));
        assert!(check_layout(&extra, None).unwrap_err().contains("`decoder.head.weight`"));
        // a layer numbered far past the others (found by fuzzing: it made the check expect
        // that many layers) names the first missing one
        let mut far = tensors.clone();
        far.push(("encoder.layer.99999999999.norm1.weight".into(), vec![hidden]));
        let e = check_layout(&far, None).unwrap_err();
        assert!(e.contains("`encoder.layer.12`") && e.contains("99999999999"), "{e}");
    }
}

#[test]
fn files_that_are_not_dinov2_weights_get_a_clear_error() {
    let missing = Path::new("/nonexistent/model.safetensors");
    let e = Dinov2::load(missing, &Device::Cpu).unwrap_err().to_string();
    assert!(e.contains("/nonexistent/model.safetensors") && e.contains("facebook/dinov2-small"), "{e}");
    let dir = std::env::temp_dir().join(format!("modar-dino-bad-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let junk = dir.join("model.safetensors");
    std::fs::write(&junk, b"definitely not safetensors").unwrap();
    let e = Dinov2::load(&junk, &Device::Cpu).unwrap_err().to_string();
    assert!(e.contains("not a safetensors file") && e.contains(&junk.display().to_string()), "{e}");
    // A modar checkpoint is a safetensors file but not a DINOv2.
    let t = Tensor::zeros(3, candle_core::DType::F32, &Device::Cpu).unwrap();
    candle_core::safetensors::save(&std::collections::HashMap::from([("weights/x".to_string(), t)]), &junk).unwrap();
    let e = Dinov2::load(&junk, &Device::Cpu).unwrap_err().to_string();
    assert!(e.contains("not a DINOv2 checkpoint") && e.contains("weights/x"), "{e}");
    // Wrong input sizes are refused.
    let enc = Dinov2::load(&fixture("small/model.safetensors"), &Device::Cpu).unwrap();
    let x = Tensor::zeros((1, 3, 20, 28), candle_core::DType::F32, &Device::Cpu).unwrap();
    assert!(enc.features(&x).unwrap_err().to_string().contains("multiples of 14"));
    assert!(enc.encode_rgb(&[&[0u8; 10]], 168, 224, [12, 16]).is_err());
}
