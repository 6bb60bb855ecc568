//! The conformance kit over candle: SmolLM2-135M (Q4_1 GGUF, its own template and tokenizer) and the tiny
//! random LLaVA text model (F32 GGUF), and the same tiny LLaVA as a llava-hf safetensors folder (vision). Each property loads its model afresh; a
//! missing fixture skips (fails under `AMBRES_REQUIRE_FIXTURES=1`).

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
