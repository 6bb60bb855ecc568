//! LLaVA-1.5 from llava-hf safetensors through candle, on the tiny random-weight LLaVA that
//! scripts/make_tiny_llava.py writes both as a llava-hf folder and as the GGUF + mmproj pair the llama.cpp
//! backend loads (the same numbers; the safetensors copy undoes llama.cpp's rotary row permutation).
//!
//! What is compared with what:
//! - the pixel values with those PIL and CLIPImageProcessor's steps computed (bit-exact resampling);
//! - the language model with the GGUF through candle's quantized llama (same numbers, other code) and
//!   through llama.cpp, step by step;
//! - the AmbRes turns with an image, greedy, against llama.cpp with mtmd. llama.cpp's llava graph at the
//!   vendored version puts CLIP's class token after the patches while its inputs still assume it first
//!   (llama.cpp issue 25814: shifted position embeddings, the class token's row fed as an image token), so
//!   its image features are not those of the reference; see the test for what that leaves comparable.

mod common;

use std::path::Path;
use std::sync::Arc;

use ambres_candle::{CandleBuilder, LlavaBuilder};
use ambres_core::model::{ChatRequest, Message, TokenModel, TokenSession};
use ambres_core::outputs::{AmbiguityVerdict, SchemaOutput, TaskObjects};
use ambres_core::prompts;
use ambres_core::scene::Observation;
use ambres_llama_cpp::LlamaCppBuilder;
use ambres_test_support::require_fixture;

const HF: &str = "models/tiny-llava/tiny-llava-hf";
const TEXT: &str = "models/tiny-llava/tiny-llava-text.gguf";
const MMPROJ: &str = "models/tiny-llava/tiny-llava-mmproj.gguf";
const PREPROCESS_INPUT: &str = "models/tiny-llava/preprocess-input.png";
const PREPROCESS_EXPECTED: &str = "models/tiny-llava/preprocess-expected.safetensors";

fn largest_difference(a: &[f32], b: &[f32]) -> f32 {
    a.iter()
        .zip(b)
        .map(|(x, y)| (x - y).abs())
        .fold(0.0f32, f32::max)
}

fn spread(a: &[f32]) -> f32 {
    a.iter()
        .filter(|v| v.is_finite())
        .fold(0.0f32, |m, v| m.max(v.abs()))
}

fn argmax(values: &[f32]) -> u32 {
    (0..values.len())
        .max_by(|&a, &b| values[a].total_cmp(&values[b]).then(b.cmp(&a)))
        .unwrap() as u32
}

/// A square tabletop-like picture (square: llama.cpp pads to a square where the reference crops one).
fn scene(side: u32, seed: u8) -> Arc<Observation> {
    let mut img = image::RgbImage::from_pixel(side, side, image::Rgb([186, 176, 172]));
    for y in side / 8..side / 2 {
        for x in side / 8..side / 2 {
            img.put_pixel(x, y, image::Rgb([255, 87, seed]));
            img.put_pixel(
                x + side / 3,
                y + side / 3,
                image::Rgb([78, 121, 167u8.wrapping_add(seed)]),
            );
        }
    }
    Arc::new(Observation::new(img).unwrap())
}

#[test]
fn pixel_values_match_the_reference_preprocessing_exactly() {
    let hf = require_fixture!(HF);
    let input = require_fixture!(PREPROCESS_INPUT);
    let expected = require_fixture!(PREPROCESS_EXPECTED);
    let model = LlavaBuilder::new(&hf).build().unwrap();
    // 45x37: the shortest edge goes to 32 (bicubic, antialiased), then a centre crop of the 38x32 result.
    let image = image::open(&input).unwrap().to_rgb8();
    assert_eq!((image.width(), image.height()), (45, 37));
    let ours = model.pixel_values(&image).unwrap();
    let reference = candle_core::safetensors::load(&expected, &candle_core::Device::Cpu).unwrap()
        ["pixel_values"]
        .flatten_all()
        .unwrap()
        .to_vec1::<f32>()
        .unwrap();
    assert_eq!(ours.len(), reference.len());
    assert_eq!(ours.len(), 3 * 32 * 32);
    let diff = largest_difference(&ours, &reference);
    assert_eq!(diff, 0.0, "pixel values differ from PIL's by up to {diff}");
}

#[test]
fn image_features_fill_their_positions_and_are_encoded_once_per_observation() {
    let hf = require_fixture!(HF);
    let model = LlavaBuilder::new(&hf).build().unwrap();
    assert!(model.capabilities().images());
    assert_eq!(
        model.image_positions(),
        16,
        "(32 / 8)^2 patches, no class token"
    );
    let (a, b) = (scene(32, 0), scene(32, 90));
    let turn = |image: &Arc<Observation>| {
        vec![
            Message::system("You are a robot."),
            prompts::task_turn(Arc::clone(image), "Pick up the block."),
        ]
    };
    let prompt = model.render_prompt(&turn(&a)).unwrap();
    assert!(
        prompt.contains("user\n<image>TASK DESCRIPTION: Pick up the block."),
        "the image token stands where the image is: {prompt:?}"
    );
    let text_only = [
        Message::system("You are a robot."),
        Message::user("TASK DESCRIPTION: Pick up the block."),
    ];
    let s_text = model.start(&text_only).unwrap();
    let mut s_a = model.start(&turn(&a)).unwrap();
    assert_eq!(
        s_a.positions(),
        s_text.positions() + 16,
        "the image token's one position becomes the image's 16"
    );
    let logits_a = s_a.logits().unwrap().to_vec();
    drop((s_a, s_text));
    assert_eq!(model.image_encodings(), 1);

    // A second object asked about on the same image (a fresh conversation): no new encoding.
    let locate = [prompts::locate_turn(Arc::clone(&a), "red block")];
    drop(model.start(&locate).unwrap());
    assert_eq!(model.image_encodings(), 1, "the features of `a` are cached");
    let features = model.image_features(&a).unwrap();
    assert_eq!(features.len(), 16 * 64);
    assert_eq!(model.image_encodings(), 1);

    // Another image: encoded, and it changes the logits.
    let mut s_b = model.start(&turn(&b)).unwrap();
    assert_eq!(model.image_encodings(), 2);
    let moved = largest_difference(&logits_a, s_b.logits().unwrap());
    assert!(moved > 1e-3, "the image reaches the logits (moved {moved})");
    assert_ne!(model.image_features(&b).unwrap(), features);
}

#[test]
fn the_safetensors_language_model_matches_the_gguf_through_candle_and_llama_cpp() {
    let hf = require_fixture!(HF);
    let text = require_fixture!(TEXT);
    let ours = LlavaBuilder::new(&hf).build().unwrap();
    let gguf = CandleBuilder::new(&text).build().unwrap();
    let llama = LlamaCppBuilder::new(&text)
        .with_context_size(512)
        .with_threads(1)
        .build()
        .unwrap();
    let messages = [
        Message::system("You are a robot that picks and places objects."),
        Message::user("Objects: red block, blue block, green bowl.\nPut the block in the bowl."),
    ];
    assert_eq!(
        ours.render_prompt(&messages).unwrap(),
        gguf.render_prompt(&messages).unwrap()
    );
    let (mut a, mut b, mut c) = (
        ours.start(&messages).unwrap(),
        gguf.start(&messages).unwrap(),
        llama.start(&messages).unwrap(),
    );
    let (mut worst_candle, mut worst_llama) = (0.0f32, 0.0f32);
    for step in 0..10 {
        let x = a.logits().unwrap().to_vec();
        let (y, z) = (b.logits().unwrap().to_vec(), c.logits().unwrap().to_vec());
        // The folder has one more id (`<image>`), never a greedy choice.
        assert_eq!(x.len(), y.len() + 1);
        assert!(x[y.len()] < x[argmax(&y) as usize] - 5.0);
        let (d_candle, d_llama) = (largest_difference(&x, &y), largest_difference(&x, &z));
        worst_candle = worst_candle.max(d_candle);
        worst_llama = worst_llama.max(d_llama);
        // Measured: 1e-6 (the same F32 numbers through two candle code paths) and 1.6e-4 (llama.cpp).
        assert!(
            d_candle < 1e-4 * spread(&y).max(1.0),
            "step {step}: {d_candle}"
        );
        assert!(
            d_llama < 1e-3 * spread(&z).max(1.0),
            "step {step}: {d_llama}"
        );
        let next = argmax(&y);
        assert_eq!(
            argmax(&x[..y.len()]),
            next,
            "step {step}: the same greedy token"
        );
        a.accept(next).unwrap();
        b.accept(next).unwrap();
        c.accept(next).unwrap();
    }
    eprintln!(
        "largest logit difference over 10 steps: safetensors vs GGUF (candle) {worst_candle}, vs llama.cpp \
         {worst_llama}"
    );
}

#[test]
fn a_later_turn_continues_the_cache_and_matches_a_fresh_evaluation() {
    let hf = require_fixture!(HF);
    let reusing = LlavaBuilder::new(&hf).build().unwrap();
    let fresh = LlavaBuilder::new(&hf)
        .with_reuse_kv_cache(false)
        .build()
        .unwrap();
    let image = scene(32, 0);
    let mut dialogue = vec![prompts::task_turn(Arc::clone(&image), "Pick up the cube.")];
    let first = reusing
        .clone()
        .into_vlm()
        .generate(
            &ChatRequest::new(dialogue.clone())
                .with_constraint(TaskObjects::constraint())
                .with_max_tokens(32),
        )
        .unwrap();
    dialogue.push(Message::assistant(first.text()));
    dialogue.push(prompts::ambiguity_turn());
    let mut continued = reusing.start(&dialogue).unwrap();
    let mut recomputed = fresh.start(&dialogue).unwrap();
    assert!(
        continued.reused_positions() >= 16 + 10,
        "turn 2 keeps turn 1's image and text ({} of {} positions reused)",
        continued.reused_positions(),
        continued.positions()
    );
    assert_eq!(recomputed.reused_positions(), 0);
    assert_eq!(continued.positions(), recomputed.positions());
    let diff = largest_difference(continued.logits().unwrap(), recomputed.logits().unwrap());
    assert!(diff < 1e-4, "continued and fresh logits differ by {diff}");
    assert_eq!(reusing.image_encodings(), 1, "the image was encoded once");
}

#[test]
fn the_same_prompt_again_takes_the_kept_sequence_whole() {
    let hf = require_fixture!(HF);
    let model = LlavaBuilder::new(&hf).build().unwrap();
    let dialogue = vec![prompts::task_turn(scene(32, 0), "Pick up the cube.")];
    let mut first = model.start(&dialogue).unwrap();
    let logits = first.logits().unwrap().to_vec();
    let positions = first.positions();
    drop(first);
    let mut again = model.start(&dialogue).unwrap();
    assert_eq!(
        (again.reused_positions(), again.evaluated_positions()),
        (positions, 0),
        "the kept sequence carries its logits, so nothing is evaluated again"
    );
    assert_eq!(again.logits().unwrap(), &logits[..]);
    // And the session goes on from there as a fresh one would.
    let next = argmax(&logits);
    again.accept(next).unwrap();
    let mut fresh = LlavaBuilder::new(&hf)
        .with_reuse_kv_cache(false)
        .build()
        .unwrap()
        .start(&dialogue)
        .unwrap();
    fresh.accept(next).unwrap();
    let diff = largest_difference(again.logits().unwrap(), fresh.logits().unwrap());
    assert!(diff < 1e-4, "continued and fresh logits differ by {diff}");
}

#[test]
fn the_ambres_turns_with_an_image_give_llama_cpps_greedy_tokens() {
    let hf = require_fixture!(HF);
    let text = require_fixture!(TEXT);
    let mmproj = require_fixture!(MMPROJ);
    let candle = LlavaBuilder::new(&hf).build().unwrap().into_vlm();
    let llama = LlamaCppBuilder::new(&text)
        .with_mmproj(&mmproj)
        .with_context_size(1024)
        .with_threads(1)
        .build()
        .unwrap()
        .into_vlm();
    let tasks = [
        (32, "Put the red block in the bowl."),
        (32, "Pick up the block."),
        (64, "Stack the blue block on the red block."),
    ];
    for (side, task) in tasks {
        let image = scene(side, 0);
        let mut dialogue = vec![
            Message::system("You are a robot that picks and places objects."),
            prompts::task_turn(Arc::clone(&image), task),
        ];
        let greedy = |vlm: &dyn Fn(&ChatRequest) -> String, dialogue: &[Message], turn: u8| {
            let request = ChatRequest::new(dialogue.to_vec()).with_max_tokens(48);
            vlm(&match turn {
                1 => request.with_constraint(TaskObjects::constraint()),
                _ => request.with_constraint(AmbiguityVerdict::constraint()),
            })
        };
        let run_candle = |r: &ChatRequest| candle.generate(r).unwrap().text().to_owned();
        let run_llama = |r: &ChatRequest| llama.generate(r).unwrap().text().to_owned();
        let (a1, b1) = (
            greedy(&run_candle, &dialogue, 1),
            greedy(&run_llama, &dialogue, 1),
        );
        assert_eq!(a1, b1, "turn 1 of {task:?} ({side}x{side} image)");
        dialogue.push(Message::assistant(&a1));
        dialogue.push(prompts::ambiguity_turn());
        let (a2, b2) = (
            greedy(&run_candle, &dialogue, 2),
            greedy(&run_llama, &dialogue, 2),
        );
        assert_eq!(a2, b2, "turn 2 of {task:?} ({side}x{side} image)");
    }
}

/// A copy of the tiny folder in a temporary directory, with `edit` applied to it.
fn edited_copy(hf: &Path, edit: impl FnOnce(&Path)) -> tempfile::TempDir {
    let dir = tempfile::tempdir().unwrap();
    for entry in std::fs::read_dir(hf).unwrap() {
        let entry = entry.unwrap();
        let to = dir.path().join(entry.file_name());
        // The weights are only linked (25 MB); an edit that rewrites them replaces the link.
        if entry.file_name() == "model.safetensors" {
            std::os::unix::fs::symlink(entry.path(), &to).unwrap();
        } else {
            std::fs::copy(entry.path(), &to).unwrap();
        }
    }
    edit(dir.path());
    dir
}

fn edit_json(dir: &Path, name: &str, edit: impl FnOnce(&mut serde_json::Value)) {
    let path = dir.join(name);
    let mut json: serde_json::Value =
        serde_json::from_slice(&std::fs::read(&path).unwrap()).unwrap();
    edit(&mut json);
    std::fs::write(&path, serde_json::to_vec(&json).unwrap()).unwrap();
}

fn edit_weights(
    dir: &Path,
    edit: impl FnOnce(&mut std::collections::HashMap<String, candle_core::Tensor>),
) {
    let path = dir.join("model.safetensors");
    let mut tensors = candle_core::safetensors::load(&path, &candle_core::Device::Cpu).unwrap();
    edit(&mut tensors);
    std::fs::remove_file(&path).unwrap();
    candle_core::safetensors::save(&tensors, &path).unwrap();
}

fn build_error(dir: &Path) -> ambres_core::Error {
    LlavaBuilder::new(dir)
        .build()
        .expect_err("the folder is refused")
}

#[test]
fn bad_folders_are_typed_errors_that_name_the_problem() {
    use ambres_core::Error;
    let hf = require_fixture!(HF);
    let check = |err: Error, is_kind: fn(&Error) -> bool, needle: &str| {
        assert!(is_kind(&err), "wrong kind: {err:?}");
        assert!(err.to_string().contains(needle), "{needle:?} not in: {err}");
    };
    let model_file: fn(&Error) -> bool = |e| matches!(e, Error::ModelFile { .. });
    let unsupported: fn(&Error) -> bool = |e| matches!(e, Error::Unsupported { .. });

    check(build_error(&hf.join("absent")), model_file, "not a folder");
    for (file, needle) in [
        ("config.json", "config.json"),
        ("preprocessor_config.json", "preprocessor_config.json"),
        ("tokenizer.json", "tokenizer"),
    ] {
        let dir = edited_copy(&hf, |d| std::fs::remove_file(d.join(file)).unwrap());
        check(build_error(dir.path()), model_file, needle);
    }
    let dir = edited_copy(&hf, |d| {
        std::fs::remove_file(d.join("model.safetensors")).unwrap()
    });
    check(build_error(dir.path()), model_file, "model.safetensors");
    let dir = edited_copy(&hf, |d| std::fs::write(d.join("config.json"), "{").unwrap());
    check(build_error(dir.path()), model_file, "not JSON");

    // Config keys: missing sections, wrong types, settings this loader does not run.
    type Edit = fn(&mut serde_json::Value);
    type Kind = fn(&Error) -> bool;
    let cases: [(Edit, Kind, &str); 8] = [
        (
            |j| {
                j.as_object_mut().unwrap().remove("vision_config");
            },
            model_file,
            "vision_config",
        ),
        (
            |j| {
                j.as_object_mut().unwrap().remove("text_config");
            },
            model_file,
            "text_config",
        ),
        (
            |j| j["text_config"]["hidden_size"] = "64".into(),
            model_file,
            "text_config.hidden_size",
        ),
        (
            |j| j["vision_config"]["patch_size"] = 7.into(),
            model_file,
            "multiple of patch_size",
        ),
        (
            |j| j["vision_feature_layer"] = (-9).into(),
            model_file,
            "vision_feature_layer",
        ),
        (
            |j| j["model_type"] = "llava_next".into(),
            unsupported,
            "llava_next",
        ),
        (
            |j| j["projector_hidden_act"] = "relu".into(),
            unsupported,
            "projector_hidden_act",
        ),
        (
            |j| j["text_config"]["model_type"] = "mistral".into(),
            unsupported,
            "mistral",
        ),
    ];
    for (edit, kind, needle) in cases {
        let dir = edited_copy(&hf, |d| edit_json(d, "config.json", edit));
        check(build_error(dir.path()), kind, needle);
    }
    let dir = edited_copy(&hf, |d| {
        edit_json(d, "config.json", |j| {
            j["image_token_index"] = 900_000.into()
        })
    });
    check(build_error(dir.path()), model_file, "image token 900000");

    // Tensors: one missing, one of the wrong shape (a config that disagrees with the weights).
    let dir = edited_copy(&hf, |d| {
        edit_weights(d, |t| {
            t.remove("multi_modal_projector.linear_2.bias");
        })
    });
    check(
        build_error(dir.path()),
        model_file,
        "missing tensor `multi_modal_projector.linear_2.bias`",
    );
    let dir = edited_copy(&hf, |d| {
        edit_weights(d, |t| {
            let w = t["vision_tower.vision_model.encoder.layers.1.mlp.fc1.weight"].clone();
            t.insert(
                "vision_tower.vision_model.encoder.layers.1.mlp.fc1.weight".into(),
                w.narrow(0, 0, 40).unwrap(),
            );
        })
    });
    check(build_error(dir.path()), model_file, "has shape [40, 32]");
    let dir = edited_copy(&hf, |d| {
        edit_json(d, "config.json", |j| {
            j["text_config"]["num_hidden_layers"] = 3.into()
        })
    });
    check(
        build_error(dir.path()),
        model_file,
        "missing tensor `language_model.model.layers.2",
    );
    let dir = edited_copy(&hf, |d| {
        std::fs::remove_file(d.join("model.safetensors")).unwrap();
        std::fs::write(d.join("model.safetensors"), b"not safetensors").unwrap();
    });
    check(build_error(dir.path()), model_file, "safetensors");

    // Preprocessing that does not give the tower's 32x32 input.
    let dir = edited_copy(&hf, |d| {
        edit_json(d, "preprocessor_config.json", |j| {
            j["crop_size"] = 24.into()
        })
    });
    check(build_error(dir.path()), model_file, "takes 32x32");

    // Builder settings and a prompt that does not fit.
    let err = LlavaBuilder::new(&hf)
        .with_batch_size(0)
        .build()
        .unwrap_err();
    assert!(matches!(err, Error::Config { .. }), "{err}");
    let small = LlavaBuilder::new(&hf)
        .with_context_size(12)
        .build()
        .unwrap();
    let err = small
        .start(&[prompts::task_turn(scene(32, 0), "Pick up the block.")])
        .unwrap_err();
    assert!(matches!(err, Error::Config { .. }), "{err}");
    assert!(err.to_string().contains("positions"), "{err}");
}

/// The colour of the uniform test image, and its normalized value per channel (CLIP mean and std).
const UNIFORM: [u8; 3] = [200, 60, 30];

#[allow(clippy::excessive_precision)]
fn normalized(colour: [u8; 3]) -> [f32; 3] {
    let (mean, std) = (
        [0.481_454_66f32, 0.457_827_5, 0.408_210_73],
        [0.268_629_54f32, 0.261_302_58, 0.275_777_11],
    );
    [0, 1, 2].map(|c| (f32::from(colour[c]) / 255.0 - mean[c]) / std[c])
}

/// The tiny pair changed so that llama.cpp's class-token placement cannot matter for a uniform image, and
/// so that the image moves the logits a lot:
/// - every position embedding row equal, and the class embedding equal to the patch embedding of a
///   [`UNIFORM`] patch: all 17 tokens entering the tower are then the same vector, in whatever order, and
///   every row out of it is the same;
/// - the language model's constant embedding dimension × 0.05 and its attention value and output × 3 (as
///   `tiny_parity.rs` does), so the context — here the image — reaches the logits.
///
/// Returns (llava-hf folder, text GGUF, mmproj GGUF).
fn bug_neutral_copies(
    hf: &Path,
    text: &Path,
    mmproj: &Path,
    out: &Path,
) -> (std::path::PathBuf, std::path::PathBuf, std::path::PathBuf) {
    use candle_core::{D, Tensor};
    let value = normalized(UNIFORM);
    let class_token = |patch_weights: &Tensor| -> Tensor {
        // [width, 3, p, p] · the uniform patch = Σ over the patch of each channel's weights × its value.
        let per_channel = patch_weights
            .sum(D::Minus1)
            .unwrap()
            .sum(D::Minus1)
            .unwrap();
        let v = Tensor::new(&value, patch_weights.device()).unwrap();
        per_channel
            .broadcast_mul(&v)
            .unwrap()
            .sum(D::Minus1)
            .unwrap()
    };
    let same_rows = |positions: &Tensor| -> Tensor {
        let row = positions.narrow(0, 0, 1).unwrap();
        row.broadcast_as(positions.shape())
            .unwrap()
            .contiguous()
            .unwrap()
    };
    let text_out = out.join("text.gguf");
    common::rewrite_gguf(text, &text_out, &|name, t| {
        Some(common::context_sensitive(
            name,
            t,
            common::GGUF_CONTEXT_TENSORS,
        ))
    });
    let cpu = candle_core::Device::Cpu;
    let mut file = std::fs::File::open(mmproj).unwrap();
    let content = candle_core::quantized::gguf_file::Content::read(&mut file).unwrap();
    let patch = content
        .tensor(&mut file, "v.patch_embd.weight", &cpu)
        .unwrap()
        .dequantize(&cpu)
        .unwrap();
    let class = class_token(&patch);
    let mmproj_out = out.join("mmproj.gguf");
    common::rewrite_gguf(mmproj, &mmproj_out, &|name, t| {
        Some(match name {
            "v.class_embd" => class.clone(),
            "v.position_embd.weight" => same_rows(&t),
            _ => t,
        })
    });

    let hf_out = out.join("hf");
    std::fs::create_dir(&hf_out).unwrap();
    for entry in std::fs::read_dir(hf).unwrap() {
        let entry = entry.unwrap();
        if entry.file_name() != "model.safetensors" {
            std::fs::copy(entry.path(), hf_out.join(entry.file_name())).unwrap();
        }
    }
    let mut tensors = candle_core::safetensors::load(hf.join("model.safetensors"), &cpu).unwrap();
    let vm = "vision_tower.vision_model.embeddings";
    let patch = tensors[&format!("{vm}.patch_embedding.weight")].clone();
    tensors.insert(format!("{vm}.class_embedding"), class_token(&patch));
    let positions = format!("{vm}.position_embedding.weight");
    tensors.insert(positions.clone(), same_rows(&tensors[&positions]));
    let tensors = tensors
        .into_iter()
        .map(|(name, t)| {
            let t = common::context_sensitive(
                &name,
                t,
                [
                    "language_model.model.embed_tokens.weight",
                    "self_attn.v_proj.weight",
                    "self_attn.o_proj.weight",
                ],
            );
            (name, t)
        })
        .collect();
    candle_core::safetensors::save(&tensors, hf_out.join("model.safetensors")).unwrap();
    (hf_out, text_out, mmproj_out)
}

#[test]
fn with_the_class_token_order_made_irrelevant_image_logits_match_llama_cpp() {
    let (hf, text, mmproj) = (
        require_fixture!(HF),
        require_fixture!(TEXT),
        require_fixture!(MMPROJ),
    );
    let dir = tempfile::tempdir().unwrap();
    let (hf, text, mmproj) = bug_neutral_copies(&hf, &text, &mmproj, dir.path());
    let candle = LlavaBuilder::new(&hf).build().unwrap();
    let llama = LlamaCppBuilder::new(&text)
        .with_mmproj(&mmproj)
        .with_context_size(1024)
        .with_threads(1)
        .build()
        .unwrap();
    let uniform = |colour: [u8; 3]| {
        Arc::new(Observation::new(image::RgbImage::from_pixel(32, 32, image::Rgb(colour))).unwrap())
    };
    let turn = |image: Arc<Observation>| {
        vec![
            Message::system("You are a robot that picks and places objects."),
            prompts::task_turn(image, "Put the red block in the bowl."),
        ]
    };
    let first = |model: &dyn Fn(&[Message]) -> Vec<f32>, image| model(&turn(image));
    let on_candle = |m: &[Message]| candle.start(m).unwrap().logits().unwrap().to_vec();
    let on_llama = |m: &[Message]| llama.start(m).unwrap().logits().unwrap().to_vec();

    let x = first(&on_candle, uniform(UNIFORM));
    let y = first(&on_llama, uniform(UNIFORM));
    let diff = largest_difference(&x, &y);
    // The same picture with its channels swapped: what a wrong channel order or normalisation would feed.
    let swapped = first(&on_candle, uniform([UNIFORM[2], UNIFORM[1], UNIFORM[0]]));
    let effect = largest_difference(&x, &swapped);
    // Any other image: llama.cpp's class-token placement shows.
    let generic = largest_difference(
        &first(&on_candle, scene(32, 0)),
        &first(&on_llama, scene(32, 0)),
    );
    eprintln!(
        "first-step logits, candle vs llama.cpp: uniform image {diff} (largest |logit| {}); the image's effect \
         (channels swapped) {effect}; a non-uniform image {generic}",
        spread(&y)
    );
    assert!(effect > 0.5, "the image moves the logits (by {effect})");
    assert!(
        diff < 0.02 * effect,
        "candle and llama.cpp differ by {diff} where the image moves the logits by {effect}"
    );

    // Then step by step with the image in the cache: both take llama.cpp's greedy token.
    let messages = turn(uniform(UNIFORM));
    let (mut a, mut b) = (
        candle.start(&messages).unwrap(),
        llama.start(&messages).unwrap(),
    );
    let mut worst = 0.0f32;
    for step in 0..8 {
        let (x, y) = (a.logits().unwrap().to_vec(), b.logits().unwrap().to_vec());
        let d = largest_difference(&x, &y);
        worst = worst.max(d);
        assert!(d < 0.02 * effect, "step {step}: {d}");
        let next = argmax(&y);
        a.accept(next).unwrap();
        b.accept(next).unwrap();
    }
    eprintln!("over 8 steps with the uniform image: at most {worst}");
}
