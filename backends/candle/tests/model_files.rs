//! Bad model files are typed errors, found before any weight is read: a GGUF whose architecture candle
//! does not load (the message names the ones it does), one without an architecture, a file that is not
//! GGUF, a folder, a missing path. The GGUFs are written with candle's own GGUF writer
//! (`common::write_gguf`: metadata only, no tensors), so no fixture is needed.

mod common;

use ambres_candle::{CandleBuilder, SUPPORTED_ARCHITECTURES};
use ambres_core::Error;
use candle_core::quantized::gguf_file::Value;

fn message(error: &Error) -> String {
    error.to_string()
}

#[test]
fn an_unsupported_architecture_is_unsupported_and_names_the_supported_ones() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("phi3.gguf");
    common::write_gguf(
        &path,
        &[
            ("general.architecture", &Value::String("phi3".into())),
            ("general.name", &Value::String("not loadable here".into())),
        ],
        &[],
    );
    let error = CandleBuilder::new(&path).build().unwrap_err();
    assert!(matches!(error, Error::Unsupported { .. }), "{error:?}");
    let text = message(&error);
    assert!(text.contains("`phi3`"), "names the architecture: {text}");
    for arch in SUPPORTED_ARCHITECTURES {
        assert!(text.contains(arch), "names `{arch}`: {text}");
    }
    assert_eq!(SUPPORTED_ARCHITECTURES, ["llama", "qwen3", "gemma3"]);
}

#[test]
fn a_gguf_without_an_architecture_is_a_model_file_error() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("anonymous.gguf");
    common::write_gguf(
        &path,
        &[("general.name", &Value::String("no architecture".into()))],
        &[],
    );
    let error = CandleBuilder::new(&path).build().unwrap_err();
    assert!(matches!(error, Error::ModelFile { .. }), "{error:?}");
    assert!(message(&error).contains("general.architecture"), "{error}");
}

#[test]
fn a_supported_architecture_without_a_readable_tokenizer_asks_for_tokenizer_json() {
    // The architecture passes; the GGUF holds no byte-level BPE vocabulary to read.
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("empty-llama.gguf");
    common::write_gguf(
        &path,
        &[("general.architecture", &Value::String("llama".into()))],
        &[],
    );
    let error = CandleBuilder::new(&path).build().unwrap_err();
    assert!(matches!(error, Error::Unsupported { .. }), "{error:?}");
    assert!(message(&error).contains("tokenizer.json"), "{error}");
}

#[test]
fn files_that_are_not_gguf_are_model_file_errors() {
    let dir = tempfile::tempdir().unwrap();
    let text = dir.path().join("model.gguf");
    std::fs::write(&text, b"this is not a GGUF file").unwrap();
    let truncated = dir.path().join("truncated.gguf");
    std::fs::write(&truncated, b"GGUF\x03\x00").unwrap();
    for path in [
        text,
        truncated,
        dir.path().to_path_buf(),
        dir.path().join("missing.gguf"),
    ] {
        let error = CandleBuilder::new(&path).build().unwrap_err();
        assert!(
            matches!(error, Error::ModelFile { .. }),
            "{}: {error:?}",
            path.display()
        );
    }
}
