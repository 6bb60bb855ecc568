//! The whole SchemaStore corpus at Qwen3's 151,669-token vocabulary: every schema compiled into a token
//! index, every instance tokenized with the real tokenizer and walked token by token through a guide, with
//! llguidance on the same cases and the same token ids when its Python package is installed.
//!
//! Prints, for ambres and llguidance side by side: schemas passing (compiled, every valid instance
//! accepted, every invalid one rejected), refused, valid instances rejected, invalid ones accepted, and
//! time to first mask (index build, or llguidance's matcher, plus the first mask) percentiles; for ambres
//! also the refusals by reason, the cost of an `advance` on a state no guide visited yet (a lazy mask) and
//! on a visited one, the index memory after the walks, and the three compile-time blow-ups of issue 14.
//!
//! Run: `cargo run --release -p ambres-bench --example schemastore_bench` (`-- --stride N` for one schema
//! in N, `-- --blow-ups` for the blow-ups alone, `-- --refusals` for schema → regex alone with each refusal's error, `-- --regex NAME` for that schema's regex, `-- --first-masks` for the time to
//! first mask alone, by phase, with the slowest schemas, `-- --first-masks --only NAME` for one schema, `-- --first-masks --band 40 60 --repeat 20` to build the schemas between two percentiles again and again, for a profile). Needs `bash scripts/fixtures.sh` (tokenizer, converted instances) and the corpus at
//! `../shared/schemastore`; llguidance comes from `$AMBRES_CACHE/llguidance-venv` (`python3 -m venv` it and
//! `pip install llguidance`), skipped when absent. Labels are the `jsonschema` crate's.

use std::collections::BTreeMap;
use std::io::Write;
use std::path::PathBuf;
use std::sync::Arc;
use std::time::{Duration, Instant};

use ambres_core::decoding::{
    CompileOptions, Constraint, Guide, TokenIndex, Vocabulary, constraint_to_regex,
};
use serde_json::json;

#[path = "../tests/schemastore/mod.rs"]
mod schemastore;

use schemastore::{Corpus, percentile};

type BoxResult<T> = Result<T, Box<dyn std::error::Error>>;

/// Qwen3's `<|im_end|>`.
const QWEN3_EOS: u32 = 151_645;

#[derive(Default)]
struct Totals {
    schemas: usize,
    passing: usize,
    refused: usize,
    valid_rejected: usize,
    invalid_accepted: usize,
    first_masks: Vec<Duration>,
}

impl Totals {
    fn row(&self, label: &str) -> String {
        let mut sorted = self.first_masks.clone();
        sorted.sort();
        let p = |q| format_ms(percentile(&sorted, q));
        format!(
            "| {label} | {} / {} | {} | {} | {} | {} / {} / {} / {} |",
            self.passing,
            self.schemas,
            self.refused,
            self.valid_rejected,
            self.invalid_accepted,
            p(50.0),
            p(90.0),
            p(99.0),
            p(100.0)
        )
    }
}

fn format_ms(d: Duration) -> String {
    let ms = d.as_secs_f64() * 1000.0;
    if ms < 1.0 {
        format!("{ms:.3} ms")
    } else if ms < 100.0 {
        format!("{ms:.1} ms")
    } else {
        format!("{ms:.0} ms")
    }
}

/// p50, p90, p99 and the largest of `values` (milliseconds), nearest rank; 0 for none.
fn quantiles_ms(mut values: Vec<f64>) -> String {
    values.sort_by(f64::total_cmp);
    let q = |q: f64| {
        values
            .get(((q / 100.0) * values.len().saturating_sub(1) as f64).round() as usize)
            .copied()
            .unwrap_or(0.0)
    };
    format!(
        "p50 {:.2} ms p90 {:.2} ms p99 {:.2} ms max {:.2} ms",
        q(50.0),
        q(90.0),
        q(99.0),
        q(100.0)
    )
}

fn main() -> BoxResult<()> {
    let args: Vec<String> = std::env::args().collect();
    let stride = args
        .iter()
        .position(|a| a == "--stride")
        .and_then(|i| args.get(i + 1))
        .map(|s| s.parse::<usize>())
        .transpose()?
        .unwrap_or(1);
    let cache = std::env::var_os("AMBRES_CACHE")
        .map(PathBuf::from)
        .or_else(|| std::env::var_os("HOME").map(|h| PathBuf::from(h).join(".cache/ambres")))
        .ok_or("no $AMBRES_CACHE or $HOME")?;
    let fixtures = std::env::var_os("AMBRES_FIXTURES")
        .map(PathBuf::from)
        .unwrap_or_else(|| cache.join("fixtures"));
    let tokenizer_path = fixtures.join("tokenizers/qwen3/tokenizer.json");
    let corpus = Corpus::locate().ok_or_else(|| format!("no corpus: {}", Corpus::expected_at()))?;
    let vocabulary = Arc::new(Vocabulary::from_tokenizer_json_path(&tokenizer_path)?);
    let tokenizer = tokenizers::Tokenizer::from_file(&tokenizer_path)
        .map_err(|e| format!("loading {}: {e}", tokenizer_path.display()))?;
    let encode = |text: &str| -> Vec<u32> {
        tokenizer
            .encode(text, false)
            .map(|e| e.get_ids().to_vec())
            .unwrap_or_default()
    };
    let options = CompileOptions::default();
    if args.iter().any(|a| a == "--blow-ups") {
        blow_ups(&vocabulary, &options);
        return Ok(());
    }
    if args.iter().any(|a| a == "--refusals") {
        return refusals(&corpus, stride, &options);
    }
    if let Some(name) = args
        .iter()
        .position(|a| a == "--regex")
        .and_then(|i| args.get(i + 1))
    {
        // `--regex NAME`: that schema's regex, to read what the compiler writes.
        let case = corpus.case(name)?;
        let case_options = schemastore::options_for(&case, &options);
        println!(
            "{}",
            constraint_to_regex(&Constraint::JsonSchema(case.schema), &case_options)?
        );
        return Ok(());
    }
    if args.iter().any(|a| a == "--first-masks") {
        return first_masks(&corpus, stride, &vocabulary, &options);
    }
    println!(
        "SchemaStore corpus, Qwen3 vocabulary ({} tokens), one schema in {stride}",
        vocabulary.len()
    );

    let mut ours = Totals::default();
    let mut reasons: BTreeMap<String, usize> = BTreeMap::new();
    let mut first_visit: Vec<Duration> = Vec::new();
    let mut cached: Vec<Duration> = Vec::new();
    let mut index_bytes: Vec<usize> = Vec::new();
    let mut regex_times: Vec<Duration> = Vec::new();
    let mut lazy_dfas = 0usize;
    // Per compiled schema: (regex → DFA, the first mask's walk and the rest) in ms.
    let mut phases: Vec<(f64, f64)> = Vec::new();
    let mut disagreements = 0usize;
    let llg_cases = tempfile_path("schemastore-llguidance-cases.jsonl");
    let mut llg_input = std::fs::File::create(&llg_cases)?;
    let started = Instant::now();
    for name in corpus.names().into_iter().step_by(stride) {
        let case = match corpus.case(&name) {
            Ok(case) => case,
            Err(reason) => {
                println!("skipped {name}: {reason}");
                continue;
            }
        };
        ours.schemas += 1;
        disagreements += case
            .instances
            .iter()
            .filter(|i| i.valid != i.folder_valid)
            .count();
        let tokens: Vec<Vec<u32>> = case.instances.iter().map(|i| encode(&i.text)).collect();
        let outcome = schemastore::run(&case, &vocabulary, &options, &encode);
        if outcome.outcome == "compiled" {
            ours.passing += usize::from(!outcome.marks.contains('f'));
            ours.first_masks.extend(outcome.first_mask);
            index_bytes.push(outcome.index_bytes);
            // The schema → regex part of the first mask.
            let case_options = schemastore::options_for(&case, &options);
            let constraint = Constraint::JsonSchema(case.schema.clone());
            let t = Instant::now();
            std::hint::black_box(constraint_to_regex(&constraint, &case_options)?);
            regex_times.push(t.elapsed());
            // Advances on a fresh index and again on the same one: an advance that computed a new mask is a
            // first visit, any other a lookup (cached).
            let index = Arc::new(TokenIndex::build(&constraint, &vocabulary, &case_options)?);
            let stats = index.stats();
            lazy_dfas += usize::from(stats.lazy_dfa);
            phases.push((
                stats.automaton_ms,
                stats.build_ms - stats.regex_ms - stats.automaton_ms,
            ));
            for pass in 0..2 {
                for (instance, ids) in case.instances.iter().zip(&tokens) {
                    if !instance.valid {
                        continue;
                    }
                    let mut guide = Guide::new(Arc::clone(&index));
                    for &token in ids {
                        let known = (pass == 0).then(|| index.stats().index_states);
                        let t = Instant::now();
                        if guide.advance(token).is_err() {
                            break;
                        }
                        let spent = t.elapsed();
                        if known.is_some_and(|k| index.stats().index_states > k) {
                            &mut first_visit
                        } else {
                            &mut cached
                        }
                        .push(spent);
                    }
                }
            }
        } else {
            ours.refused += 1;
            *reasons.entry(outcome.outcome.clone()).or_default() += 1;
        }
        ours.valid_rejected += outcome.valid_rejected;
        ours.invalid_accepted += outcome.unsound.len();
        for u in &outcome.unsound {
            println!("INVALID ACCEPTED: {u}");
        }
        let instances: Vec<_> = case
            .instances
            .iter()
            .zip(&tokens)
            .map(|(i, t)| json!({"tokens": t, "valid": i.valid}))
            .collect();
        writeln!(
            llg_input,
            "{}",
            json!({"name": name, "schema": case.schema, "instances": instances})
        )?;
    }
    drop(llg_input);
    println!("ambres done in {:.0} s", started.elapsed().as_secs_f64());

    let llguidance = run_llguidance(&cache, &tokenizer_path, &llg_cases);
    let _ = std::fs::remove_file(&llg_cases);

    println!();
    println!(
        "| | passing / schemas | refused | valid rejected | invalid accepted | first mask p50 / p90 / p99 / max |"
    );
    println!("|---|---:|---:|---:|---:|---:|");
    println!("{}", ours.row("ambres"));
    match &llguidance {
        Ok(theirs) => println!("{}", theirs.row("llguidance 1.9.1")),
        Err(why) => println!("| llguidance | not run: {why} | | | | |"),
    }
    println!();
    first_visit.sort();
    cached.sort();
    println!(
        "ambres advance to a state no guide visited (builds its DFA states and mask): p50 {:?} p90 {:?} p99 {:?} max {:?} ({} steps)",
        percentile(&first_visit, 50.0),
        percentile(&first_visit, 90.0),
        percentile(&first_visit, 99.0),
        percentile(&first_visit, 100.0),
        first_visit.len()
    );
    println!(
        "ambres advance to a visited state (cached mask): p50 {:?} p99 {:?} max {:?} ({} steps)",
        percentile(&cached, 50.0),
        percentile(&cached, 99.0),
        percentile(&cached, 100.0),
        cached.len()
    );
    regex_times.sort();
    println!(
        "ambres schema → regex (part of the first mask): p50 {:?} p90 {:?} p99 {:?} max {:?}; lazily determinized DFAs: {lazy_dfas} of {}",
        percentile(&regex_times, 50.0),
        percentile(&regex_times, 90.0),
        percentile(&regex_times, 99.0),
        percentile(&regex_times, 100.0),
        regex_times.len()
    );
    let phase = |pick: fn(&(f64, f64)) -> f64| quantiles_ms(phases.iter().map(pick).collect());
    println!(
        "ambres regex → NFA/DFA (part of the first mask): {}",
        phase(|p| p.0)
    );
    println!(
        "ambres first trie walk and the rest (part of the first mask): {}",
        phase(|p| p.1)
    );
    index_bytes.sort();
    let kib = |q: f64| {
        index_bytes
            .get(((q / 100.0) * index_bytes.len().saturating_sub(1) as f64).round() as usize)
            .map_or(0.0, |&b| b as f64 / 1024.0)
    };
    println!(
        "ambres index memory after the walks: p50 {:.0} KiB, p99 {:.0} KiB, max {:.0} KiB",
        kib(50.0),
        kib(99.0),
        kib(100.0)
    );
    println!(
        "{disagreements} instances whose folder label the jsonschema oracle disagrees with (oracle used)"
    );
    println!("ambres refusals by reason:");
    let mut by_count: Vec<_> = reasons.into_iter().collect();
    by_count.sort_by(|a, b| b.1.cmp(&a.1).then(a.0.cmp(&b.0)));
    for (reason, n) in by_count {
        println!("  {n:4} {reason}");
    }

    println!();
    blow_ups(&vocabulary, &options);
    Ok(())
}

/// Schema → regex only (no index, no instances): each refused schema with its error, then the refusals by
/// reason. Seconds for the whole corpus; the index-time limits (`max_dfa_states`, …) are not reached here.
fn refusals(corpus: &Corpus, stride: usize, options: &CompileOptions) -> BoxResult<()> {
    let mut reasons: BTreeMap<String, usize> = BTreeMap::new();
    let (mut schemas, mut compiled) = (0usize, 0usize);
    for name in corpus.names().into_iter().step_by(stride) {
        let Ok(case) = corpus.case(&name) else {
            continue;
        };
        schemas += 1;
        let case_options = schemastore::options_for(&case, options);
        match constraint_to_regex(&Constraint::JsonSchema(case.schema.clone()), &case_options) {
            Ok(_) => compiled += 1,
            Err(error) => {
                println!("{name}: {error}");
                *reasons.entry(schemastore::refusal(&error)).or_default() += 1;
            }
        }
    }
    println!("schema → regex: {compiled} of {schemas} schemas compile; refusals by reason:");
    let mut by_count: Vec<_> = reasons.into_iter().collect();
    by_count.sort_by(|a, b| b.1.cmp(&a.1).then(a.0.cmp(&b.0)));
    for (reason, n) in by_count {
        println!("  {n:4} {reason}");
    }
    Ok(())
}

/// Time to first mask alone (no instance walks), split into its phases, with the slowest schemas listed:
/// for profiling (`perf record` on this mode sees only index builds and the jsonschema oracle's setup).
fn first_masks(
    corpus: &Corpus,
    stride: usize,
    vocabulary: &Arc<Vocabulary>,
    options: &CompileOptions,
) -> BoxResult<()> {
    // The vocabulary's tries are built by its first index: not part of any schema's time.
    let _ = TokenIndex::build(
        &Constraint::JsonSchema(json!({"type": "boolean"})),
        vocabulary,
        options,
    );
    // `--only NAME`: that schema alone (for a profile of one).
    let args: Vec<String> = std::env::args().collect();
    let only = args
        .iter()
        .position(|a| a == "--only")
        .and_then(|i| args.get(i + 1));
    // (name, first mask, schema → regex, regex → automaton, regex bytes).
    let mut rows: Vec<(String, Duration, f64, f64, usize)> = Vec::new();
    for name in corpus.names().into_iter().step_by(stride) {
        if only.is_some_and(|only| *only != name) {
            continue;
        }
        let Ok(case) = corpus.case(&name) else {
            continue;
        };
        let case_options = schemastore::options_for(&case, options);
        let t = Instant::now();
        let Ok(index) = TokenIndex::build(
            &Constraint::JsonSchema(case.schema.clone()),
            vocabulary,
            &case_options,
        ) else {
            continue;
        };
        let index = Arc::new(index);
        std::hint::black_box(Guide::new(Arc::clone(&index)).mask());
        let elapsed = t.elapsed();
        let stats = index.stats();
        rows.push((
            name,
            elapsed,
            stats.regex_ms,
            stats.automaton_ms,
            stats.regex_bytes,
        ));
    }
    let ms = |d: Duration| d.as_secs_f64() * 1000.0;
    let quantiles = quantiles_ms;
    println!("{} schemas compiled (one in {stride})", rows.len());
    println!(
        "first mask: {}",
        quantiles(rows.iter().map(|r| ms(r.1)).collect())
    );
    println!(
        "  schema → regex: {}",
        quantiles(rows.iter().map(|r| r.2).collect())
    );
    println!(
        "  regex → automaton: {}",
        quantiles(rows.iter().map(|r| r.3).collect())
    );
    println!(
        "  first trie walk and the rest: {}",
        quantiles(rows.iter().map(|r| ms(r.1) - r.2 - r.3).collect())
    );
    rows.sort_by_key(|row| std::cmp::Reverse(row.1));
    // `--band LO HI [--repeat N]`: the schemas whose first mask ranks between the LO and HI percentiles,
    // built again N times (default 20) each: a loop for `perf record` over the median, not the slowest.
    if let Some(at) = args.iter().position(|a| a == "--band") {
        let bound = |k: usize| -> BoxResult<f64> {
            Ok(args.get(at + k).ok_or("--band LO HI")?.parse::<f64>()?)
        };
        let (lo, hi) = (bound(1)?, bound(2)?);
        let repeat = args
            .iter()
            .position(|a| a == "--repeat")
            .and_then(|i| args.get(i + 1))
            .map(|s| s.parse::<usize>())
            .transpose()?
            .unwrap_or(20);
        let rank = |q: f64| ((1.0 - q / 100.0) * rows.len() as f64).round() as usize;
        let band: Vec<String> = rows[rank(hi)..rank(lo)]
            .iter()
            .map(|r| r.0.clone())
            .collect();
        let mut bytes: Vec<f64> = rows[rank(hi)..rank(lo)]
            .iter()
            .map(|r| r.4 as f64 / 1000.0)
            .collect();
        bytes.sort_by(f64::total_cmp);
        if args.iter().any(|a| a == "--names") {
            for (name, first, regex, automaton, bytes) in &rows[rank(hi)..rank(lo)] {
                println!(
                    "  {name}: {:.2} = {regex:.2} + {automaton:.2} + {:.2}, {bytes}",
                    ms(*first),
                    ms(*first) - regex - automaton
                );
            }
        }
        println!(
            "band regex KB: min {:.0} median {:.0} max {:.0}",
            bytes.first().copied().unwrap_or(0.0),
            bytes.get(bytes.len() / 2).copied().unwrap_or(0.0),
            bytes.last().copied().unwrap_or(0.0)
        );
        let cases: Vec<_> = band
            .iter()
            .filter_map(|name| corpus.case(name).ok())
            .map(|case| {
                let options = schemastore::options_for(&case, options);
                (Constraint::JsonSchema(case.schema), options)
            })
            .collect();
        let mut times: Vec<f64> = Vec::new();
        for _ in 0..repeat {
            for (constraint, options) in &cases {
                let t = Instant::now();
                let index = Arc::new(TokenIndex::build(constraint, vocabulary, options)?);
                std::hint::black_box(Guide::new(Arc::clone(&index)).mask());
                times.push(ms(t.elapsed()));
            }
        }
        println!(
            "band p{lo}-p{hi}: {} schemas built {repeat} times: {}",
            cases.len(),
            quantiles(times)
        );
        return Ok(());
    }
    println!(
        "slowest: first mask = schema → regex + regex → automaton + the rest (ms), regex bytes"
    );
    for (name, first, regex, automaton, bytes) in rows.iter().take(15) {
        println!(
            "  {name}: {:.1} = {regex:.1} + {automaton:.1} + {:.1}, {bytes}",
            ms(*first),
            ms(*first) - regex - automaton
        );
    }
    Ok(())
}

/// The three compile-time blow-ups of issue 14: time to the first mask at 151k, each.
fn blow_ups(vocabulary: &Arc<Vocabulary>, options: &CompileOptions) {
    // The vocabulary's token tries are built once, by its first index: not part of any blow-up.
    let warm = Instant::now();
    let _ = TokenIndex::build(
        &Constraint::JsonSchema(json!({"type": "boolean"})),
        vocabulary,
        options,
    );
    println!(
        "blow-ups (first mask at 151k; the vocabulary's first index, which builds its tries, took {} before):",
        format_ms(warm.elapsed())
    );
    let blow_ups = [
        (
            "string maxLength 3000",
            json!({"type": "string", "maxLength": 3000}),
        ),
        ("objects nested 50 deep", nested(50)),
        (
            "enum of 100,000 strings",
            json!({"enum": (0..100_000).map(|i| format!("value-{i}")).collect::<Vec<_>>()}),
        ),
    ];
    for (label, schema) in blow_ups {
        let t = Instant::now();
        match TokenIndex::build(&Constraint::JsonSchema(schema), vocabulary, options) {
            Ok(index) => {
                let index = Arc::new(index);
                let guide = Guide::new(Arc::clone(&index));
                std::hint::black_box(guide.mask());
                let elapsed = t.elapsed();
                let stats = index.stats();
                println!(
                    "  {label}: {} (schema → regex {:.1} ms, regex → automaton {:.1} ms; {} DFA states \
                     built, lazy DFA: {}, derivatives: {}, {} KiB)",
                    format_ms(elapsed),
                    stats.regex_ms,
                    stats.automaton_ms,
                    stats.dfa_states,
                    stats.lazy_dfa,
                    stats.derivative_dfa,
                    stats.index_bytes / 1024
                );
            }
            Err(e) => println!("  {label}: refused after {}: {e}", format_ms(t.elapsed())),
        }
    }
}

/// `{"type":"object","properties":{"a":{…}},"required":["a"]}` nested `depth` deep around an integer.
fn nested(depth: usize) -> serde_json::Value {
    let mut schema = json!({"type": "integer"});
    for _ in 0..depth {
        schema = json!({"type": "object", "properties": {"a": schema}, "required": ["a"], "additionalProperties": false});
    }
    schema
}

fn tempfile_path(name: &str) -> PathBuf {
    std::env::temp_dir().join(format!("{}-{name}", std::process::id()))
}

/// Runs `scripts/llguidance_corpus.py` with the venv's Python and sums its lines.
fn run_llguidance(
    cache: &std::path::Path,
    tokenizer: &std::path::Path,
    cases: &std::path::Path,
) -> Result<Totals, String> {
    let python = cache.join("llguidance-venv/bin/python");
    if !python.is_file() {
        return Err(format!("no {}", python.display()));
    }
    let script = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../scripts/llguidance_corpus.py");
    let output = std::process::Command::new(&python)
        .arg(&script)
        .arg(tokenizer)
        .arg(QWEN3_EOS.to_string())
        .arg(cases)
        .output()
        .map_err(|e| e.to_string())?;
    if !output.status.success() {
        return Err(String::from_utf8_lossy(&output.stderr)
            .lines()
            .last()
            .unwrap_or("failed")
            .to_string());
    }
    let mut totals = Totals::default();
    for line in String::from_utf8_lossy(&output.stdout).lines() {
        let v: serde_json::Value = serde_json::from_str(line).map_err(|e| e.to_string())?;
        totals.schemas += 1;
        let marks = v["marks"].as_str().unwrap_or_default();
        if v["outcome"] == "compiled" {
            totals.passing += usize::from(!marks.contains('f'));
            if let Some(ms) = v["first_mask_ms"].as_f64() {
                totals
                    .first_masks
                    .push(Duration::from_secs_f64(ms / 1000.0));
            }
        } else {
            totals.refused += 1;
        }
        totals.valid_rejected += v["valid_rejected"].as_u64().unwrap_or(0) as usize;
        totals.invalid_accepted += v["invalid_accepted"].as_u64().unwrap_or(0) as usize;
    }
    totals.first_masks.sort();
    Ok(totals)
}
