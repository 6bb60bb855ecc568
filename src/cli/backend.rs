//! Choosing the backend at run time: `--backend NAME` (default `mock`) and each backend's own options.
//!
//! To add a backend: give it its options in [`BackendArgs`] (each behind its `#[cfg(feature = …)]`), its
//! name in [`COMPILED_IN`], and one match arm in [`BackendArgs::build`] behind the same `cfg`.

use std::path::{Path, PathBuf};
use std::sync::Arc;

use ambres::model::Vlm;
use ambres::scene::Observation;

use super::CliError;

/// The sidecar annotation of an image, as `ambres demo` and `ambres dataset generate` write it:
/// `scene.png` → `scene.annotation.json`.
pub fn sidecar(image: &Path) -> PathBuf {
    image.with_extension("annotation.json")
}

/// The backends compiled into this binary, in the order `--help` and errors list them.
pub const COMPILED_IN: &[&str] = &[
    #[cfg(feature = "mock")]
    "mock",
    #[cfg(feature = "llama-cpp")]
    "llama-cpp",
    #[cfg(feature = "http")]
    "http",
    #[cfg(feature = "candle")]
    "candle",
    #[cfg(feature = "ort")]
    "ort",
];

/// The compiled-in backends as a comma-separated list (`none` when there are none).
fn compiled_in() -> String {
    if COMPILED_IN.is_empty() {
        "none".to_owned()
    } else {
        COMPILED_IN.join(", ")
    }
}

fn backend_help() -> String {
    format!(
        "The backend that runs the model; compiled in: {}",
        compiled_in()
    )
}

/// Which backend answers, and its options (flatten this into a subcommand's arguments).
#[derive(Debug, Clone, clap::Args)]
pub struct BackendArgs {
    /// The backend that runs the model (the help lists the compiled-in ones).
    #[arg(long, value_name = "NAME", default_value = "mock", help = backend_help())]
    pub backend: String,

    /// mock: the scene annotation (JSON) the oracle answers from; default: the image's sidecar
    /// `NAME.annotation.json`, which `ambres demo` writes next to its scene image.
    #[cfg(feature = "mock")]
    #[arg(long, value_name = "FILE")]
    pub annotation: Option<PathBuf>,

    /// llama-cpp, candle: the GGUF language model to run (candle also: a LLaVA-1.5 llava-hf or Qwen3-VL
    /// folder); ort: the model folder in the ONNX export layout (onnx/vision_encoder.onnx, embed_tokens.onnx,
    /// decoder_model_merged.onnx, tokenizer.json, configs).
    #[cfg(any(feature = "llama-cpp", feature = "candle", feature = "ort"))]
    #[arg(long, value_name = "PATH")]
    pub model: Option<PathBuf>,

    /// llama-cpp: the multimodal projector GGUF (`mmproj`) that lets the model see images.
    #[cfg(feature = "llama-cpp")]
    #[arg(long, value_name = "GGUF")]
    pub mmproj: Option<PathBuf>,

    /// llama-cpp, ort: CPU threads (default: all cores).
    #[cfg(any(feature = "llama-cpp", feature = "ort"))]
    #[arg(long, value_name = "N")]
    pub threads: Option<u32>,

    /// llama-cpp: a LoRA adapter GGUF (from llama.cpp's convert_lora_to_gguf.py) and its scale (default 1),
    /// e.g. `--lora ambres-lora.gguf:0.8`.
    #[cfg(feature = "llama-cpp")]
    #[arg(long, value_name = "GGUF[:SCALE]", value_parser = ambres::llama_cpp::parse_lora_arg)]
    pub lora: Vec<(PathBuf, f32)>,

    /// llama-cpp, candle, ort: context size in tokens (default: 4096 for llama-cpp and candle; ort: the
    /// model's `max_position_embeddings`).
    #[cfg(any(feature = "llama-cpp", feature = "candle", feature = "ort"))]
    #[arg(long, value_name = "TOKENS", value_parser = clap::value_parser!(u32).range(1..))]
    pub ctx: Option<u32>,

    /// candle: the model's Hugging Face tokenizer.json (needed for SentencePiece GGUFs such as Gemma's;
    /// default: the byte-level BPE vocabulary in the GGUF).
    #[cfg(feature = "candle")]
    #[arg(long, value_name = "FILE")]
    pub tokenizer: Option<PathBuf>,

    /// http: the server's OpenAI API root, e.g. http://localhost:8000/v1 (default: $AMBRES_HTTP_BASE_URL).
    #[cfg(feature = "http")]
    #[arg(long, value_name = "URL")]
    pub base_url: Option<String>,

    /// http: the environment variable holding the API key (keys never go on the command line).
    #[cfg(feature = "http")]
    #[arg(long, value_name = "VAR", default_value = ambres::http::ENV_API_KEY)]
    pub api_key_env: String,

    /// http: the model name as the server knows it (default: $AMBRES_HTTP_MODEL, else the first listed).
    #[cfg(feature = "http")]
    #[arg(long, value_name = "NAME")]
    pub model_name: Option<String>,

    /// http: auto, openai, vllm, vllm-legacy, llama-server or ollama (default: $AMBRES_HTTP_SERVER_KIND,
    /// else auto-detected).
    #[cfg(feature = "http")]
    #[arg(long, value_name = "KIND")]
    pub server_kind: Option<String>,
}

/// What the chosen backend may need to know about the request.
#[derive(Debug, Clone, Copy)]
#[cfg_attr(not(feature = "mock"), allow(dead_code))]
pub struct Scene<'a> {
    /// The image the dialogue is about.
    pub observation: &'a Arc<Observation>,
    /// Where it was read from, when it came from a file.
    pub image_path: Option<&'a Path>,
    /// Its annotation, when the caller already has one (the demo's generated scene).
    pub annotation: Option<&'a ambres::dataset::SceneAnnotation>,
}

impl BackendArgs {
    /// Refuses (exit code 2) options that would be accepted and ignored: another backend's options, and
    /// `--annotation` on a command that does not read it (`reads_annotation` false: `demo` makes its
    /// own scene, `eval` reads the dataset's annotations).
    pub fn check_options_used(&self, reads_annotation: bool) -> Result<(), CliError> {
        // Each option given, and the backends that read it.
        #[cfg_attr(
            not(any(
                feature = "mock",
                feature = "llama-cpp",
                feature = "candle",
                feature = "ort",
                feature = "http"
            )),
            allow(unused_mut)
        )]
        let mut given: Vec<(&str, &[&str])> = Vec::new();
        #[cfg(feature = "mock")]
        if self.annotation.is_some() {
            if !reads_annotation {
                return Err(CliError::refused(anyhow::anyhow!(
                    "--annotation is not read by this command (it is for `ask --backend mock`)"
                )));
            }
            given.push(("--annotation", &["mock"]));
        }
        #[cfg(any(feature = "llama-cpp", feature = "candle", feature = "ort"))]
        if self.model.is_some() {
            given.push(("--model", &["llama-cpp", "candle", "ort"]));
        }
        #[cfg(any(feature = "llama-cpp", feature = "candle", feature = "ort"))]
        if self.ctx.is_some() {
            given.push(("--ctx", &["llama-cpp", "candle", "ort"]));
        }
        #[cfg(feature = "llama-cpp")]
        if self.mmproj.is_some() {
            given.push(("--mmproj", &["llama-cpp"]));
        }
        #[cfg(any(feature = "llama-cpp", feature = "ort"))]
        if self.threads.is_some() {
            given.push(("--threads", &["llama-cpp", "ort"]));
        }
        #[cfg(feature = "http")]
        for (set, name) in [
            (self.base_url.is_some(), "--base-url"),
            (self.model_name.is_some(), "--model-name"),
            (self.server_kind.is_some(), "--server-kind"),
        ] {
            if set {
                given.push((name, &["http"]));
            }
        }
        let _ = reads_annotation;
        match given
            .iter()
            .find(|(_, backends)| !backends.contains(&self.backend.as_str()))
        {
            Some((option, backends)) => Err(CliError::refused(anyhow::anyhow!(
                "{option} is an option of the {} backend, not of `--backend {}`; drop it or \
                 pass --backend {}",
                backends.join(" or "),
                self.backend,
                backends[0]
            ))),
            None => Ok(()),
        }
    }

    /// Builds the chosen backend for `scene`. An unknown name is refused (exit code 2) with the list of
    /// compiled-in backends.
    #[cfg_attr(not(feature = "mock"), allow(unused_variables))]
    pub fn build(&self, scene: Scene<'_>) -> Result<Arc<dyn Vlm>, CliError> {
        match self.backend.as_str() {
            #[cfg(feature = "mock")]
            "mock" => mock::build(self, scene),
            #[cfg(feature = "llama-cpp")]
            "llama-cpp" => llama_cpp::build(self),
            #[cfg(feature = "http")]
            "http" => http::build(self),
            #[cfg(feature = "candle")]
            "candle" => candle::build(self),
            #[cfg(feature = "ort")]
            "ort" => ort::build(self),
            other => Err(CliError::refused(anyhow::anyhow!(
                "unknown backend `{other}`; compiled in: {}",
                compiled_in()
            ))),
        }
    }
}

#[cfg(feature = "http")]
mod http {
    use std::sync::Arc;

    use ambres::http::{ApiKey, ENV_API_KEY, HttpVlmBuilder, ServerKind};
    use ambres::model::Vlm;

    use super::{BackendArgs, CliError};

    /// An OpenAI-compatible server: the `AMBRES_HTTP_*` settings, overridden by the options. The client's
    /// own request limit is raised so that the caller's concurrency (`eval --concurrency`) governs. What
    /// was not configured (kind, model, log-probabilities) is detected now, so the roles see the server's
    /// real capabilities (KnowNo's log-probabilities, the point regex on vLLM) from the start.
    pub fn build(args: &BackendArgs) -> Result<Arc<dyn Vlm>, CliError> {
        let mut builder = HttpVlmBuilder::from_env()
            .map_err(CliError::refused)?
            .with_max_concurrent(256);
        if let Some(url) = &args.base_url {
            builder = builder.with_base_url(url);
        }
        match std::env::var(&args.api_key_env) {
            Ok(key) if !key.trim().is_empty() => {
                builder = builder.with_api_key(ApiKey::new(key.trim()));
            }
            _ if args.api_key_env != ENV_API_KEY => {
                return Err(CliError::refused(ambres::Error::config(format!(
                    "--api-key-env names {}, which is not set",
                    args.api_key_env
                ))));
            }
            _ => {}
        }
        if let Some(model) = &args.model_name {
            builder = builder.with_model(model);
        }
        if let Some(kind) = &args.server_kind {
            builder = builder
                .with_server_kind(ServerKind::parse_setting(kind).map_err(CliError::refused)?);
        }
        let vlm = super::super::runtime()?.block_on(builder.connect())?;
        Ok(Arc::new(vlm))
    }
}

#[cfg(feature = "mock")]
mod mock {
    use std::path::Path;
    use std::sync::Arc;

    use ambres::dataset::SceneAnnotation;
    use ambres::mock::SceneOracle;
    use ambres::model::Vlm;
    use anyhow::Context;

    use super::{BackendArgs, CliError, Scene};

    /// The scene oracle behind the real guided-decoding loop, answering from the scene's annotation:
    /// the one given, else `--annotation`, else the image's sidecar, else a refusal saying how to give one.
    pub fn build(args: &BackendArgs, scene: Scene<'_>) -> Result<Arc<dyn Vlm>, CliError> {
        let annotation = match (scene.annotation, &args.annotation) {
            (Some(annotation), _) => annotation.clone(),
            (None, Some(path)) => read(path)?,
            (None, None) => match scene.image_path.map(super::sidecar).filter(|p| p.exists()) {
                Some(path) => read(&path)?,
                None => {
                    return Err(CliError::refused(ambres::Error::config(
                        "the mock backend answers from a scene annotation and has none for this image: pass \
                         --annotation FILE (`ambres demo` writes one next to its scene image as \
                         NAME.annotation.json)",
                    )));
                }
            },
        };
        annotation
            .check_image(scene.observation.image())
            .map_err(|e| {
                CliError::refused(anyhow::anyhow!(
                    "{e}; pass the annotation written with this image (--annotation FILE)"
                ))
            })?;
        Ok(Arc::new(
            SceneOracle::new(annotation).into_model().into_vlm(),
        ))
    }

    /// Reads an annotation under the input size limit and checks its contents.
    fn read(path: &Path) -> Result<SceneAnnotation, CliError> {
        let text = crate::cli::read_input_text(path)?;
        let annotation: SceneAnnotation = serde_json::from_str(&text)
            .with_context(|| format!("{} is not a scene annotation", path.display()))
            .map_err(CliError::refused)?;
        annotation
            .check()
            .with_context(|| format!("{} is not a valid scene annotation", path.display()))
            .map_err(CliError::refused)?;
        Ok(annotation)
    }
}

#[cfg(feature = "llama-cpp")]
mod llama_cpp {
    use std::sync::Arc;

    use ambres::llama_cpp::LlamaCppBuilder;
    use ambres::model::Vlm;

    use super::{BackendArgs, CliError};

    /// A GGUF model (and projector) loaded with llama.cpp, in core's guided-decoding loop.
    pub fn build(args: &BackendArgs) -> Result<Arc<dyn Vlm>, CliError> {
        let model = args.model.as_ref().ok_or_else(|| {
            CliError::refused(ambres::Error::config(
                "the llama-cpp backend needs --model FILE.gguf (and --mmproj FILE.gguf for images)",
            ))
        })?;
        // Without --ctx the builder's default (DEFAULT_CONTEXT_SIZE) is the context.
        let mut builder = LlamaCppBuilder::new(model);
        if let Some(ctx) = args.ctx {
            builder = builder.with_context_size(ctx);
        }
        if let Some(mmproj) = &args.mmproj {
            builder = builder.with_mmproj(mmproj);
        }
        if let Some(threads) = args.threads {
            builder = builder.with_threads(threads);
        }
        for (path, scale) in &args.lora {
            builder = builder.with_lora(path, *scale);
        }
        let model = builder.build().map_err(CliError::refused)?;
        Ok(Arc::new(model.into_vlm()))
    }
}

#[cfg(feature = "candle")]
mod candle {
    use std::sync::Arc;

    use ambres::candle::{CandleBuilder, LlavaBuilder, QwenVlBuilder, VlmFamily, vlm_family};
    use ambres::model::Vlm;

    use super::{BackendArgs, CliError};

    /// A GGUF text model, or a vision-language folder (`--model DIR`: LLaVA-1.5 in the llava-hf layout or
    /// Qwen3-VL, by config.json's `model_type`), loaded with candle, in core's guided-decoding loop.
    pub fn build(args: &BackendArgs) -> Result<Arc<dyn Vlm>, CliError> {
        let model = args.model.as_ref().ok_or_else(|| {
            CliError::refused(ambres::Error::config(
                "the candle backend needs --model FILE.gguf (and --tokenizer tokenizer.json for \
                 SentencePiece models) or --model DIR, a LLaVA-1.5 (llava-hf) or Qwen3-VL folder",
            ))
        })?;
        if model.is_dir() {
            if args.tokenizer.is_some() {
                return Err(CliError::refused(ambres::Error::config(
                    "--tokenizer is for GGUF models; a model folder has its own tokenizer.json",
                )));
            }
            // The loader from config.json's model_type; without --ctx the folder's
            // max_position_embeddings is the context.
            let ctx = args.ctx.map(|c| c as usize);
            return match vlm_family(model).map_err(CliError::refused)? {
                VlmFamily::Qwen3Vl => {
                    let mut builder = QwenVlBuilder::new(model);
                    if let Some(ctx) = ctx {
                        builder = builder.with_context_size(ctx);
                    }
                    let model = builder.build().map_err(CliError::refused)?;
                    Ok(Arc::new(model.into_vlm()))
                }
                VlmFamily::Llava => {
                    let mut builder = LlavaBuilder::new(model);
                    if let Some(ctx) = ctx {
                        builder = builder.with_context_size(ctx);
                    }
                    let model = builder.build().map_err(CliError::refused)?;
                    Ok(Arc::new(model.into_vlm()))
                }
            };
        }
        // Without --ctx the builder's default (DEFAULT_CONTEXT_SIZE) is the context.
        let mut builder = CandleBuilder::new(model);
        if let Some(ctx) = args.ctx {
            builder = builder.with_context_size(ctx as usize);
        }
        if let Some(tokenizer) = &args.tokenizer {
            builder = builder.with_tokenizer(tokenizer);
        }
        let model = builder.build().map_err(CliError::refused)?;
        Ok(Arc::new(model.into_vlm()))
    }
}

#[cfg(feature = "ort")]
mod ort {
    use std::sync::Arc;

    use ambres::model::Vlm;
    use ambres::ort::OrtVlmBuilder;

    use super::{BackendArgs, CliError};

    /// A model folder in the ONNX export layout, run with ONNX Runtime, in core's guided-decoding loop.
    pub fn build(args: &BackendArgs) -> Result<Arc<dyn Vlm>, CliError> {
        let dir = args.model.as_ref().ok_or_else(|| {
            CliError::refused(ambres::Error::config(
                "the ort backend needs --model DIR, a folder in the ONNX export layout (onnx/vision_encoder.onnx, \
                 onnx/embed_tokens.onnx, onnx/decoder_model_merged.onnx, tokenizer.json and its configs)",
            ))
        })?;
        let mut builder = OrtVlmBuilder::new(dir);
        if let Some(threads) = args.threads {
            builder = builder.with_threads(threads as usize);
        }
        if let Some(ctx) = args.ctx {
            builder = builder.with_context_size(ctx as usize);
        }
        let model = builder.build().map_err(CliError::refused)?;
        Ok(Arc::new(model.into_vlm()))
    }
}
