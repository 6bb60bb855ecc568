//! candle against llama.cpp where no weight is quantized: the tiny random LLaVA text model (llama
//! architecture, every weight F32). Both backends then compute the same arithmetic up to rounding (llama.cpp
//! with an F32 KV cache and no flash attention, like candle), so their logits must agree to within a small fraction of their size, at the
//! first step and after each accepted token. This checks what candle's quantized SmolLM2 cannot show exactly: the same
//! prompt tokens, positions, rotary layout, attention mask, norms and cache handling as llama.cpp.
//!
//! The fixture keeps a constant 20 in dimension 0 of every embedding, which after RMSNorm drowns the
//! context: its logits barely move from step to step, so a wrong position or cache would go unseen. The
//! test runs a copy with that dimension scaled down and the attention's value and output projections
//! scaled up (written with candle's GGUF writer, `common::rewrite_gguf`), and checks that the logits do move with the context.

mod common;

use std::path::{Path, PathBuf};

use ambres_candle::CandleBuilder;
use ambres_core::model::{Message, TokenModel, TokenSession};
use ambres_llama_cpp::{FlashAttention, KvCache, LlamaCppBuilder};
use ambres_test_support::require_fixture;

const TINY_TEXT: &str = "models/tiny-llava/tiny-llava-text.gguf";

fn largest_difference(a: &[f32], b: &[f32]) -> f32 {
    a.iter()
        .zip(b)
        .map(|(x, y)| (x - y).abs())
        .fold(0.0f32, f32::max)
}

/// A copy of the tiny model where the context matters ([`common::context_sensitive`]).
fn context_sensitive_copy(model: &Path, dir: &Path) -> PathBuf {
    let path = dir.join("tiny-context-sensitive.gguf");
    common::rewrite_gguf(model, &path, &|name, t| {
        Some(common::context_sensitive(
            name,
            t,
            common::GGUF_CONTEXT_TENSORS,
        ))
    });
    path
}

fn argmax(values: &[f32]) -> u32 {
    (0..values.len())
        .max_by(|&a, &b| values[a].total_cmp(&values[b]).then(b.cmp(&a)))
        .unwrap() as u32
}

#[test]
fn logits_match_llama_cpp_step_by_step_on_an_f32_model() {
    let fixture = require_fixture!(TINY_TEXT);
    let dir = tempfile::tempdir().unwrap();
    let path = context_sensitive_copy(&fixture, dir.path());
    let candle = CandleBuilder::new(&path).build().unwrap();
    let llama = LlamaCppBuilder::new(&path)
        .with_context_size(512)
        .with_threads(1)
        .with_kv_cache(KvCache::F32)
        .with_flash_attention(FlashAttention::Disabled)
        .build()
        .unwrap();
    // With a system message the GGUF's template (candle, minijinja) and llama.cpp's built-in ChatML render
    // the same text (without one, the template adds its default system prompt and llama.cpp does not).
    let messages = [
        Message::system("You are a robot that picks and places objects."),
        Message::user(
            "Objects on the table: red block, blue block, green bowl.\nPut the block in the bowl.",
        ),
    ];
    assert_eq!(
        candle.render_prompt(&messages).unwrap(),
        llama.render_prompt(&messages).unwrap(),
        "the same prompt text"
    );
    let mut a = candle.start(&messages).unwrap();
    let mut b = llama.start(&messages).unwrap();
    let (mut worst, mut moved) = (0.0f32, 0.0f32);
    let mut first: Option<Vec<f32>> = None;
    for step in 0..12 {
        let (x, y) = (a.logits().unwrap().to_vec(), b.logits().unwrap().to_vec());
        let start = first.get_or_insert_with(|| y.clone());
        moved = moved.max(largest_difference(start, &y));
        assert_eq!(x.len(), y.len());
        let spread = x.iter().fold(0.0f32, |m, v| m.max(v.abs()));
        let diff = largest_difference(&x, &y);
        worst = worst.max(diff);
        // Measured with llama.cpp's F32 KV cache and no flash attention: at most 2.3e-7 of the largest logit
        // over the 12 steps (with its default F16 cache and flash attention: 2.8e-4).
        assert!(
            diff < 1e-6 * spread.max(1.0),
            "step {step}: logits differ by {diff} (largest |logit| {spread})"
        );
        let next = argmax(&y);
        a.accept(next).unwrap();
        b.accept(next).unwrap();
    }
    assert!(
        moved > 1.0,
        "the logits move with the context (by {moved} over 12 steps)"
    );
    eprintln!(
        "largest logit difference over 12 steps, candle vs llama.cpp: {worst}; the logits \
         moved by up to {moved}"
    );
}
