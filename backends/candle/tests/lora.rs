//! PEFT LoRA adapters merged end to end, on the tiny random LLaVA text model (llama architecture, every
//! weight F32, so the merged model computes exactly what the arithmetic says). The adapters are written
//! here, seeded:
//! - a zero adapter (B = 0, A random, on attention, MLP and output layers) changes no logit;
//! - a probe adapter (rank 64 on the output head, A = identity, B = 1 at row `PROBE + j`, column `j`)
//!   raises the logit of token `PROBE + j` by `h_j`, the final-norm hidden state, and leaves every other
//!   logit as it was: it reads `h` off the model;
//! - a hand-made rank-1 adapter (`a`, `b` random, `alpha = 3`) then changes logit `t` by
//!   `3 · b_t · (a · h)`, computed here from `h`, for every token of the vocabulary.
//!
//! Both with the model's own `output.weight` and with a copy of the model whose output head is tied to the
//! token embedding (no `output.weight`; the merge then starts from the embedding).

mod common;

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use ambres_candle::CandleBuilder;
use ambres_core::Error;
use ambres_core::model::{Message, TokenModel, TokenSession};
use ambres_test_support::require_fixture;
use candle_core::{Device, Tensor};

const TINY_TEXT: &str = "models/tiny-llava/tiny-llava-text.gguf";
/// The tiny model's hidden size.
const HIDDEN: usize = 64;
/// The first of the 64 token ids whose logits the probe adapter moves.
const PROBE: usize = 1000;

/// A small seeded generator (xorshift64*), values in [-1, 1).
struct Seeded(u64);

impl Seeded {
    fn next(&mut self) -> f32 {
        self.0 ^= self.0 >> 12;
        self.0 ^= self.0 << 25;
        self.0 ^= self.0 >> 27;
        let bits = self.0.wrapping_mul(0x2545_f491_4f6c_dd1d) >> 40;
        (bits as f32 / (1u64 << 24) as f32) * 2.0 - 1.0
    }

    fn vec(&mut self, n: usize) -> Vec<f32> {
        (0..n).map(|_| self.next()).collect()
    }
}

fn matrix(values: Vec<f32>, rows: usize, cols: usize) -> Tensor {
    Tensor::from_vec(values, (rows, cols), &Device::Cpu).unwrap()
}

/// Writes a PEFT adapter folder: `adapter_config.json` and `adapter_model.safetensors` with one
/// `lora_A` / `lora_B` pair per module.
fn write_adapter(dir: &Path, r: usize, alpha: f32, modules: &[(&str, Tensor, Tensor)]) -> PathBuf {
    std::fs::create_dir_all(dir).unwrap();
    let targets: Vec<&str> = modules
        .iter()
        .map(|(m, _, _)| m.rsplit('.').next().unwrap())
        .collect();
    let config = serde_json::json!({
        "peft_type": "LORA",
        "r": r,
        "lora_alpha": alpha,
        "target_modules": targets,
        "bias": "none",
    });
    std::fs::write(dir.join("adapter_config.json"), config.to_string()).unwrap();
    let mut tensors = HashMap::new();
    for (module, a, b) in modules {
        tensors.insert(
            format!("base_model.model.{module}.lora_A.weight"),
            a.clone(),
        );
        tensors.insert(
            format!("base_model.model.{module}.lora_B.weight"),
            b.clone(),
        );
    }
    candle_core::safetensors::save(&tensors, dir.join("adapter_model.safetensors")).unwrap();
    dir.to_path_buf()
}

/// A copy of `model` without `output.weight`: its output head is the token embedding.
fn tied_copy(model: &Path, dir: &Path) -> PathBuf {
    let path = dir.join("tiny-tied.gguf");
    common::rewrite_gguf(model, &path, &|name, t| {
        (name != "output.weight").then_some(t)
    });
    path
}

fn logits(model: &Path, lora: Option<&Path>) -> Vec<f32> {
    let mut builder = CandleBuilder::new(model);
    if let Some(dir) = lora {
        builder = builder.with_lora(dir);
    }
    let model = builder.build().expect("the model loads");
    let mut session = model
        .start(&[Message::user("Put the block in the bowl.")])
        .expect("the prompt evaluates");
    session.logits().unwrap().to_vec()
}

fn difference(a: &[f32], b: &[f32]) -> Vec<f32> {
    assert_eq!(a.len(), b.len());
    a.iter().zip(b).map(|(x, y)| x - y).collect()
}

/// The checks of the module docs on `model`, with adapters written under `dir`.
fn check_merges(model: &Path, dir: &Path) {
    let base = logits(model, None);
    let vocab = base.len();
    let mut rng = Seeded(0x5eed_1234_abcd_0042);

    // Zero adapter: random A, B = 0, on every kind of layer the merge maps.
    let zero_modules: Vec<(&str, Tensor, Tensor)> = [
        ("model.layers.0.self_attn.q_proj", HIDDEN),
        ("model.layers.0.self_attn.k_proj", HIDDEN),
        ("model.layers.1.self_attn.v_proj", HIDDEN),
        ("model.layers.1.self_attn.o_proj", HIDDEN),
        ("model.layers.0.mlp.up_proj", 128),
        ("model.layers.1.mlp.down_proj", HIDDEN),
        ("lm_head", vocab),
    ]
    .into_iter()
    .map(|(module, out)| {
        let inputs = if module.ends_with("down_proj") {
            128
        } else {
            HIDDEN
        };
        (
            module,
            matrix(rng.vec(2 * inputs), 2, inputs),
            matrix(vec![0.0; out * 2], out, 2),
        )
    })
    .collect();
    let zero = write_adapter(&dir.join("zero"), 2, 16.0, &zero_modules);
    assert_eq!(
        logits(model, Some(&zero)),
        base,
        "a zero adapter changes nothing"
    );

    // Probe: A = identity (64 × 64), B[PROBE + j][j] = 1, alpha = r: logit PROBE + j rises by h_j.
    let mut identity = vec![0.0; HIDDEN * HIDDEN];
    let mut rows = vec![0.0; vocab * HIDDEN];
    for j in 0..HIDDEN {
        identity[j * HIDDEN + j] = 1.0;
        rows[(PROBE + j) * HIDDEN + j] = 1.0;
    }
    let probe = write_adapter(
        &dir.join("probe"),
        HIDDEN,
        HIDDEN as f32,
        &[(
            "lm_head",
            matrix(identity, HIDDEN, HIDDEN),
            matrix(rows, vocab, HIDDEN),
        )],
    );
    let moved = difference(&logits(model, Some(&probe)), &base);
    let h: Vec<f32> = moved[PROBE..PROBE + HIDDEN].to_vec();
    let elsewhere = moved
        .iter()
        .enumerate()
        .filter(|(i, _)| !(PROBE..PROBE + HIDDEN).contains(i))
        .map(|(_, d)| d.abs())
        .fold(0.0f32, f32::max);
    assert!(
        elsewhere < 1e-5,
        "the probe moves only its 64 logits ({elsewhere} elsewhere)"
    );
    let norm = h.iter().map(|x| x * x).sum::<f32>().sqrt();
    assert!(
        norm > 1.0,
        "the final-norm hidden state is not small (|h| = {norm})"
    );

    // Hand-made rank 1: a (1 × 64), b (vocab × 1), alpha 3, r 1 → logit t changes by 3 · b_t · (a · h).
    let a = rng.vec(HIDDEN);
    let b = rng.vec(vocab);
    let rank1 = write_adapter(
        &dir.join("rank1"),
        1,
        3.0,
        &[(
            "lm_head",
            matrix(a.clone(), 1, HIDDEN),
            matrix(b.clone(), vocab, 1),
        )],
    );
    let a_h: f32 = a.iter().zip(&h).map(|(x, y)| x * y).sum();
    assert!(a_h.abs() > 0.1, "a · h = {a_h} is far enough from 0");
    let moved = difference(&logits(model, Some(&rank1)), &base);
    let worst = moved
        .iter()
        .zip(&b)
        .map(|(d, b_t)| (d - 3.0 * b_t * a_h).abs())
        .fold(0.0f32, f32::max);
    let largest = moved.iter().map(|d| d.abs()).fold(0.0f32, f32::max);
    assert!(largest > 0.5, "the adapter moves logits ({largest})");
    assert!(
        worst < 1e-3,
        "logits moved by 3 · b_t · (a · h) up to {worst} (a · h = {a_h})"
    );

    // An adapter on a hidden layer changes the logits (through the rest of the network).
    let hidden = write_adapter(
        &dir.join("hidden"),
        1,
        8.0,
        &[(
            "model.layers.0.self_attn.v_proj",
            matrix(rng.vec(HIDDEN), 1, HIDDEN),
            matrix(rng.vec(HIDDEN), HIDDEN, 1),
        )],
    );
    let moved = difference(&logits(model, Some(&hidden)), &base);
    assert!(
        moved.iter().any(|d| d.abs() > 1e-3),
        "a v_proj adapter changes the logits"
    );
}

#[test]
fn merged_adapters_change_the_logits_by_the_hand_computed_amount() {
    let model = require_fixture!(TINY_TEXT);
    let dir = tempfile::tempdir().unwrap();
    check_merges(&model, &dir.path().join("untied"));
}

#[test]
fn merged_adapters_on_a_tied_output_head_start_from_the_embedding() {
    let model = require_fixture!(TINY_TEXT);
    let dir = tempfile::tempdir().unwrap();
    let tied = tied_copy(&model, dir.path());
    check_merges(&tied, &dir.path().join("tied"));
}

#[test]
fn adapters_that_do_not_fit_the_model_are_typed_errors() {
    let model = require_fixture!(TINY_TEXT);
    let dir = tempfile::tempdir().unwrap();
    let mut rng = Seeded(7);
    let build = |lora: &Path| CandleBuilder::new(&model).with_lora(lora).build();
    // A layer the two-block model does not have.
    let missing = write_adapter(
        &dir.path().join("missing"),
        1,
        1.0,
        &[(
            "model.layers.5.self_attn.v_proj",
            matrix(rng.vec(HIDDEN), 1, HIDDEN),
            matrix(rng.vec(HIDDEN), HIDDEN, 1),
        )],
    );
    let err = build(&missing).unwrap_err();
    assert!(
        matches!(&err, Error::ModelFile { reason, .. } if reason.contains("blk.5.attn_v.weight")),
        "{err}"
    );
    // A over 32 input dimensions instead of the model's 64.
    let shape = write_adapter(
        &dir.path().join("shape"),
        1,
        1.0,
        &[(
            "model.layers.0.self_attn.v_proj",
            matrix(rng.vec(32), 1, 32),
            matrix(rng.vec(HIDDEN), HIDDEN, 1),
        )],
    );
    let err = build(&shape).unwrap_err();
    assert!(
        matches!(&err, Error::ModelFile { reason, .. } if reason.contains("delta")),
        "{err}"
    );
    // No adapter files at all.
    let err = build(&dir.path().join("nothing")).unwrap_err();
    assert!(
        matches!(&err, Error::Io { .. } | Error::ModelFile { .. }),
        "{err}"
    );
}
