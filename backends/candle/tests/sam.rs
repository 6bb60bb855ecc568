//! The candle SAM segmenter on the tiny random-weight checkpoint of scripts/make_tiny_sam.py (official key
//! names, small sizes): mask shapes and counts, the embedding cache (a second object on the same image runs
//! only the decoder), typed errors for bad checkpoints, and the segmenter conformance kit. The
//! pre/post-processing coordinates are unit-tested in `src/sam.rs`.

use std::collections::HashMap;
use std::path::Path;
use std::sync::Arc;

use ambres_candle::{CandleSam, SamBuilder};
use ambres_core::Error;
use ambres_core::scene::{Observation, PixelBox, Point};
use ambres_core::segment::{SegmentPrompt, SegmenterExt};
use ambres_test_support::conformance::SegmenterTarget;
use ambres_test_support::require_fixture;
use candle_core::{Device, Tensor};

const TINY: &str = "models/tiny-sam/tiny-sam-vit.safetensors";

fn scene(width: u32, height: u32, seed: u8) -> Arc<Observation> {
    let img = image::RgbImage::from_fn(width, height, |x, y| {
        if (x / 8 + y / 8) % 2 == 0 {
            image::Rgb([200, 40u8.wrapping_add(seed), 30])
        } else {
            image::Rgb([30, 90, 220u8.wrapping_sub(seed)])
        }
    });
    Arc::new(Observation::new(img).unwrap())
}

fn block_on<F: std::future::Future>(f: F) -> F::Output {
    ambres_test_support::conformance::block_on(f)
}

#[test]
fn masks_have_the_image_size_and_the_decoders_mask_counts() {
    let path = require_fixture!(TINY);
    let sam = SamBuilder::new(&path).build().unwrap();
    assert_eq!(
        sam.input_size(),
        256,
        "16x16 patches of 16 px in the tiny checkpoint"
    );
    let image = scene(45, 37, 0);
    let one = SegmentPrompt::new().with_foreground(Point::new(10.0, 12.0));
    let masks = block_on(sam.segment_checked(&image, &one)).unwrap();
    assert_eq!(masks.len(), 3, "one point: the multimask output");
    for m in &masks {
        assert_eq!((m.mask().width(), m.mask().height()), (45, 37));
        assert!((0.0..=1.0).contains(&m.score()), "{}", m.score());
    }
    let two = one.clone().with_background(Point::new(40.0, 30.0));
    assert_eq!(
        block_on(sam.segment_checked(&image, &two)).unwrap().len(),
        1
    );
    let boxed = SegmentPrompt::new().with_box(PixelBox::new(5.0, 5.0, 30.0, 20.0).unwrap());
    let masks = block_on(sam.segment_checked(&image, &boxed)).unwrap();
    assert_eq!(masks.len(), 1, "a box: the single-mask output");
    assert_eq!(masks[0].mask().bits().len(), 45 * 37);
    // The prompt reaches the decoder: another point gives other masks.
    let other = SegmentPrompt::new().with_foreground(Point::new(40.0, 5.0));
    let a = block_on(sam.segment_checked(&image, &one)).unwrap();
    let b = block_on(sam.segment_checked(&image, &other)).unwrap();
    assert!(
        a.iter().zip(&b).any(|(x, y)| x != y),
        "two different points give the same masks"
    );
}

#[test]
fn a_second_object_on_the_same_image_runs_only_the_decoder() {
    let path = require_fixture!(TINY);
    let sam = SamBuilder::new(&path).build().unwrap();
    let image = scene(64, 48, 0);
    let at = |x, y| SegmentPrompt::new().with_foreground(Point::new(x, y));
    block_on(sam.segment_checked(&image, &at(10.0, 10.0))).unwrap();
    assert_eq!((sam.encoder_runs(), sam.decoder_runs()), (1, 1));
    block_on(sam.segment_checked(&image, &at(50.0, 40.0))).unwrap();
    assert_eq!(
        (sam.encoder_runs(), sam.decoder_runs()),
        (1, 2),
        "the second object reuses the embedding"
    );
    // The same pixels in a new observation share the id, so the embedding too; other pixels do not.
    let copy = Arc::new(Observation::new(image.image().clone()).unwrap());
    block_on(sam.segment_checked(&copy, &at(5.0, 5.0))).unwrap();
    assert_eq!(sam.encoder_runs(), 1);
    block_on(sam.segment_checked(&scene(64, 48, 50), &at(5.0, 5.0))).unwrap();
    assert_eq!((sam.encoder_runs(), sam.decoder_runs()), (2, 4));
    // No cache: every prompt encodes.
    let uncached = SamBuilder::new(&path).with_image_cache(0).build().unwrap();
    block_on(uncached.segment_checked(&image, &at(10.0, 10.0))).unwrap();
    block_on(uncached.segment_checked(&image, &at(20.0, 10.0))).unwrap();
    assert_eq!(uncached.encoder_runs(), 2);
}

fn rewritten(
    path: &Path,
    dir: &Path,
    edit: impl FnOnce(&mut HashMap<String, Tensor>),
) -> std::path::PathBuf {
    let mut tensors = candle_core::safetensors::load(path, &Device::Cpu).unwrap();
    edit(&mut tensors);
    let out = dir.join("edited.safetensors");
    candle_core::safetensors::save(&tensors, &out).unwrap();
    out
}

#[test]
fn bad_checkpoints_are_typed_errors_that_name_the_problem() {
    let path = require_fixture!(TINY);
    let dir = tempfile::tempdir().unwrap();
    let err = |p: &Path| SamBuilder::new(p).build().expect_err("refused");
    let check = |e: Error, unsupported: bool, needle: &str| {
        let kind_ok = if unsupported {
            matches!(e, Error::Unsupported { .. })
        } else {
            matches!(e, Error::ModelFile { .. })
        };
        assert!(kind_ok, "wrong kind: {e:?}");
        assert!(e.to_string().contains(needle), "{needle:?} not in: {e}");
    };
    check(
        err(&dir.path().join("absent.safetensors")),
        false,
        "missing",
    );
    let junk = dir.path().join("junk.safetensors");
    std::fs::write(&junk, b"not a checkpoint").unwrap();
    check(err(&junk), false, "safetensors");

    let p = rewritten(&path, dir.path(), |t| {
        t.remove("mask_decoder.iou_token.weight");
    });
    check(err(&p), false, "iou_token");
    let p = rewritten(&path, dir.path(), |t| {
        t.retain(|k, _| !k.starts_with("image_encoder.patch_embed"));
    });
    check(err(&p), false, "neither a SAM ViT");
    let p = rewritten(&path, dir.path(), |t| {
        let w = t["image_encoder.blocks.0.mlp.lin1.weight"]
            .narrow(0, 0, 10)
            .unwrap();
        t.insert("image_encoder.blocks.0.mlp.lin1.weight".into(), w);
    });
    check(err(&p), false, "lin1");
    let p = rewritten(&path, dir.path(), |t| {
        let w = t["prompt_encoder.no_mask_embed.weight"]
            .narrow(1, 0, 16)
            .unwrap();
        t.insert("prompt_encoder.no_mask_embed.weight".into(), w);
    });
    check(err(&p), false, "prompt encoder 16");
    let p = rewritten(&path, dir.path(), |t| {
        for l in ["lin1", "lin2"] {
            let name = format!("mask_decoder.transformer.layers.0.mlp.{l}.weight");
            let dim = if l == "lin1" { 0 } else { 1 };
            let w = t[&name].narrow(dim, 0, 1024).unwrap();
            t.insert(name, w);
        }
    });
    check(err(&p), true, "MLP 1024");
}

mod conformance {
    use super::*;

    fn make() -> Option<SegmenterTarget> {
        let path = ambres_test_support::fixture(TINY)?;
        let sam: CandleSam = SamBuilder::new(path).build().expect("the tiny SAM loads");
        let runs = sam.clone();
        Some(
            SegmenterTarget::new(Arc::new(sam))
                .with_encoder_runs(move || runs.encoder_runs() as usize)
                .skip(
                    "the_best_mask_covers_the_point",
                    "random weights: the tiny checkpoint's masks are noise (shapes, scores, the cache and \
                     determinism are what it can show)",
                ),
        )
    }

    ambres_test_support::segmenter_conformance!(make);
}

/// MobileSAM: TinyViT-5M's sizes are fixed in candle-transformers (about 9 M parameters with SAM's 256-wide
/// decoder), too large for a fixture, so this test writes a random checkpoint with the names the modules ask
/// for (candle-nn's `VarMap`; the same names as MobileSAM's released weights) and checks that the loader
/// finds the TinyViT encoder and that the whole predictor runs on it. Slow for a unit of this suite (the
/// encoder always takes 1024x1024: 47 s measured at load 9.5, most of it the one encoding).
#[test]
fn a_mobile_sam_checkpoint_loads_and_segments() {
    use candle_nn::{VarBuilder, VarMap};
    use candle_transformers::models::segment_anything::{
        mask_decoder::MaskDecoder, prompt_encoder::PromptEncoder, tiny_vit::tiny_vit_5m,
    };
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("mobile-sam.safetensors");
    let varmap = VarMap::new();
    let vb = VarBuilder::from_varmap(&varmap, candle_core::DType::F32, &Device::Cpu);
    tiny_vit_5m(vb.pp("image_encoder")).unwrap();
    PromptEncoder::new(256, (64, 64), (1024, 1024), 16, vb.pp("prompt_encoder")).unwrap();
    MaskDecoder::new(256, 3, 3, 256, vb.pp("mask_decoder")).unwrap();
    varmap.save(&path).unwrap();
    let sam = SamBuilder::new(&path).build().unwrap();
    assert_eq!(sam.input_size(), 1024);
    assert_eq!(
        ambres_core::roles::Segmenter::name(&sam),
        "candle:mobile-sam"
    );
    let image = scene(40, 30, 0);
    let at = |x, y| SegmentPrompt::new().with_foreground(Point::new(x, y));
    let masks = block_on(sam.segment_checked(&image, &at(10.0, 10.0))).unwrap();
    assert_eq!(masks.len(), 3);
    assert!(masks.iter().all(|m| m.mask().bits().len() == 40 * 30));
    block_on(sam.segment_checked(&image, &at(30.0, 20.0))).unwrap();
    assert_eq!((sam.encoder_runs(), sam.decoder_runs()), (1, 2));
}

/// Prompt coordinates are scaled into the encoder's frame: two plain images of the same colour, 128x64 and
/// 256x128, reach the encoder as the same 256x128 picture, so a point at (30, 20) on the small one and at
/// (60, 40) on the large one must give the decoder the same input and the same scores, and a point moved on
/// one of them must not.
#[test]
fn points_are_scaled_into_the_encoders_frame() {
    let path = require_fixture!(TINY);
    let sam = SamBuilder::new(&path).build().unwrap();
    let plain = |w, h| {
        Arc::new(
            Observation::new(image::RgbImage::from_pixel(w, h, image::Rgb([200, 17, 0]))).unwrap(),
        )
    };
    let (small, large) = (plain(128, 64), plain(256, 128));
    let scores = |image: &Arc<Observation>, x: f32, y: f32| -> Vec<f32> {
        let prompt = SegmentPrompt::new().with_foreground(Point::new(x, y));
        block_on(sam.segment_checked(image, &prompt))
            .unwrap()
            .iter()
            .map(|m| m.score())
            .collect()
    };
    let a = scores(&small, 30.0, 20.0);
    assert_eq!(
        a,
        scores(&large, 60.0, 40.0),
        "the same point in the encoder's frame"
    );
    assert_ne!(a, scores(&large, 40.0, 60.0), "x and y are not swapped");
    assert_ne!(
        a,
        scores(&large, 30.0, 20.0),
        "the small image's point is scaled by 2"
    );
    let boxed = |image: &Arc<Observation>, b: [f32; 4]| {
        let prompt = SegmentPrompt::new().with_box(PixelBox::new(b[0], b[1], b[2], b[3]).unwrap());
        block_on(sam.segment_checked(image, &prompt)).unwrap()[0].score()
    };
    assert_eq!(
        boxed(&small, [10.0, 5.0, 50.0, 30.0]),
        boxed(&large, [20.0, 10.0, 100.0, 60.0]),
        "boxes too"
    );
}
