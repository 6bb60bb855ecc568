//! SAM2 on tiny SAM2-signature graphs (scripts/make_tiny_sam2.py): our pre- and post-processing against
//! the Python onnxruntime reference over the same graphs, the embedding cache, and bad graphs.

use std::path::{Path, PathBuf};
use std::sync::Arc;

use ambres_core::Error;
use ambres_core::roles::Segmenter;
use ambres_core::scene::{Observation, PixelBox, Point};
use ambres_core::segment::{SegmentPrompt, SegmenterExt, best_mask};
use ambres_ort::{BlockingSegmenter, Sam2Builder, Sam2Segmenter, SessionSettings};
use ambres_test_support::fixture;
use image::RgbImage;
use serde_json::Value;

fn dir() -> Option<PathBuf> {
    fixture("onnx/tiny-sam2/reference.json").map(|p| p.parent().unwrap().to_path_buf())
}

fn settings() -> SessionSettings {
    SessionSettings::new().with_threads(1)
}

fn build(dir: &Path, encoder: &str, decoder: &str) -> ambres_core::Result<Sam2Segmenter> {
    Sam2Builder::new(dir.join(encoder), dir.join(decoder))
        .with_settings(settings())
        .build()
}

fn observation(dir: &Path, case: &Value) -> Observation {
    let (w, h) = (
        case["width"].as_u64().unwrap() as u32,
        case["height"].as_u64().unwrap() as u32,
    );
    let raw = std::fs::read(dir.join(case["image"].as_str().unwrap())).unwrap();
    Observation::new(RgbImage::from_raw(w, h, raw).unwrap()).unwrap()
}

fn prompt(case: &Value) -> SegmentPrompt {
    let mut prompt = SegmentPrompt::new();
    for p in case["points"].as_array().unwrap() {
        let point = Point::new(p[0].as_f64().unwrap() as f32, p[1].as_f64().unwrap() as f32);
        prompt = match p[2].as_i64().unwrap() {
            1 => prompt.with_foreground(point),
            0 => prompt.with_background(point),
            other => panic!("label {other}"),
        };
    }
    prompt
}

#[test]
fn masks_and_scores_match_the_python_reference() {
    let Some(dir) = dir() else { return };
    let reference: Value =
        serde_json::from_str(&std::fs::read_to_string(dir.join("reference.json")).unwrap())
            .unwrap();
    let cases = reference["cases"].as_array().unwrap();
    assert!(cases.len() >= 4);
    for (n, case) in cases.iter().enumerate() {
        // Thread spinning on and off in turn: the same masks either way.
        let sam2 = Sam2Builder::new(
            dir.join("encoder.onnx"),
            dir.join(case["decoder"].as_str().unwrap()),
        )
        .with_settings(settings().with_spinning(n % 2 == 1))
        .build()
        .unwrap();
        let obs = observation(&dir, case);
        let masks = sam2.segment_blocking(&obs, &prompt(case)).unwrap();
        let want_scores: Vec<f32> = case["scores"]
            .as_array()
            .unwrap()
            .iter()
            .map(|s| s.as_f64().unwrap() as f32)
            .collect();
        assert_eq!(masks.len(), want_scores.len(), "case {n}");
        for (k, (got, want)) in masks.iter().zip(&want_scores).enumerate() {
            assert!(
                (got.score() - want).abs() <= 1e-5,
                "case {n} mask {k}: score {} vs reference {want}",
                got.score()
            );
            let file = case["masks"][k].as_str().unwrap();
            let expected: Vec<bool> = std::fs::read(dir.join(file))
                .unwrap()
                .iter()
                .map(|b| *b == 1)
                .collect();
            assert_eq!(got.mask().width(), obs.width());
            assert_eq!(got.mask().height(), obs.height());
            let differing = got
                .mask()
                .bits()
                .iter()
                .zip(&expected)
                .filter(|(a, b)| a != b)
                .count();
            assert_eq!(
                differing, 0,
                "case {n} mask {k}: {differing} pixels differ from the reference"
            );
        }
        let best = best_mask(masks).unwrap();
        let best_k = case["best"].as_u64().unwrap() as usize;
        assert!(
            (best.score() - want_scores[best_k]).abs() <= 1e-5,
            "case {n}: best of three is mask {best_k}"
        );
    }
}

#[test]
fn a_second_object_runs_the_decoder_alone() {
    let Some(dir) = dir() else { return };
    let sam2 = build(&dir, "encoder.onnx", "decoder.onnx").unwrap();
    let image = RgbImage::from_fn(120, 90, |x, y| {
        image::Rgb([(x * 2) as u8, (y * 2) as u8, 40])
    });
    let obs = Observation::new(image.clone()).unwrap();
    let first = sam2
        .segment_blocking(
            &obs,
            &SegmentPrompt::new().with_foreground(Point::new(30.0, 30.0)),
        )
        .unwrap();
    assert_eq!((sam2.runs().encoder, sam2.runs().decoder), (1, 1));
    let second = sam2
        .segment_blocking(
            &obs,
            &SegmentPrompt::new().with_foreground(Point::new(90.0, 60.0)),
        )
        .unwrap();
    assert_eq!(
        (sam2.runs().encoder, sam2.runs().decoder),
        (1, 2),
        "the embedding is reused"
    );
    assert_ne!(
        first[0].mask(),
        second[0].mask(),
        "different objects, different masks"
    );
    // The same pixels in a new observation hit the cache too (the id is the pixels' digest) ...
    let again = Observation::new(image).unwrap();
    sam2.segment_blocking(
        &again,
        &SegmentPrompt::new().with_foreground(Point::new(10.0, 10.0)),
    )
    .unwrap();
    assert_eq!(sam2.runs().encoder, 1);
    // ... and other pixels do not.
    let other = Observation::new(RgbImage::from_pixel(120, 90, image::Rgb([9, 9, 9]))).unwrap();
    sam2.segment_blocking(
        &other,
        &SegmentPrompt::new().with_foreground(Point::new(10.0, 10.0)),
    )
    .unwrap();
    assert_eq!((sam2.runs().encoder, sam2.runs().decoder), (2, 4));
}

#[test]
fn a_box_prompt_changes_the_masks_and_bad_prompts_are_refused() {
    let Some(dir) = dir() else { return };
    let sam2 = build(&dir, "encoder.onnx", "decoder.onnx").unwrap();
    let obs = Observation::new(RgbImage::from_pixel(64, 48, image::Rgb([200, 10, 10]))).unwrap();
    let point = SegmentPrompt::new().with_foreground(Point::new(20.0, 20.0));
    let boxed = point
        .clone()
        .with_box(PixelBox::new(5.0, 5.0, 40.0, 30.0).unwrap());
    let a = sam2.segment_blocking(&obs, &point).unwrap();
    let b = sam2.segment_blocking(&obs, &boxed).unwrap();
    // The box's corners reach the decoder (labels 2 and 3): the predictions move.
    assert!(
        a.iter().zip(&b).any(|(a, b)| a.score() != b.score()),
        "{:?} vs {:?}",
        a.iter().map(|m| m.score()).collect::<Vec<_>>(),
        b.iter().map(|m| m.score()).collect::<Vec<_>>()
    );
    let err = sam2
        .segment_blocking(&obs, &SegmentPrompt::new())
        .unwrap_err();
    assert!(matches!(err, Error::InvalidGeometry { .. }), "{err}");
    let outside = SegmentPrompt::new().with_foreground(Point::new(500.0, 20.0));
    let err = sam2.segment_blocking(&obs, &outside).unwrap_err();
    assert!(matches!(err, Error::InvalidGeometry { .. }), "{err}");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 1)]
async fn the_segmenter_trait_gives_the_best_mask() {
    let Some(dir) = dir() else { return };
    let sam2 = build(&dir, "encoder.onnx", "decoder.onnx").unwrap();
    assert!(sam2.name().starts_with("sam2"));
    let obs =
        Arc::new(Observation::new(RgbImage::from_pixel(80, 60, image::Rgb([1, 2, 3]))).unwrap());
    let prompt = SegmentPrompt::new().with_foreground(Point::new(40.0, 30.0));
    let all = sam2.segment(&obs, &prompt).await.unwrap();
    let best = sam2.segment_best(&obs, &prompt).await.unwrap().unwrap();
    let top = all.iter().map(|m| m.score()).fold(f32::MIN, f32::max);
    assert_eq!(best.score(), top);
    assert_eq!(all.len(), 3);
    assert!(all.iter().any(|m| m.mask() == best.mask()));
}

#[test]
fn a_decoder_without_point_labels_is_refused_by_name() {
    let Some(dir) = dir() else { return };
    let err = build(&dir, "encoder.onnx", "bad-missing-input.onnx").unwrap_err();
    let Error::ModelFile { path, reason, .. } = &err else {
        panic!("expected a model-file error, got {err}");
    };
    assert!(path.ends_with("bad-missing-input.onnx"));
    assert!(reason.contains("no input `point_labels`"), "{reason}");
    assert!(
        reason.contains("labels ["),
        "lists what the graph has: {reason}"
    );
}

#[test]
fn an_encoder_with_the_wrong_image_shape_is_refused() {
    let Some(dir) = dir() else { return };
    let err = build(&dir, "bad-wrong-shape.onnx", "decoder.onnx").unwrap_err();
    assert!(
        matches!(&err, Error::ModelFile { reason, .. }
            if reason.contains("`image` has shape [1, 4, 1024, 1024]") && reason.contains("expected [1, 3, ?, ?]")),
        "{err}"
    );
}

#[test]
fn a_decoder_expecting_another_embedding_size_is_refused() {
    let Some(dir) = dir() else { return };
    let err = build(&dir, "encoder.onnx", "bad-embed-size.onnx").unwrap_err();
    assert!(
        matches!(&err, Error::ModelFile { reason, .. }
            if reason.contains("`image_embed` has shape [1, 8, 32, 32], expected [1, 8, 64, 64]")),
        "{err}"
    );
}

#[test]
fn missing_or_unloadable_graph_files_are_model_file_errors() {
    let Some(dir) = dir() else { return };
    let err = build(&dir, "encoder.onnx", "no-such-decoder.onnx").unwrap_err();
    assert!(
        matches!(&err, Error::ModelFile { path, .. } if path.ends_with("no-such-decoder.onnx")),
        "{err}"
    );
    let err = Sam2Builder::new(dir.join("case0.rgb"), dir.join("decoder.onnx"))
        .with_settings(settings())
        .build()
        .unwrap_err();
    assert!(
        matches!(&err, Error::ModelFile { reason, .. } if reason.contains("ONNX Runtime cannot load it")),
        "{err}"
    );
    assert!(ambres_ort::loaded_library().is_some());
}
