//! Generation throughput of the llama.cpp backend against plain `llama-cpp-2`, all in one process.
//!
//! Three ways of generating with SmolLM2-135M-Instruct, greedy, from the same prompt:
//!   (a) ambres: `LocalVlm` over `LlamaCppModel`, unconstrained;
//!   (b) ambres: the same, constrained by the ambiguity schema (the guide masks every step);
//!   (c) plain `llama-cpp-2`: a hand-written decode / greedy-sample loop with no ambres code.
//! Each round runs (a), (b), (c) once, interleaved so machine load hits all three alike; the prompt is
//! evaluated once per way and reused (KV cache) so the figures are decoding speed. Prints the median
//! tokens/s of each and the ratios (targets: (b)/(a) >= 0.98, (a)/(c) >= 0.95).
//!
//! Run (SmolLM2 from scripts/fixtures.sh):
//!   cargo bench -p ambres-llama-cpp --bench throughput -- [--tokens N] [--rounds R] [--threads T]
//! With AVX2/FMA/F16C (use a separate target dir, llama.cpp is rebuilt):
//!   RUSTFLAGS="-C target-feature=+avx2,+fma,+f16c" CARGO_TARGET_DIR=target/avx2 cargo bench -p ambres-llama-cpp --bench throughput

use std::num::NonZeroU32;
use std::path::PathBuf;
use std::sync::Arc;
use std::time::Instant;

use ambres_core::decoding::Constraint;
use ambres_core::model::{ChatRequest, LocalVlm, Message};
use ambres_core::outputs::AMBIGUITY_SCHEMA;
use ambres_llama_cpp::{LlamaCppBuilder, shared_backend};
use llama_cpp_2::context::params::LlamaContextParams;
use llama_cpp_2::llama_batch::LlamaBatch;
use llama_cpp_2::model::LlamaModel;
use llama_cpp_2::model::params::LlamaModelParams;
use llama_cpp_2::sampling::LlamaSampler;

struct Args {
    tokens: usize,
    rounds: usize,
    threads: u32,
    model: PathBuf,
}

fn parse_args() -> Args {
    let fixtures = std::env::var_os("AMBRES_FIXTURES")
        .map(PathBuf::from)
        .unwrap_or_else(|| {
            PathBuf::from(std::env::var_os("HOME").unwrap_or_default())
                .join(".cache/ambres/fixtures")
        });
    let mut args = Args {
        tokens: 96,
        rounds: 5,
        threads: std::thread::available_parallelism().map_or(1, |n| n.get() as u32),
        model: fixtures.join("models/SmolLM2-135M-Instruct.Q4_1.gguf"),
    };
    let mut it = std::env::args().skip(1);
    while let Some(flag) = it.next() {
        let mut value = || it.next().unwrap_or_else(|| panic!("{flag} needs a value"));
        match flag.as_str() {
            "--tokens" => args.tokens = value().parse().expect("--tokens N"),
            "--rounds" => args.rounds = value().parse().expect("--rounds R"),
            "--threads" => args.threads = value().parse().expect("--threads T"),
            "--model" => args.model = PathBuf::from(value()),
            "--bench" => {}
            other => panic!("unknown argument {other}"),
        }
    }
    args
}

const PROMPT: &str = "Objects on the table: red block, blue block, green bowl, yellow bowl.\n\
    TASK DESCRIPTION: Put the block in the bowl. Describe in detail which objects the task refers to and why \
    it may be ambiguous.";

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}

fn main() {
    let args = parse_args();
    let messages = vec![Message::user(PROMPT)];

    // (a) and (b): ambres.
    let ours = LlamaCppBuilder::new(&args.model)
        .threads(args.threads)
        .context_size(1024)
        .build()
        .expect("SmolLM2 loads (run scripts/fixtures.sh)");
    let prompt_text = ours.render_prompt(&messages).unwrap();
    let vlm = LocalVlm::new(Arc::new(ours.clone()));
    let free = ChatRequest::new(messages.clone()).with_max_tokens(args.tokens);
    let schema: serde_json::Value = serde_json::from_str(AMBIGUITY_SCHEMA).unwrap();
    let guided = ChatRequest::new(messages)
        .with_constraint(Constraint::JsonSchema(schema))
        .with_max_tokens(args.tokens);

    // (c): plain llama-cpp-2 (the process's llama.cpp backend is shared; it may be initialised once).
    let backend = shared_backend().unwrap();
    let plain_model =
        LlamaModel::load_from_file(backend, &args.model, &LlamaModelParams::default()).unwrap();
    let params = LlamaContextParams::default()
        .with_n_ctx(NonZeroU32::new(1024))
        .with_n_batch(512)
        .with_n_ubatch(512)
        .with_n_threads(args.threads as i32)
        .with_n_threads_batch(args.threads as i32);
    let mut ctx = plain_model.new_context(backend, params).unwrap();
    let vocab = plain_model.vocab();
    let prompt_tokens = vocab.tokenize(prompt_text.as_bytes(), true, true);
    let n_prompt = prompt_tokens.len() as i32;
    let mut batch = LlamaBatch::new(512, 1);
    for (i, t) in prompt_tokens.iter().enumerate() {
        batch
            .add(*t, i as i32, &[0], i + 1 == prompt_tokens.len())
            .unwrap();
    }
    ctx.decode(&mut batch).unwrap();
    let mut sampler = LlamaSampler::greedy();
    let mut plain = |max: usize| -> (usize, String) {
        // Back to the end of the prompt: drop everything after its second-to-last token and re-decode the
        // last one, as the ambres side does on a fully cached prompt.
        ctx.clear_kv_cache_seq(Some(0), Some(n_prompt as u32 - 1), None)
            .unwrap();
        batch.clear();
        batch
            .add(
                prompt_tokens[prompt_tokens.len() - 1],
                n_prompt - 1,
                &[0],
                true,
            )
            .unwrap();
        ctx.decode(&mut batch).unwrap();
        let mut pos = n_prompt;
        let mut text = Vec::new();
        let mut n = 0;
        while n < max {
            let token = sampler.sample(&ctx, -1);
            if vocab.is_eog(token) {
                break;
            }
            vocab.token_to_piece_into(token, &mut text, false, None);
            n += 1;
            batch.clear();
            batch.add(token, pos, &[0], true).unwrap();
            ctx.decode(&mut batch).unwrap();
            pos += 1;
        }
        (n, String::from_utf8_lossy(&text).into_owned())
    };

    // Warm up: compiles the schema's index, fills the caches, checks (a) and (c) agree.
    let warm_a = vlm.generate(&free).unwrap();
    let warm_b = vlm.generate(&guided).unwrap();
    let (warm_n, warm_c) = plain(args.tokens);
    println!(
        "model {} | {} threads | up to {} tokens | {} rounds",
        args.model.display(),
        args.threads,
        args.tokens,
        args.rounds
    );
    println!(
        "(a) {} tokens: {:?}",
        warm_a.generated_tokens,
        truncate(&warm_a.text)
    );
    println!(
        "(b) {} tokens: {:?}",
        warm_b.generated_tokens,
        truncate(&warm_b.text)
    );
    println!("(c) {warm_n} tokens: {:?}", truncate(&warm_c));
    if warm_a.text != warm_c {
        println!("note: (a) and (c) differ in text (float summation order); counts are per run");
    }

    let (mut ra, mut rb, mut rc) = (Vec::new(), Vec::new(), Vec::new());
    for _ in 0..args.rounds {
        let t = Instant::now();
        let a = vlm.generate(&free).unwrap();
        ra.push(a.generated_tokens as f64 / t.elapsed().as_secs_f64());
        let t = Instant::now();
        let b = vlm.generate(&guided).unwrap();
        rb.push(b.generated_tokens as f64 / t.elapsed().as_secs_f64());
        let t = Instant::now();
        let (n, _) = plain(args.tokens);
        rc.push(n as f64 / t.elapsed().as_secs_f64());
    }
    let (a, b, c) = (median(ra), median(rb), median(rc));
    println!("(a) ambres unconstrained      {a:8.1} tokens/s");
    println!("(b) ambres ambiguity schema   {b:8.1} tokens/s");
    println!("(c) plain llama-cpp-2         {c:8.1} tokens/s");
    println!("(b)/(a) = {:.3}   (target >= 0.98)", b / a);
    println!("(a)/(c) = {:.3}   (target >= 0.95)", a / c);
}

fn truncate(text: &str) -> String {
    text.chars().take(80).collect()
}
