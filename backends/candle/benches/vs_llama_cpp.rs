//! The candle backend against the llama.cpp backend on the same GGUF, in one process.
//!
//! Two modes:
//! - throughput (default): greedy generation from the same prompt, unconstrained and constrained by the
//!   ambiguity schema, on both backends. Each round runs the four once, interleaved so machine load hits all
//!   alike; the prompt is evaluated once per backend and reused (kept sequence / KV cache), so the figures are
//!   decoding speed. Prints the median tokens/s, candle / llama.cpp (target >= 0.7) and guided / unguided
//!   (target >= 0.98) per backend, and the resident memory each model added when it loaded plus the process
//!   peak.
//! - `--parity`: the 50 tasks of the llama.cpp backend's SmolLM2 test, AmbRes turns 1 (task objects) and 2
//!   (ambiguity verdict), both greedy, on both backends with the same prompt text (llama.cpp's ChatML
//!   rendering); counts the tasks whose two replies are identical, and over the 50 turn-1 prompts the
//!   first-step logits' top-10 agreement and the largest logit difference.
//!
//! - `--parity-self candle|llama.cpp`: the same for one backend against itself evaluating prompts one token
//!   at a time (batch size 1): the noise floor of that backend's kernels.
//!
//!   `--tasks N` runs the first N tasks only.
//! - `--ops`: candle's float operations as the llama module uses them (rotary tables and `rope_i`, the
//!   attention product, `softmax_last_dim`, `silu` times the up projection) against ggml's (`ggml_rope_ext`,
//!   `ggml_mul_mat`, `ggml_soft_max_ext`, `ggml_swiglu_split`, run by the llama.cpp build linked in) on the
//!   same seeded inputs at SmolLM2's shapes: how many output values differ and by how much. Any difference
//!   before a quantized product can flip its 8-bit rounding, so these are where the two backends part.
//! - `--dump DIR`: the first N tasks' turn-1 prompt texts (each backend's rendering), candle's prompt tokens
//!   and both backends' first-step logits, for `scripts/reference_forward.py` (a float64 numpy forward pass
//!   of the same GGUF) to compare against.
//!
//! Settings: `--kv-cache f16|f32` and `--flash-attention auto|on|off` set llama.cpp's context (default here
//! `f32` and `off`: F32 attention like candle's; llama.cpp's own defaults are `f16` and `auto`, which is on
//! for the CPU); `--candle-batch N` sets candle's prompt batch (1 is its batch-invariant mode);
//! `--f32-copy` runs both backends on an F32 copy of the model written to a temporary folder. Why that
//! matters: both backends round each matrix product's input to 8-bit blocks for quantized weights, and that
//! rounding turns float noise of 6e-8 into logit differences of up to 0.7 on SmolLM2 Q4_1 (measured with
//! the reference script), so on quantized files the two can agree only as far as two float32
//! implementations of ggml's arithmetic can; on the F32 copy nothing is rounded to 8 bits.
//!
//! Threads: both backends use the same number, printed first: `--threads N`, else 1 for `--parity`,
//! `--parity-self` and `--dump`, else the number of cores candle counts (`RAYON_NUM_THREADS` when set,
//! otherwise the physical cores). Why 1 for parity: both backends' thread pools spin at a barrier after
//! every operation, and on a shared machine a descheduled worker stalls the other: at load 8 on 2 cores, 2
//! parity tasks took 209 s with 2 threads and 18 s with 1 (results are the same; each output value is
//! computed by one thread either way). candle reads it from
//! `CANDLE_NUM_THREADS`/`RAYON_NUM_THREADS` when its thread pools start, so the bench sets both before
//! loading anything; llama.cpp gets it through `LlamaCppBuilder::with_threads`.
//!
//! Run (SmolLM2 from scripts/fixtures.sh):
//!   cargo bench -p ambres-candle --bench vs_llama_cpp -- [--parity | --parity-self candle|llama.cpp | --dump DIR]
//!   [--tasks N] [--tokens N] [--rounds R] [--threads N] [--model GGUF] [--tokenizer tokenizer.json]
//!   [--own-template] [--llama-template NAME] [--kv-cache f16|f32] [--flash-attention auto|on|off]
//!   [--candle-batch N] [--f32-copy]
//! Gemma 3 (its GGUF has no chat template: candle renders the one in tokenizer_config.json, llama.cpp its
//! built-in `gemma`): `--model …/gemma-3-270m-q4_k_m.gguf --tokenizer …/tokenizers/gemma3/tokenizer.json
//! --own-template --llama-template gemma`.
//! The parity mode needs no release build: `cargo test -p ambres-candle --bench vs_llama_cpp -- --parity`
//! (the test profile optimises candle; llama.cpp is always built optimised).

#[path = "../tests/common/mod.rs"]
mod common;

use std::path::PathBuf;
use std::sync::Arc;
use std::time::Instant;

use ambres_candle::CandleBuilder;
use ambres_core::Error;
use ambres_core::model::{
    ChatReply, ChatRequest, LocalVlm, Message, TokenModel, TokenSession, Vlm,
};
use ambres_core::outputs::{AmbiguityVerdict, SchemaOutput};
use ambres_llama_cpp::{FlashAttention, KvCache, LlamaCppBuilder};

/// llama.cpp's built-in ChatML rendering, so both backends see the same prompt.
const LLAMA_CPP_CHATML: &str = "{% for message in messages %}{{ '<|im_start|>' + message['role'] + '\n' + message['content'] + '<|im_end|>\n' }}{% endfor %}{% if add_generation_prompt %}{{ '<|im_start|>assistant\n' }}{% endif %}";

struct Args {
    parity: Option<Pair>,
    tokens: usize,
    rounds: usize,
    model: PathBuf,
    tokenizer: Option<PathBuf>,
    chatml: bool,
    llama_template: Option<String>,
    tasks: usize,
    threads: Option<usize>,
    dump: Option<PathBuf>,
    kv_cache: KvCache,
    flash_attention: FlashAttention,
    candle_batch: Option<usize>,
    f32_copy: bool,
}

fn parse_args() -> Args {
    let fixtures = std::env::var_os("AMBRES_FIXTURES")
        .map(PathBuf::from)
        .unwrap_or_else(|| {
            PathBuf::from(std::env::var_os("HOME").unwrap_or_default())
                .join(".cache/ambres/fixtures")
        });
    let mut args = Args {
        parity: None,
        tokens: 96,
        rounds: 5,
        model: fixtures.join("models/SmolLM2-135M-Instruct.Q4_1.gguf"),
        tokenizer: None,
        chatml: true,
        llama_template: None,
        tasks: 50,
        threads: None,
        dump: None,
        kv_cache: KvCache::F32,
        flash_attention: FlashAttention::Disabled,
        candle_batch: None,
        f32_copy: false,
    };
    let mut it = std::env::args().skip(1);
    while let Some(flag) = it.next() {
        let mut value = || it.next().unwrap_or_else(|| panic!("{flag} needs a value"));
        match flag.as_str() {
            "--parity" => args.parity = Some(Pair::CandleLlama),
            "--parity-self" => {
                args.parity = Some(match value().as_str() {
                    "candle" => Pair::CandleSelf,
                    "llama.cpp" => Pair::LlamaSelf,
                    other => panic!("--parity-self candle|llama.cpp, not {other}"),
                })
            }
            "--tokens" => args.tokens = value().parse().expect("--tokens N"),
            "--rounds" => args.rounds = value().parse().expect("--rounds R"),
            "--model" => args.model = PathBuf::from(value()),
            "--tokenizer" => args.tokenizer = Some(PathBuf::from(value())),
            "--own-template" => args.chatml = false,
            "--llama-template" => args.llama_template = Some(value()),
            "--tasks" => args.tasks = value().parse().expect("--tasks N"),
            "--threads" => {
                args.threads = Some(
                    value()
                        .parse()
                        .ok()
                        .filter(|&n| n > 0)
                        .expect("--threads N >= 1"),
                )
            }
            "--dump" => args.dump = Some(PathBuf::from(value())),
            "--kv-cache" => {
                args.kv_cache = match value().as_str() {
                    "f16" => KvCache::F16,
                    "f32" => KvCache::F32,
                    other => panic!("--kv-cache f16|f32, not {other}"),
                }
            }
            "--flash-attention" => {
                args.flash_attention = match value().as_str() {
                    "auto" => FlashAttention::Auto,
                    "on" => FlashAttention::Enabled,
                    "off" => FlashAttention::Disabled,
                    other => panic!("--flash-attention auto|on|off, not {other}"),
                }
            }
            "--f32-copy" => args.f32_copy = true,
            "--ops" => {
                ops::compare();
                std::process::exit(0);
            }
            "--candle-batch" => {
                args.candle_batch = Some(value().parse().expect("--candle-batch N"))
            }
            "--bench" => {}
            other => panic!("unknown argument {other}"),
        }
    }
    args
}

/// Resident and peak resident memory of this process in MiB (Linux; 0 elsewhere).
fn memory_mib() -> (f64, f64) {
    let status = std::fs::read_to_string("/proc/self/status").unwrap_or_default();
    let field = |name: &str| {
        status
            .lines()
            .find(|l| l.starts_with(name))
            .and_then(|l| l.split_whitespace().nth(1))
            .and_then(|kb| kb.parse::<f64>().ok())
            .map_or(0.0, |kb| kb / 1024.0)
    };
    (field("VmRSS:"), field("VmHWM:"))
}

fn generated(reply: Result<ChatReply, Error>) -> (usize, String) {
    match reply {
        Ok(r) => (r.generated_tokens().unwrap_or(0), r.into_text()),
        Err(Error::Truncated {
            max_tokens,
            partial,
            ..
        }) => (max_tokens, partial),
        Err(e) => panic!("generation failed: {e}"),
    }
}

/// One timed generation.
type Run<'a> = dyn Fn() -> Result<ChatReply, Error> + 'a;

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}

fn main() {
    let mut args = parse_args();
    if args.threads.is_none() && (args.parity.is_some() || args.dump.is_some()) {
        args.threads = Some(1);
    }
    // Kept until the end of main: the F32 copy lives in it.
    let scratch = tempfile::tempdir().unwrap();
    if args.f32_copy {
        let copy = scratch.path().join("f32-copy.gguf");
        common::rewrite_gguf(&args.model, &copy, &|_, t| Some(t));
        println!("F32 copy of {}", args.model.display());
        args.model = copy;
    }
    if let Some(n) = args.threads {
        // SAFETY: no other thread runs yet (nothing is loaded; candle's pools start on first use).
        unsafe {
            std::env::set_var("CANDLE_NUM_THREADS", n.to_string());
            std::env::set_var("RAYON_NUM_THREADS", n.to_string());
        }
    }
    // candle's product pool reads CANDLE_NUM_THREADS first, then what `get_num_threads` reads.
    let threads = args
        .threads
        .or_else(|| std::env::var("CANDLE_NUM_THREADS").ok()?.parse().ok())
        .unwrap_or_else(candle_core::utils::get_num_threads);
    println!("threads: candle {threads}, llama.cpp {threads}");
    let (rss0, _) = memory_mib();
    let candle_builder = || {
        // Cut kept sequences as llama.cpp does, so both evaluate the same positions in the same batches.
        let mut builder = CandleBuilder::new(&args.model).with_cut_kv_cache(true);
        if args.chatml {
            builder = builder.with_chat_template(LLAMA_CPP_CHATML);
        }
        if let Some(t) = &args.tokenizer {
            builder = builder.with_tokenizer(t);
        }
        if let Some(n) = args.candle_batch {
            builder = builder.with_batch_size(n);
        }
        builder
    };
    let llama_builder = || {
        let builder = LlamaCppBuilder::new(&args.model)
            .with_context_size(2048)
            .with_threads(u32::try_from(threads).expect("--threads fits u32"))
            .with_kv_cache(args.kv_cache)
            .with_flash_attention(args.flash_attention);
        match &args.llama_template {
            Some(t) => builder.with_chat_template(t),
            None => builder,
        }
    };
    let candle = candle_builder()
        .build()
        .expect("the model loads with candle");
    let (rss1, _) = memory_mib();
    let llama = llama_builder()
        .build()
        .expect("the model loads with llama.cpp");
    let (rss2, _) = memory_mib();
    println!(
        "model {} | candle added {:.0} MiB resident, llama.cpp {:.0} MiB",
        args.model.display(),
        rss1 - rss0,
        rss2 - rss1
    );
    if let Some(dir) = &args.dump {
        dump(dir, &candle, &llama, args.tasks);
        return;
    }
    match args.parity {
        None => throughput(&args, candle, llama),
        Some(Pair::CandleLlama) => parity(("candle", candle), ("llama.cpp", llama), args.tasks),
        // The noise floor of each backend: its prompt evaluated in batches of 512 against one token at a
        // time (same weights, same kernels, only the summation order differs).
        Some(Pair::CandleSelf) => parity(
            ("candle", candle),
            (
                "candle, batch 1",
                candle_builder().with_batch_size(1).build().unwrap(),
            ),
            args.tasks,
        ),
        Some(Pair::LlamaSelf) => parity(
            ("llama.cpp", llama),
            (
                "llama.cpp, batch 1",
                llama_builder().with_batch_size(1).build().unwrap(),
            ),
            args.tasks,
        ),
    }
    let (rss, peak) = memory_mib();
    println!("process resident {rss:.0} MiB, peak {peak:.0} MiB");
}

/// The two ends of a parity run.
#[derive(Clone, Copy)]
enum Pair {
    /// candle against llama.cpp.
    CandleLlama,
    /// candle, prompts in batches, against candle, prompts one token at a time.
    CandleSelf,
    /// The same for llama.cpp.
    LlamaSelf,
}

fn parity<A: TokenModel, B: TokenModel>(
    (a_name, a): (&str, A),
    (b_name, b): (&str, B),
    count: usize,
) {
    let (a, b) = (Arc::new(a), Arc::new(b));
    let (av, bv) = (LocalVlm::new(Arc::clone(&a)), LocalVlm::new(Arc::clone(&b)));
    let (mut same, mut same1, mut top10_same, mut top1_same, mut worst) = (0, 0, 0, 0, 0.0f32);
    let mut all = ambres_test_support::tabletop::tasks();
    all.truncate(count);
    let started = Instant::now();
    println!("parity: {a_name} against {b_name}");
    for (i, (scene, task)) in all.iter().enumerate() {
        let messages = vec![ambres_test_support::tabletop::first_message(scene, task)];
        {
            let x = a.start(&messages).unwrap().logits().unwrap().to_vec();
            let y = b.start(&messages).unwrap().logits().unwrap().to_vec();
            let top = |v: &[f32]| {
                let mut ids: Vec<usize> = (0..v.len()).collect();
                ids.sort_by(|&p, &q| v[q].total_cmp(&v[p]).then(p.cmp(&q)));
                ids.truncate(10);
                ids
            };
            let (mut tx, mut ty) = (top(&x), top(&y));
            top1_same += usize::from(tx[0] == ty[0]);
            tx.sort_unstable();
            ty.sort_unstable();
            top10_same += usize::from(tx == ty);
            let diff = x
                .iter()
                .zip(&y)
                .map(|(p, q)| (p - q).abs())
                .fold(0.0f32, f32::max);
            worst = worst.max(diff);
        }
        let ground = ambres_test_support::tabletop::turn1(messages.clone());
        let (_, a1) = generated(av.generate(&ground));
        let (_, b1) = generated(bv.generate(&ground));
        let verdict = ambres_test_support::tabletop::turn2(messages, &a1);
        let (_, a2) = generated(av.generate(&verdict));
        let (_, b2) = generated(bv.generate(&verdict));
        let ok = a1 == b1 && a2 == b2;
        same += usize::from(ok);
        same1 += usize::from(a1 == b1);
        if !ok {
            let (turn, common) = if a1 == b1 {
                (2, common_prefix_chars(&a2, &b2))
            } else {
                (1, common_prefix_chars(&a1, &b1))
            };
            println!(
                "task {i} {task:?} differs (turn {turn}, after {common} characters):\n  {a_name:18} {a1} | {a2}\n  \
                 {b_name:18} {b1} | {b2}"
            );
        }
    }
    println!(
        "parity: {same}/{} tasks with identical greedy turns 1 and 2 (turn 1 alone {same1}); first-step top-1 \
         equal {top1_same}/{n}, top-10 sets equal {top10_same}/{n}; largest first-step logit difference \
         {worst:.4} ({:.0} s)",
        all.len(),
        started.elapsed().as_secs_f64(),
        n = all.len()
    );
}

/// `--dump DIR`: for the first `count` tasks' turn-1 prompts, the prompt text each backend renders, candle's
/// prompt tokens (JSON) and each backend's first-step logits (little-endian f32), for a third
/// implementation to compare against (`scripts/reference_forward.py`).
fn dump(
    dir: &std::path::Path,
    candle: &ambres_candle::CandleModel,
    llama: &ambres_llama_cpp::LlamaCppModel,
    count: usize,
) {
    std::fs::create_dir_all(dir).unwrap();
    let write_f32 = |name: String, v: &[f32]| {
        let bytes: Vec<u8> = v.iter().flat_map(|x| x.to_le_bytes()).collect();
        std::fs::write(dir.join(name), bytes).unwrap();
    };
    for (i, (scene, task)) in ambres_test_support::tabletop::tasks()
        .iter()
        .take(count)
        .enumerate()
    {
        let messages = vec![ambres_test_support::tabletop::first_message(scene, task)];
        let text = candle.render_prompt(&messages).unwrap();
        std::fs::write(dir.join(format!("task{i}.candle.txt")), &text).unwrap();
        std::fs::write(
            dir.join(format!("task{i}.llama.txt")),
            llama.render_prompt(&messages).unwrap(),
        )
        .unwrap();
        let tokens = candle.tokenize(&text).unwrap();
        std::fs::write(
            dir.join(format!("task{i}.tokens.json")),
            format!("{tokens:?}"),
        )
        .unwrap();
        write_f32(
            format!("task{i}.candle.f32"),
            candle.start(&messages).unwrap().logits().unwrap(),
        );
        write_f32(
            format!("task{i}.llama.f32"),
            llama.start(&messages).unwrap().logits().unwrap(),
        );
    }
    println!("dumped {count} prompts to {}", dir.display());
}

/// Characters two texts share from their start.
fn common_prefix_chars(a: &str, b: &str) -> usize {
    a.chars().zip(b.chars()).take_while(|(x, y)| x == y).count()
}

const PROMPT: &str = "Objects on the table: red block, blue block, green bowl, yellow bowl.\n\
    TASK DESCRIPTION: Put the block in the bowl. Describe in detail which objects the task refers to and why \
    it may be ambiguous.";

fn throughput(
    args: &Args,
    candle: ambres_candle::CandleModel,
    llama: ambres_llama_cpp::LlamaCppModel,
) {
    let messages = vec![Message::user(PROMPT)];
    let free = ChatRequest::new(messages.clone()).with_max_tokens(args.tokens);
    let guided = ChatRequest::new(messages)
        .with_constraint(AmbiguityVerdict::constraint())
        .with_max_tokens(args.tokens);
    let (cv, lv) = (candle.into_vlm(), llama.into_vlm());
    // Warm up: compiles the index, keeps the prompt's sequence on both sides.
    let warm: Vec<(usize, String)> = [&free, &guided]
        .iter()
        .flat_map(|r| [generated(cv.generate(r)), generated(lv.generate(r))])
        .collect();
    println!("{} tokens at most | {} rounds", args.tokens, args.rounds);
    for (label, (n, text)) in ["candle free", "llama free", "candle guided", "llama guided"]
        .iter()
        .zip(&warm)
    {
        let short: String = text.chars().take(70).collect();
        println!("{label:14} {n:4} tokens: {short:?}");
    }
    let mut rates: [Vec<f64>; 4] = Default::default();
    for _ in 0..args.rounds {
        let runs: [(&Run, usize); 4] = [
            (&|| cv.generate(&free), 0),
            (&|| lv.generate(&free), 1),
            (&|| cv.generate(&guided), 2),
            (&|| lv.generate(&guided), 3),
        ];
        for (run, slot) in runs {
            let t = Instant::now();
            let (n, _) = generated(run());
            rates[slot].push(n as f64 / t.elapsed().as_secs_f64());
        }
    }
    let [cf, lf, cg, lg] = rates.map(median);
    println!("candle    unconstrained {cf:8.1} tokens/s, guided {cg:8.1} tokens/s");
    println!("llama.cpp unconstrained {lf:8.1} tokens/s, guided {lg:8.1} tokens/s");
    println!(
        "candle / llama.cpp: unconstrained {:.2}, guided {:.2} (target >= 0.7)",
        cf / lf,
        cg / lg
    );
    println!(
        "guided / unguided: candle {:.3}, llama.cpp {:.3} (target >= 0.98)",
        cg / cf,
        lg / lf
    );
    let _ = (cv.name(), lv.name());
}

/// `--ops`: candle's float operations against ggml's on the same inputs.
mod ops {
    use candle_core::{DType, Device, Tensor};
    use llama_cpp_sys_2 as sys;

    /// Seeded values in about [-scale, scale].
    fn values(n: usize, seed: u64, scale: f32) -> Vec<f32> {
        let mut state = seed.wrapping_mul(6_364_136_223_846_793_005).wrapping_add(1);
        (0..n)
            .map(|_| {
                state = state
                    .wrapping_mul(6_364_136_223_846_793_005)
                    .wrapping_add(1_442_695_040_888_963_407);
                ((state >> 40) as f32 / (1u64 << 24) as f32 * 2.0 - 1.0) * scale
            })
            .collect()
    }

    /// A ggml context with room for a few tensors of `floats` values.
    struct Ggml(*mut sys::ggml_context);

    impl Ggml {
        fn new(floats: usize) -> Self {
            // SAFETY: a private context; freed on drop.
            unsafe {
                sys::ggml_cpu_init();
                let ctx = sys::ggml_init(sys::ggml_init_params {
                    mem_size: 16 * floats + (8 << 20),
                    mem_buffer: std::ptr::null_mut(),
                    no_alloc: false,
                });
                assert!(!ctx.is_null());
                Ggml(ctx)
            }
        }

        /// An F32 tensor of shape `ne` (ggml's order: fastest first) holding `data`.
        fn tensor(&self, ne: &[i64], data: &[f32]) -> *mut sys::ggml_tensor {
            assert_eq!(ne.iter().product::<i64>() as usize, data.len());
            // SAFETY: the tensor holds `data.len()` floats.
            unsafe {
                let t = match ne {
                    [a] => sys::ggml_new_tensor_1d(self.0, sys::GGML_TYPE_F32, *a),
                    [a, b] => sys::ggml_new_tensor_2d(self.0, sys::GGML_TYPE_F32, *a, *b),
                    [a, b, c] => sys::ggml_new_tensor_3d(self.0, sys::GGML_TYPE_F32, *a, *b, *c),
                    _ => panic!("1 to 3 dimensions"),
                };
                std::ptr::copy_nonoverlapping(data.as_ptr(), sys::ggml_get_data_f32(t), data.len());
                t
            }
        }

        /// Runs the graph of `out` on one thread and returns its `n` values.
        fn compute(&self, out: *mut sys::ggml_tensor, n: usize) -> Vec<f32> {
            // SAFETY: `out` belongs to this context and holds `n` floats.
            unsafe {
                let graph = sys::ggml_new_graph(self.0);
                sys::ggml_build_forward_expand(graph, out);
                sys::ggml_graph_compute_with_ctx(self.0, graph, 1);
                std::slice::from_raw_parts(sys::ggml_get_data_f32(out), n).to_vec()
            }
        }
    }

    impl Drop for Ggml {
        fn drop(&mut self) {
            // SAFETY: created by `ggml_init`, freed once.
            unsafe { sys::ggml_free(self.0) }
        }
    }

    fn report(name: &str, candle: &[f32], ggml: &[f32]) {
        assert_eq!(candle.len(), ggml.len(), "{name}");
        let differing = candle
            .iter()
            .zip(ggml)
            .filter(|(a, b)| a.to_bits() != b.to_bits())
            .count();
        let ulps = candle
            .iter()
            .zip(ggml)
            .map(|(a, b)| (a.to_bits() as i64 - b.to_bits() as i64).unsigned_abs())
            .max()
            .unwrap_or(0);
        let largest = candle
            .iter()
            .zip(ggml)
            .map(|(a, b)| (a - b).abs())
            .fold(0f32, f32::max);
        println!(
            "{name:44} {differing:6} of {:6} values differ (largest {largest:.2e}, {ulps} ulp)",
            candle.len()
        );
    }

    pub(super) fn compare() {
        let device = Device::Cpu;
        let (heads, head_dim, tokens, base) = (9usize, 64usize, 40usize, 100_000f32);
        println!("candle's float operations against ggml's, SmolLM2's shapes ({tokens} positions)");
        // Rotary positions, interleaved pairs (llama): candle-transformers' tables (the llama module's)
        // and `rope_i` against ggml's `rope_ext` in its normal mode.
        let x = values(heads * tokens * head_dim, 1, 3.0);
        let theta: Vec<f32> = (0..head_dim)
            .step_by(2)
            .map(|i| 1f32 / base.powf(i as f32 / head_dim as f32))
            .collect();
        let angles = Tensor::arange(0, tokens as u32, &device)
            .unwrap()
            .to_dtype(DType::F32)
            .unwrap()
            .reshape((tokens, 1))
            .unwrap()
            .matmul(
                &Tensor::new(theta.as_slice(), &device)
                    .unwrap()
                    .reshape((1, head_dim / 2))
                    .unwrap(),
            )
            .unwrap();
        let (cos, sin) = (angles.cos().unwrap(), angles.sin().unwrap());
        // candle: (batch, heads, tokens, head_dim); ggml: ne = (head_dim, heads, tokens).
        let xt = Tensor::from_vec(x.clone(), (1, tokens, heads, head_dim), &device)
            .unwrap()
            .transpose(1, 2)
            .unwrap()
            .contiguous()
            .unwrap();
        let rotated = candle_nn::rotary_emb::rope_i(&xt, &cos, &sin)
            .unwrap()
            .transpose(1, 2)
            .unwrap()
            .flatten_all()
            .unwrap()
            .to_vec1::<f32>()
            .unwrap();
        let g = Ggml::new(x.len() * 4);
        let a = g.tensor(&[head_dim as i64, heads as i64, tokens as i64], &x);
        // SAFETY: an I32 tensor of `tokens` positions in this context.
        let positions = unsafe {
            let p = sys::ggml_new_tensor_1d(g.0, sys::GGML_TYPE_I32, tokens as i64);
            let data = sys::ggml_get_data(p).cast::<i32>();
            for i in 0..tokens {
                *data.add(i) = i as i32;
            }
            p
        };
        // SAFETY: tensors of this context.
        let out = unsafe {
            sys::ggml_rope_ext(
                g.0,
                a,
                positions,
                std::ptr::null_mut(),
                head_dim as i32,
                0,
                8192,
                base,
                1.0,
                0.0,
                1.0,
                32.0,
                1.0,
            )
        };
        report(
            "rope (tables + rope_i vs rope_ext)",
            &rotated,
            &g.compute(out, x.len()),
        );

        // Attention scores for one key/value head: q · kᵀ over head_dim.
        let keys = 37usize;
        let q = values(tokens * head_dim, 2, 2.0);
        let k = values(keys * head_dim, 3, 2.0);
        let qt = Tensor::from_vec(q.clone(), (tokens, head_dim), &device).unwrap();
        let kt = Tensor::from_vec(k.clone(), (keys, head_dim), &device).unwrap();
        let scores = qt
            .matmul(&kt.t().unwrap())
            .unwrap()
            .flatten_all()
            .unwrap()
            .to_vec1::<f32>()
            .unwrap();
        let g = Ggml::new(scores.len() * 4);
        let (a, b) = (
            g.tensor(&[head_dim as i64, keys as i64], &k),
            g.tensor(&[head_dim as i64, tokens as i64], &q),
        );
        // SAFETY: tensors of this context.
        let out = unsafe { sys::ggml_mul_mat(g.0, a, b) };
        report(
            "attention product q·kᵀ (gemm vs mul_mat)",
            &scores,
            &g.compute(out, scores.len()),
        );

        // Softmax over the keys of each row.
        let s = values(tokens * keys, 4, 8.0);
        let ours = candle_nn::ops::softmax_last_dim(
            &Tensor::from_vec(s.clone(), (tokens, keys), &device).unwrap(),
        )
        .unwrap()
        .flatten_all()
        .unwrap()
        .to_vec1::<f32>()
        .unwrap();
        let g = Ggml::new(s.len() * 4);
        let a = g.tensor(&[keys as i64, tokens as i64], &s);
        // SAFETY: a tensor of this context; no mask.
        let out = unsafe { sys::ggml_soft_max_ext(g.0, a, std::ptr::null_mut(), 1.0, 0.0) };
        report(
            "softmax (softmax_last_dim vs soft_max_ext)",
            &ours,
            &g.compute(out, s.len()),
        );

        // Gated feed-forward: silu(gate) · up.
        let width = 1536usize;
        let gate = values(tokens * width, 5, 6.0);
        let up = values(tokens * width, 6, 3.0);
        let gt = Tensor::from_vec(gate.clone(), (tokens, width), &device).unwrap();
        let ut = Tensor::from_vec(up.clone(), (tokens, width), &device).unwrap();
        let ours = (candle_nn::ops::silu(&gt).unwrap() * ut)
            .unwrap()
            .flatten_all()
            .unwrap()
            .to_vec1::<f32>()
            .unwrap();
        let g = Ggml::new(gate.len() * 4);
        let (a, b) = (
            g.tensor(&[width as i64, tokens as i64], &gate),
            g.tensor(&[width as i64, tokens as i64], &up),
        );
        // SAFETY: tensors of this context.
        let out = unsafe { sys::ggml_swiglu_split(g.0, a, b) };
        report(
            "silu(gate)·up (silu vs swiglu_split)",
            &ours,
            &g.compute(out, gate.len()),
        );
    }
}
