//! The conformance kit over candle: SmolLM2-135M (Q4_1 GGUF, its own template and tokenizer), Gemma 3 270M
//! (Q4_K_M GGUF, its tokenizer.json and chat template), the tiny random LLaVA text model (F32 GGUF), the
//! same tiny LLaVA as a llava-hf safetensors folder (vision), and the tiny random Qwen3-VL folder (vision).
//! Each SmolLM2 and tiny-model property loads its model afresh; the Gemma 3 properties share one load (the
//! kit's properties only start sessions, and a clone of a model is the same model). A missing fixture skips
//! (fails under `AMBRES_REQUIRE_FIXTURES=1`).

use ambres_candle::{CandleBuilder, CandleModel};

fn load(relative: &str) -> Option<CandleModel> {
    let path = ambres_test_support::fixture(relative)?;
    Some(
        CandleBuilder::new(path)
            .build()
            .expect("the fixture model loads"),
    )
}

mod smollm2 {
    fn make() -> Option<ambres_candle::CandleModel> {
        super::load("models/SmolLM2-135M-Instruct.Q4_1.gguf")
    }

    ambres_test_support::token_model_conformance!(make);
}

mod gemma3 {
    use std::sync::OnceLock;

    fn make() -> Option<ambres_candle::CandleModel> {
        static MODEL: OnceLock<ambres_candle::CandleModel> = OnceLock::new();
        let model = ambres_test_support::fixture("models/gemma-3-270m-q4_k_m.gguf")?;
        let tokenizer = ambres_test_support::fixture("tokenizers/gemma3/tokenizer.json")?;
        Some(
            MODEL
                .get_or_init(|| {
                    ambres_candle::CandleBuilder::new(model)
                        .with_tokenizer(tokenizer)
                        .build()
                        .expect("Gemma 3 loads")
                })
                .clone(),
        )
    }

    ambres_test_support::token_model_conformance!(make);
}

mod tiny_llava_text {
    fn make() -> Option<ambres_candle::CandleModel> {
        super::load("models/tiny-llava/tiny-llava-text.gguf")
    }

    ambres_test_support::token_model_conformance!(make);
}

mod tiny_llava_hf {
    fn make() -> Option<ambres_candle::LlavaModel> {
        let dir = ambres_test_support::fixture("models/tiny-llava/tiny-llava-hf")?;
        Some(
            ambres_candle::LlavaBuilder::new(dir)
                .build()
                .expect("the tiny llava-hf folder loads"),
        )
    }

    ambres_test_support::token_model_conformance!(make);
}

mod tiny_qwen3_vl {
    fn make() -> Option<ambres_candle::QwenVlModel> {
        let dir = ambres_test_support::fixture("models/tiny-qwen3-vl/tiny-qwen3-vl")?;
        Some(
            ambres_candle::QwenVlBuilder::new(dir)
                .build()
                .expect("the tiny Qwen3-VL folder loads"),
        )
    }

    ambres_test_support::token_model_conformance!(make);
}
