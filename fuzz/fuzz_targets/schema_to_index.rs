//! Fuzz target: arbitrary JSON as a schema → regex → DFA → token index → a guided walk.
//!
//! Nothing may panic; a schema the compiler accepts must give a regex the index builder accepts (limits
//! aside), and a finished walk through the guide must be JSON.
//!
//! Run (only a stable toolchain here, so nightly features are unlocked with RUSTC_BOOTSTRAP):
//! `RUSTC_BOOTSTRAP=1 cargo fuzz run schema_to_index fuzz/corpus/schema_to_index ambres-core/tests/schema_corpus -- -dict=fuzz/schema.dict -max_total_time=300`
#![no_main]

use std::sync::{Arc, OnceLock};

use ambres_core::Error;
use ambres_core::decoding::json_schema::{SchemaOptions, schema_to_regex};
use ambres_core::decoding::{CompileOptions, Constraint, Guide, TokenIndex, Vocabulary};
use libfuzzer_sys::fuzz_target;

fn vocabulary() -> &'static Arc<Vocabulary> {
    static VOCABULARY: OnceLock<Arc<Vocabulary>> = OnceLock::new();
    VOCABULARY.get_or_init(|| Arc::new(Vocabulary::byte_level()))
}

fuzz_target!(|data: &[u8]| {
    let Ok(schema) = serde_json::from_slice::<serde_json::Value>(data) else {
        return;
    };
    let schema_options = SchemaOptions::default()
        .with_max_regex_bytes(64 << 10)
        .with_max_schema_nodes(20_000);
    if schema_to_regex(&schema, &schema_options).is_err() {
        return;
    }
    let options = CompileOptions::default()
        .with_schema_options(schema_options)
        .with_max_dfa_states(4_000)
        .with_max_nfa_bytes(16 << 20)
        .with_max_dfa_bytes(32 << 20)
        .with_max_determinize_bytes(32 << 20)
        .with_max_index_bytes(32 << 20);
    let index = match TokenIndex::build(&Constraint::JsonSchema(schema), vocabulary(), &options) {
        Ok(index) => Arc::new(index),
        Err(Error::LimitExceeded { .. }) => return,
        Err(other) => panic!("the compiled regex was refused by the index builder: {other}"),
    };
    // A deterministic walk: the highest allowed byte that is not EOS, EOS as soon as it is allowed.
    let mut guide = Guide::new(index);
    let mut text = Vec::new();
    for _ in 0..256 {
        if guide.is_accepting() {
            serde_json::from_slice::<serde_json::Value>(&text).unwrap_or_else(|e| {
                panic!(
                    "accepted text is not JSON: {:?}: {e}",
                    String::from_utf8_lossy(&text)
                )
            });
            return;
        }
        let Some(token) = guide.mask().iter_ones().filter(|&t| t < 256).last() else {
            panic!("dead end after {:?}", String::from_utf8_lossy(&text));
        };
        guide.advance(token).expect("an allowed token advances");
        text.push(token as u8);
    }
});
