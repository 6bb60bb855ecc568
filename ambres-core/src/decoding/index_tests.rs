//! Tests of the token index and guide: fixed cases, refusals, and property tests against a brute-force
//! reference (whole-token walks over regex-automata's own DFA, no trie, no masks).

use std::collections::{HashMap, HashSet};
use std::sync::Arc;

use proptest::prelude::*;
use regex_automata::dfa::{Automaton, StartKind, dense};
use regex_automata::util::primitives::StateID;
use regex_automata::util::start;
use regex_automata::{Anchored, MatchKind};

use crate::decoding::automaton::Determinize;
use crate::decoding::{CompileOptions, Constraint, Guide, TokenIndex, Vocabulary};
use crate::error::Error;

fn vocab(tokens: &[&str]) -> Arc<Vocabulary> {
    let mut list: Vec<Option<Vec<u8>>> =
        tokens.iter().map(|t| Some(t.as_bytes().to_vec())).collect();
    list.push(None);
    Arc::new(Vocabulary::new(list, vec![tokens.len() as u32]).unwrap())
}

fn index(pattern: &str, vocabulary: &Arc<Vocabulary>) -> Arc<TokenIndex> {
    Arc::new(
        TokenIndex::build(
            &Constraint::Regex(pattern.into()),
            vocabulary,
            &CompileOptions::default(),
        )
        .unwrap(),
    )
}

fn allowed(guide: &Guide) -> Vec<u32> {
    guide.mask().iter_ones().collect()
}

#[test]
fn guide_walks_a_small_language() {
    // ids: 0 "a", 1 "b", 2 "ab", 3 "ba", 4 "c", 5 EOS
    let v = vocab(&["a", "b", "ab", "ba", "c"]);
    let mut g = Guide::new(index("(ab)+", &v));
    assert_eq!(allowed(&g), vec![0, 2]);
    assert!(!g.is_accepting() && !g.is_finished());
    g.advance(0).unwrap();
    assert_eq!(allowed(&g), vec![1, 3]);
    g.advance(1).unwrap();
    assert!(g.is_accepting() && !g.is_finished());
    assert_eq!(allowed(&g), vec![0, 2, 5]);
    assert!(matches!(
        g.advance(4),
        Err(Error::TokenRejected { token: 4 })
    ));
    assert!(g.allows(5));
    g.advance(5).unwrap();
    assert!(g.is_finished() && !g.is_accepting());
    assert_eq!(g.mask().count_ones(), 0);
    assert!(matches!(
        g.advance(0),
        Err(Error::TokenRejected { token: 0 })
    ));
    g.reset();
    assert_eq!(allowed(&g), vec![0, 2]);
}

#[test]
fn finished_when_accepting_and_nothing_else_fits() {
    let v = vocab(&["x", "y"]);
    let mut g = Guide::new(index("xy", &v));
    g.advance(0).unwrap();
    g.advance(1).unwrap();
    assert!(g.is_finished() && g.is_accepting());
    assert_eq!(allowed(&g), vec![2]);
}

#[test]
fn token_crossing_a_code_point_boundary() {
    // "é" is C3 A9; tokens split it.
    let mut list: Vec<Option<Vec<u8>>> = vec![
        Some(vec![0xC3]),
        Some(vec![0xA9, b'!']),
        Some(vec![0xA9]),
        Some(b"!".to_vec()),
    ];
    list.push(None);
    let v = Arc::new(Vocabulary::new(list, vec![4]).unwrap());
    let mut g = Guide::new(index("é+!", &v));
    assert_eq!(allowed(&g), vec![0]);
    g.advance(0).unwrap();
    assert_eq!(allowed(&g), vec![1, 2]);
    g.advance(1).unwrap();
    assert!(g.is_finished());
}

#[test]
fn leading_space_of_the_first_token_is_dropped() {
    let v = vocab(&[" {", "{", "}", " ", " }"]);
    let v = Arc::new(Arc::unwrap_or_clone(v).with_strip_leading_space(true));
    let idx = index(r"\{ ?\}", &v);
    let mut g = Guide::new(Arc::clone(&idx));
    // " {" reads as "{"; " " reads as "", then "{" must follow.
    assert_eq!(allowed(&g), vec![0, 1, 3]);
    g.advance(0).unwrap();
    assert_eq!(allowed(&g), vec![2, 3, 4]);
    g.advance(4).unwrap();
    assert!(g.is_accepting());
    let mut g = Guide::new(idx);
    g.advance(3).unwrap();
    assert_eq!(allowed(&g), vec![1]);
    assert_eq!(v.decode(&[3, 1, 2]), b"{}");
}

#[test]
fn states_no_token_can_finish_are_pruned() {
    // "a" leads into a state that needs "b" or "c", and no token starts with either.
    let v = vocab(&["a", "ab"]);
    let mut g = Guide::new(index("ac|ab", &v));
    assert_eq!(allowed(&g), vec![1]);
    g.advance(1).unwrap();
    assert!(g.is_finished());
}

#[test]
fn refusals_are_typed() {
    let v = vocab(&["a"]);
    let build = |pattern: &str, options: CompileOptions| {
        TokenIndex::build(&Constraint::Regex(pattern.into()), &v, &options).unwrap_err()
    };
    let err = build("(a", CompileOptions::default());
    assert!(matches!(err, Error::InvalidRegex { .. }), "{err:?}");
    let err = build("[a&&b]", CompileOptions::default());
    assert!(matches!(err, Error::InvalidRegex { .. }), "{err:?}");
    let err = build("b", CompileOptions::default());
    assert!(matches!(err, Error::InvalidRegex { .. }), "{err:?}");
    let err = build("a{3}", CompileOptions::default().with_max_regex_bytes(2));
    assert!(
        matches!(
            err,
            Error::LimitExceeded {
                limit: "max_regex_bytes",
                ..
            }
        ),
        "{err:?}"
    );
    let err = build("a{1,40}", CompileOptions::default().with_max_dfa_states(10));
    assert!(
        matches!(
            err,
            Error::LimitExceeded {
                limit: "max_dfa_states",
                ..
            }
        ),
        "{err:?}"
    );
    let err = build(
        "[a-z]{40}",
        CompileOptions::default().with_max_nfa_bytes(64),
    );
    assert!(
        matches!(
            err,
            Error::LimitExceeded {
                limit: "max_nfa_bytes",
                ..
            }
        ),
        "{err:?}"
    );
    let err = build(
        "\\w{1,60}",
        CompileOptions::default().with_max_dfa_bytes(4096),
    );
    assert!(
        matches!(
            err,
            Error::LimitExceeded {
                limit: "max_dfa_bytes",
                ..
            }
        ),
        "{err:?}"
    );
    let err = build(
        "a{1,40}",
        CompileOptions::default().with_max_index_bytes(200),
    );
    assert!(
        matches!(
            err,
            Error::LimitExceeded {
                limit: "max_index_bytes",
                ..
            }
        ),
        "{err:?}"
    );
}

#[test]
fn identical_masks_are_shared_and_stats_add_up() {
    let v = Arc::new(Vocabulary::byte_level());
    let idx = index("[0-9]{6}", &v);
    // A byte-complete vocabulary: lazy, only the start state's mask is known after the build, and only
    // the states its walk reached are determinized (start, after a digit).
    let stats = idx.stats();
    assert!(stats.lazy && stats.lazy_dfa);
    assert_eq!(
        (stats.dfa_states, stats.index_states, stats.unique_masks),
        (2, 1, 1)
    );
    let before = stats.index_bytes;
    // Walking two digits visits two more states, which share the start state's mask.
    let mut guide = Guide::new(Arc::clone(&idx));
    guide.advance(u32::from(b'1')).unwrap();
    guide.advance(u32::from(b'2')).unwrap();
    let stats = idx.stats();
    assert_eq!(
        (stats.dfa_states, stats.index_states, stats.unique_masks),
        (4, 3, 1)
    );
    // No new mask: only the two new DFA states (their sets and rows) were added.
    let mask_bytes = crate::decoding::TokenMask::new(v.len()).memory_bytes();
    assert!(stats.index_bytes >= before && stats.index_bytes < before + 2 * mask_bytes + 512);
    idx.complete().unwrap();
    let stats = idx.stats();
    assert_eq!((stats.dfa_states, stats.index_states), (7, 7));
    // Six states allow the digits, the last only EOS.
    assert_eq!(stats.unique_masks, 2);
    assert_eq!(stats.regex_bytes, 8);
    assert!(stats.index_bytes > before && stats.build_ms >= 0.0);
    // A vocabulary without every byte is indexed eagerly.
    let eager = index("[0-9]{6}", &vocab(&["0", "1", "12"]));
    let stats = eager.stats();
    assert!(!stats.lazy);
    assert_eq!((stats.index_states, stats.unique_masks), (7, 3));
}

#[test]
fn lazy_masks_equal_eager_ones() {
    // The same constraint indexed lazily (every byte a token) and eagerly (one byte missing, a byte no
    // text of the language uses): every state's mask must agree.
    let mut tokens: Vec<Option<Vec<u8>>> = (0..=255u8).map(|b| Some(vec![b])).collect();
    for extra in ["ab", "abc", "ba", "b\"", "\"a", "cab"] {
        tokens.push(Some(extra.as_bytes().to_vec()));
    }
    let eos = tokens.len() as u32;
    tokens.push(None);
    let lazy = Arc::new(Vocabulary::new(tokens.clone(), vec![eos]).unwrap());
    tokens[0xff] = None;
    let eager = Arc::new(Vocabulary::new(tokens, vec![eos]).unwrap());
    let pattern = r#"\{"k":"[abc]{0,4}"(,"n":[0-9]{1,3})?\}"#;
    let (lazy_index, eager_index) = (index(pattern, &lazy), index(pattern, &eager));
    assert!(lazy_index.stats().lazy && !eager_index.stats().lazy);
    let texts = [
        r#"{"k":"abca","n":12}"#,
        r#"{"k":""}"#,
        r#"{"k":"cab","n":0}"#,
    ];
    for text in texts {
        let (mut a, mut b) = (
            Guide::new(Arc::clone(&lazy_index)),
            Guide::new(Arc::clone(&eager_index)),
        );
        for byte in text.bytes() {
            let mut expected = allowed(&b);
            expected.retain(|&t| t != 0xff);
            let mut got = allowed(&a);
            got.retain(|&t| t != 0xff);
            assert_eq!(
                got, expected,
                "masks differ before {:?} in {text}",
                byte as char
            );
            a.advance(u32::from(byte)).unwrap();
            b.advance(u32::from(byte)).unwrap();
        }
        assert!(a.is_accepting() && b.is_accepting());
    }
}

#[test]
fn a_lazy_mask_past_the_index_limit_is_an_error_from_advance() {
    let v = Arc::new(Vocabulary::byte_level());
    // Room for the DFA and the start mask only: the second distinct mask does not fit.
    let probe = TokenIndex::build(
        &Constraint::Regex("a[0-9]b".into()),
        &v,
        &CompileOptions::default(),
    )
    .unwrap();
    let limit = probe.stats().index_bytes;
    let idx = Arc::new(
        TokenIndex::build(
            &Constraint::Regex("a[0-9]b".into()),
            &v,
            &CompileOptions::default().with_max_index_bytes(limit),
        )
        .unwrap(),
    );
    let mut guide = Guide::new(Arc::clone(&idx));
    assert!(matches!(
        guide.advance(u32::from(b'a')),
        Err(Error::LimitExceeded {
            limit: "max_index_bytes",
            ..
        })
    ));
    // The guide is unchanged: still at the start.
    assert!(guide.allows(u32::from(b'a')) && !guide.allows(u32::from(b'1')));
    assert!(idx.complete().is_err());
}

#[test]
fn budget_masks_agree_when_a_state_has_too_many_distances_to_cache() {
    // After "x", the token for alternative k needs k more bytes: 40 distinct distances, more than the
    // index caches per state, so that state takes the token-by-token path; its answers must not change.
    let heads: Vec<char> = ('A'..='Z').chain('a'..='n').collect();
    let alternatives: Vec<String> = heads
        .iter()
        .enumerate()
        .map(|(k, c)| format!("{c}[0-9]{{{k}}}"))
        .collect();
    let pattern = format!("x(?:{})", alternatives.join("|"));
    let mut tokens: Vec<String> = heads.iter().map(|c| c.to_string()).collect();
    tokens.extend(["x".to_string(), "0".to_string(), "00".to_string()]);
    let refs: Vec<&str> = tokens.iter().map(String::as_str).collect();
    let v = vocab(&refs);
    let mut guide = Guide::new(index(&pattern, &v));
    guide.advance(heads.len() as u32).unwrap(); // "x"
    let mut scratch = crate::decoding::TokenMask::new(0);
    for remaining in [1usize, 2, 5, 10, 20, 39, 40, 41] {
        let after = remaining - 1;
        let got: Vec<u32> = guide
            .mask_within(remaining, &mut scratch)
            .iter_ones()
            .collect();
        let expected: Vec<u32> = if guide.bytes_to_finish() > remaining {
            allowed(&guide)
        } else {
            (0..heads.len() as u32)
                .filter(|&k| k as usize <= after)
                .collect()
        };
        assert_eq!(got, expected, "remaining {remaining}");
    }
}

#[test]
fn index_is_send_and_sync() {
    fn check<T: Send + Sync>() {}
    check::<TokenIndex>();
    check::<Guide>();
}

/// The reference: whole-token walks over regex-automata's DFA, with token-level viability computed by a
/// fixed point over the states reachable from start.
struct Reference {
    dfa: dense::DFA<Vec<u32>>,
    vocabulary: Arc<Vocabulary>,
    viable: HashSet<StateID>,
}

impl Reference {
    fn new(pattern: &str, vocabulary: &Arc<Vocabulary>) -> Reference {
        let dfa = dense::Builder::new()
            .configure(
                dense::Config::new()
                    .match_kind(MatchKind::All)
                    .start_kind(StartKind::Anchored),
            )
            .build(pattern)
            .unwrap();
        let mut reference = Reference {
            dfa,
            vocabulary: Arc::clone(vocabulary),
            viable: HashSet::new(),
        };
        let start = reference.start();
        let mut edges: HashMap<StateID, Vec<StateID>> = HashMap::new();
        let mut todo = vec![start];
        let mut seen = HashSet::from([start]);
        while let Some(state) = todo.pop() {
            let mut out = Vec::new();
            for id in 0..vocabulary.len() as u32 {
                if let Some(next) = reference.walk_token(state, id) {
                    out.push(next);
                    if seen.insert(next) {
                        todo.push(next);
                    }
                }
            }
            edges.insert(state, out);
        }
        let mut viable: HashSet<StateID> = seen
            .iter()
            .copied()
            .filter(|&s| reference.accepts(s))
            .collect();
        loop {
            let before = viable.len();
            for (&state, out) in &edges {
                if out.iter().any(|n| viable.contains(n)) {
                    viable.insert(state);
                }
            }
            if viable.len() == before {
                break;
            }
        }
        reference.viable = viable;
        reference
    }

    fn start(&self) -> StateID {
        self.dfa
            .start_state(&start::Config::new().anchored(Anchored::Yes))
            .unwrap()
    }

    fn accepts(&self, state: StateID) -> bool {
        self.dfa.is_match_state(self.dfa.next_eoi_state(state))
    }

    fn walk_token(&self, mut state: StateID, id: u32) -> Option<StateID> {
        if self.vocabulary.is_eos(id) {
            return None;
        }
        let bytes = self.vocabulary.token_bytes(id).filter(|b| !b.is_empty())?;
        for &byte in bytes {
            state = self.dfa.next_state(state, byte);
            if self.dfa.is_dead_state(state) {
                return None;
            }
        }
        Some(state)
    }

    fn allowed(&self, state: StateID) -> Vec<u32> {
        (0..self.vocabulary.len() as u32)
            .filter(|&id| {
                if self.vocabulary.is_eos(id) {
                    self.accepts(state)
                } else {
                    self.walk_token(state, id)
                        .is_some_and(|next| self.viable.contains(&next))
                }
            })
            .collect()
    }
}

/// The string-body shortcut (plain tokens in bulk) agrees with the reference on every reachable state.
#[test]
fn string_bodies_match_the_reference() {
    let pattern = r#"\["(?:[^"\\\x00-\x1F]|\\["\\/bfnrt]|\\u[0-9a-f]{4})*"(?:,"x")?\]"#;
    let tokens: Vec<Option<Vec<u8>>> = [
        &b"ab"[..],
        b"[\"",
        b"\"]",
        b"\",\"",
        b"\\",
        b"\\u00",
        b"e9",
        b"\\n",
        b"x",
        "é".as_bytes(),
        &[0xC3],
        &[0xA9],
        b"\"",
        b"]",
        b" ",
        b"\n",
        b"a\"",
        b"\"ab",
        b"nab",
        b"n\\",
        b"n\"]",
        b"[\"\xC3",
    ]
    .iter()
    .map(|t| Some(t.to_vec()))
    .chain([None])
    .collect();
    let eos = tokens.len() as u32 - 1;
    let v = Arc::new(Vocabulary::new(tokens, vec![eos]).unwrap());
    let reference = Reference::new(pattern, &v);
    let idx = index(pattern, &v);
    // Breadth-first over (guide, reference state) pairs.
    let mut todo = vec![(Guide::new(idx), reference.start())];
    let mut seen = HashSet::new();
    while let Some((guide, state)) = todo.pop() {
        if !seen.insert(state) {
            continue;
        }
        let expected = reference.allowed(state);
        assert_eq!(allowed(&guide), expected);
        for token in expected.into_iter().filter(|&t| t != eos) {
            let mut next = guide.clone();
            next.advance(token).unwrap();
            todo.push((next, reference.walk_token(state, token).unwrap()));
        }
    }
    assert!(seen.len() > 5);
}

fn regex_strategy() -> impl Strategy<Value = String> {
    let leaf = prop_oneof![
        Just("a".to_string()),
        Just("b".to_string()),
        Just("c".to_string()),
        Just("é".to_string()),
        Just("[ab]".to_string()),
        Just("[^a]".to_string()),
        Just(r#"[^"\\\x00-\x1F]"#.to_string()),
        Just(r#"""#.to_string()),
        Just(r"\\".to_string()),
        // Matches nothing: whatever leads only into it is dead.
        Just("[a&&b]".to_string()),
    ];
    leaf.prop_recursive(4, 24, 3, |inner| {
        prop_oneof![
            (inner.clone(), inner.clone()).prop_map(|(a, b)| format!("{a}{b}")),
            (inner.clone(), inner.clone()).prop_map(|(a, b)| format!("(?:{a}|{b})")),
            inner.clone().prop_map(|a| format!("(?:{a})*")),
            inner.clone().prop_map(|a| format!("(?:{a})?")),
            inner.prop_map(|a| format!("(?:{a}){{1,3}}")),
        ]
    })
}

/// [`regex_strategy`] with more of the syntax the derivative parser reads itself: Perl classes, `.`,
/// ranges with escapes, counted repetition, empty branches.
fn wider_regex_strategy() -> impl Strategy<Value = String> {
    let leaf = prop_oneof![
        Just("a".to_string()),
        Just("é".to_string()),
        Just(r#"[^"\\\x00-\x1F]"#.to_string()),
        Just(r"\d".to_string()),
        Just(r"\s".to_string()),
        Just(".".to_string()),
        Just(r"[\x{E9}-\x{FF}b\-]".to_string()),
        Just(r"\.".to_string()),
        Just("(?:a|)".to_string()),
        Just("[a-c]{2,4}".to_string()),
        Just("b{0}".to_string()),
        Just(r#"\\["bn]"#.to_string()),
    ];
    leaf.prop_recursive(4, 24, 3, |inner| {
        prop_oneof![
            (inner.clone(), inner.clone()).prop_map(|(a, b)| format!("{a}{b}")),
            (inner.clone(), inner.clone()).prop_map(|(a, b)| format!("(?:{a}|{b})")),
            inner.clone().prop_map(|a| format!("(?:{a})*")),
            inner.clone().prop_map(|a| format!("(?:{a})+")),
            inner.clone().prop_map(|a| format!("(?:{a}){{0,2}}")),
            inner.prop_map(|a| format!("(?:{a}){{2,}}")),
        ]
    })
}

/// Regexes over copies of two groups drawn from [`wider_regex_strategy`] and [`regex_strategy`].
fn repeated_groups_strategy() -> impl Strategy<Value = String> {
    (wider_regex_strategy(), regex_strategy()).prop_flat_map(|(a, b)| {
        let leaf = prop_oneof![
            Just(format!("(?:{a}|ab)")),
            Just(format!("[^a\\\\]{{0,2}}(?:{b}|cc)")),
            Just("c".to_string()),
        ];
        leaf.prop_recursive(3, 16, 3, |inner| {
            prop_oneof![
                (inner.clone(), inner.clone()).prop_map(|(a, b)| format!("{a}{b}")),
                (inner.clone(), inner.clone()).prop_map(|(a, b)| format!("(?:{a}|{b})")),
                inner.clone().prop_map(|a| format!("(?:{a})*")),
                inner.prop_map(|a| format!("(?:{a}){{0,2}}")),
            ]
        })
    })
}

fn token_strategy() -> impl Strategy<Value = Vec<u8>> {
    prop::collection::vec(
        prop_oneof![
            Just(b'a'),
            Just(b'b'),
            Just(b'c'),
            Just(b'd'),
            Just(0xC3u8),
            Just(0xA9u8),
            Just(b'"'),
            Just(b'\\'),
        ],
        1..4,
    )
}

proptest! {
    #![proptest_config(ProptestConfig {
        cases: 200,
        rng_seed: proptest::test_runner::RngSeed::Fixed(0x1dec),
        ..ProptestConfig::default()
    })]

    /// Along a random path through the guide, every mask equals the brute-force allowed set.
    #[test]
    fn masks_match_the_reference(
        pattern in regex_strategy(),
        tokens in prop::collection::vec(token_strategy(), 1..14),
        choices in prop::collection::vec(any::<prop::sample::Index>(), 12),
    ) {
        let mut list: Vec<Option<Vec<u8>>> = tokens.into_iter().map(Some).collect();
        list.push(None);
        let eos = list.len() as u32 - 1;
        let v = Arc::new(Vocabulary::new(list, vec![eos]).unwrap());
        let reference = Reference::new(&pattern, &v);
        let built = TokenIndex::build(&Constraint::Regex(pattern.clone()), &v, &CompileOptions::default());
        let Ok(built) = built else {
            // Refused only when no token sequence can match.
            prop_assert!(!reference.viable.contains(&reference.start()), "{pattern}: {:?}", built.err());
            return Ok(());
        };
        prop_assert!(reference.viable.contains(&reference.start()));
        let mut guide = Guide::new(Arc::new(built));
        let mut state = reference.start();
        for choice in choices {
            let expected = reference.allowed(state);
            prop_assert_eq!(allowed(&guide), expected.clone(), "pattern {}", pattern);
            prop_assert_eq!(guide.is_accepting(), reference.accepts(state));
            let text: Vec<u32> = expected.iter().copied().filter(|&t| t != eos).collect();
            prop_assert_eq!(guide.is_finished(), reference.accepts(state) && text.is_empty());
            if text.is_empty() {
                break;
            }
            let token = *choice.get(&text);
            guide.advance(token).unwrap();
            state = reference.walk_token(state, token).unwrap();
        }
    }

    /// Along a random path, the budget-narrowed mask equals a token-by-token filter: every allowed token
    /// after which the text can still be finished in the bytes left (EOS always), or the whole mask when
    /// even the shortest completion does not fit. Budgets are drawn low so narrowing happens.
    #[test]
    fn budget_masks_match_a_token_by_token_filter(
        pattern in regex_strategy(),
        tokens in prop::collection::vec(token_strategy(), 1..14),
        choices in prop::collection::vec((any::<prop::sample::Index>(), 0usize..12), 12),
    ) {
        let mut list: Vec<Option<Vec<u8>>> = tokens.into_iter().map(Some).collect();
        list.push(None);
        let eos = list.len() as u32 - 1;
        let v = Arc::new(Vocabulary::new(list, vec![eos]).unwrap());
        let Ok(built) =
            TokenIndex::build(&Constraint::Regex(pattern.clone()), &v, &CompileOptions::default())
        else {
            return Ok(());
        };
        let mut guide = Guide::new(Arc::new(built));
        let mut scratch = crate::decoding::TokenMask::new(0);
        for (choice, remaining) in choices {
            let all = allowed(&guide);
            let after = remaining.saturating_sub(1);
            let expected: Vec<u32> = if guide.bytes_to_finish() > remaining {
                all.clone()
            } else {
                all.iter()
                    .copied()
                    .filter(|&t| {
                        let mut next = guide.clone();
                        t == eos || (next.advance(t).is_ok() && next.bytes_to_finish() <= after)
                    })
                    .collect()
            };
            // Twice: the first call fills the state's cache, the second reads it.
            for _ in 0..2 {
                let got: Vec<u32> = guide.mask_within(remaining, &mut scratch).iter_ones().collect();
                prop_assert_eq!(&got, &expected, "pattern {} remaining {}", pattern, remaining);
            }
            let text: Vec<u32> = all.into_iter().filter(|&t| t != eos).collect();
            if text.is_empty() {
                break;
            }
            guide.advance(*choice.get(&text)).unwrap();
        }
    }
}

/// A vocabulary with a token for every single byte (so masks are computed on first visit) plus `extra`
/// multi-byte tokens, EOS last.
fn byte_complete(extra: Vec<Vec<u8>>) -> Arc<Vocabulary> {
    let mut list: Vec<Option<Vec<u8>>> = (0..=255u8).map(|b| Some(vec![b])).collect();
    list.extend(extra.into_iter().map(Some));
    list.push(None);
    let eos = list.len() as u32 - 1;
    Arc::new(Vocabulary::new(list, vec![eos]).unwrap())
}

/// The same constraint indexed over a lazily determinized DFA (derivatives) and over the complete
/// minimal one; both built, or both refused.
fn lazy_and_complete(
    constraint: &Constraint,
    v: &Arc<Vocabulary>,
) -> Option<(Arc<TokenIndex>, Arc<TokenIndex>)> {
    two_ways(
        constraint,
        v,
        Determinize::Derivatives,
        Determinize::Complete,
    )
}

/// The same constraint indexed over DFAs built in the two ways; both built, or both refused.
fn two_ways(
    constraint: &Constraint,
    v: &Arc<Vocabulary>,
    first: Determinize,
    second: Determinize,
) -> Option<(Arc<TokenIndex>, Arc<TokenIndex>)> {
    let options = CompileOptions::default();
    let a = TokenIndex::build_with(constraint, v, &options, first);
    let b = TokenIndex::build_with(constraint, v, &options, second);
    assert_eq!(a.is_ok(), b.is_ok(), "{constraint:?}: {a:?} {b:?}");
    let (a, b) = (a.ok()?, b.ok()?);
    for (index, how) in [(&a, first), (&b, second)] {
        let stats = index.stats();
        assert_eq!(
            stats.lazy_dfa,
            how != Determinize::Complete,
            "{constraint:?}"
        );
        assert_eq!(
            stats.derivative_dfa,
            how == Determinize::Derivatives,
            "{constraint:?}"
        );
    }
    Some((Arc::new(a), Arc::new(b)))
}

/// Walks both guides along the tokens `choices` pick, checking at every step that the masks, accepting
/// flags, distances, forced text and budget masks agree.
fn assert_same_walk(
    lazy: &Arc<TokenIndex>,
    complete: &Arc<TokenIndex>,
    choices: &[(prop::sample::Index, usize)],
) -> Result<(), TestCaseError> {
    let (mut a, mut b) = (
        Guide::new(Arc::clone(lazy)),
        Guide::new(Arc::clone(complete)),
    );
    let (mut sa, mut sb) = (
        crate::decoding::TokenMask::new(0),
        crate::decoding::TokenMask::new(0),
    );
    let v = Arc::clone(lazy.vocabulary());
    for (choice, remaining) in choices {
        let mask = allowed(&a);
        prop_assert_eq!(&mask, &allowed(&b));
        prop_assert_eq!(a.is_accepting(), b.is_accepting());
        prop_assert_eq!(a.is_finished(), b.is_finished());
        prop_assert_eq!(a.bytes_to_finish(), b.bytes_to_finish());
        prop_assert_eq!(a.forced(), b.forced());
        let within_a: Vec<u32> = a.mask_within(*remaining, &mut sa).iter_ones().collect();
        let within_b: Vec<u32> = b.mask_within(*remaining, &mut sb).iter_ones().collect();
        prop_assert_eq!(within_a, within_b, "remaining {}", remaining);
        let text: Vec<u32> = mask.into_iter().filter(|&t| !v.is_eos(t)).collect();
        if text.is_empty() {
            break;
        }
        let token = *choice.get(&text);
        a.advance(token).unwrap();
        b.advance(token).unwrap();
    }
    Ok(())
}

/// Small JSON Schemas over the keywords the compiler enforces: objects, strings with bounds and enums,
/// integers with ranges, arrays, `anyOf`.
fn schema_strategy() -> impl Strategy<Value = serde_json::Value> {
    use serde_json::json;
    let leaf = prop_oneof![
        (0usize..3, 0usize..6).prop_map(|(lo, extra)| json!({
            "type": "string", "minLength": lo, "maxLength": lo + extra
        })),
        Just(json!({"type": "string"})),
        (-20i64..20, 0i64..300)
            .prop_map(|(lo, span)| json!({"type": "integer", "minimum": lo, "maximum": lo + span})),
        Just(json!({"type": "boolean"})),
        Just(json!({"enum": ["a", "ab", "b\"c", 1, null]})),
        Just(json!({"type": "number"})),
    ];
    leaf.prop_recursive(3, 12, 3, |inner| {
        prop_oneof![
            (inner.clone(), inner.clone(), any::<bool>()).prop_map(|(a, b, both)| {
                let required = if both {
                    json!(["a", "b"])
                } else {
                    json!(["a"])
                };
                json!({
                    "type": "object",
                    "properties": {"a": a, "b": b},
                    "required": required,
                    "additionalProperties": false
                })
            }),
            (inner.clone(), 0usize..3)
                .prop_map(|(items, max)| json!({"type": "array", "items": items, "maxItems": max})),
            (inner.clone(), inner).prop_map(|(a, b)| json!({"anyOf": [a, b]})),
        ]
    })
}

proptest! {
    #![proptest_config(ProptestConfig {
        cases: 120,
        rng_seed: proptest::test_runner::RngSeed::Fixed(0x1a2e),
        ..ProptestConfig::default()
    })]

    /// Over a byte-complete vocabulary with random extra tokens, the lazily determinized DFA gives the
    /// same masks, accepting flags, distances, forced text and budget masks as the complete minimal DFA.
    #[test]
    fn lazy_dfa_masks_equal_the_complete_dfa_masks_on_regexes(
        pattern in regex_strategy(),
        tokens in prop::collection::vec(token_strategy(), 0..12),
        choices in prop::collection::vec((any::<prop::sample::Index>(), 0usize..12), 16),
    ) {
        let v = byte_complete(tokens);
        if let Some((lazy, complete)) = lazy_and_complete(&Constraint::Regex(pattern), &v) {
            assert_same_walk(&lazy, &complete, &choices)?;
        }
    }

    /// The same on random JSON Schemas, with JSON-ish extra tokens.
    #[test]
    fn lazy_dfa_masks_equal_the_complete_dfa_masks_on_schemas(
        schema in schema_strategy(),
        tokens in prop::collection::vec(
            prop::sample::select(vec![
                "{\"", "\":", "\",\"", "\"}", "true", "null", "12", "-1", "ab", "\\\"", "é", "[\"", "],",
                "a\"", ":{", "}}",
            ]),
            0..12,
        ),
        choices in prop::collection::vec((any::<prop::sample::Index>(), 0usize..40), 40),
    ) {
        let v = byte_complete(tokens.into_iter().map(|t| t.as_bytes().to_vec()).collect());
        if let Some((lazy, complete)) = lazy_and_complete(&Constraint::JsonSchema(schema), &v) {
            assert_same_walk(&lazy, &complete, &choices)?;
        }
    }
}

proptest! {
    #![proptest_config(ProptestConfig {
        cases: 160,
        rng_seed: proptest::test_runner::RngSeed::Fixed(0xde21),
        ..ProptestConfig::default()
    })]

    /// The derivative DFA against the lazy subset construction over the Thompson NFA, on random
    /// regexes: the same masks, accepting flags, distances, forced text and budget masks.
    #[test]
    fn derivative_dfa_masks_equal_the_lazy_nfa_masks_on_regexes(
        pattern in prop_oneof![regex_strategy(), wider_regex_strategy()],
        tokens in prop::collection::vec(token_strategy(), 0..12),
        choices in prop::collection::vec((any::<prop::sample::Index>(), 0usize..12), 16),
    ) {
        let v = byte_complete(tokens);
        let constraint = Constraint::Regex(pattern);
        if let Some((derived, nfa)) =
            two_ways(&constraint, &v, Determinize::Derivatives, Determinize::Nfa)
        {
            assert_same_walk(&derived, &nfa, &choices)?;
        }
    }

    /// The same on regexes made of copies of two random groups in random contexts (nested, repeated,
    /// alternated), which the derivative parser reads once each.
    #[test]
    fn derivative_dfa_masks_equal_the_lazy_nfa_masks_on_repeated_groups(
        pattern in repeated_groups_strategy(),
        tokens in prop::collection::vec(token_strategy(), 0..12),
        choices in prop::collection::vec((any::<prop::sample::Index>(), 0usize..12), 16),
    ) {
        let v = byte_complete(tokens);
        let constraint = Constraint::Regex(pattern);
        if let Some((derived, nfa)) =
            two_ways(&constraint, &v, Determinize::Derivatives, Determinize::Nfa)
        {
            assert_same_walk(&derived, &nfa, &choices)?;
        }
    }

    /// The same on random JSON Schemas.
    #[test]
    fn derivative_dfa_masks_equal_the_lazy_nfa_masks_on_schemas(
        schema in schema_strategy(),
        tokens in prop::collection::vec(
            prop::sample::select(vec![
                "{\"", "\":", "\",\"", "\"}", "true", "null", "12", "-1", "ab", "\\\"", "é", "[\"", "],",
                "a\"", ":{", "}}", "1.5e", "-0",
            ]),
            0..12,
        ),
        choices in prop::collection::vec((any::<prop::sample::Index>(), 0usize..40), 40),
    ) {
        let v = byte_complete(tokens.into_iter().map(|t| t.as_bytes().to_vec()).collect());
        let constraint = Constraint::JsonSchema(schema);
        if let Some((derived, nfa)) =
            two_ways(&constraint, &v, Determinize::Derivatives, Determinize::Nfa)
        {
            assert_same_walk(&derived, &nfa, &choices)?;
        }
    }
}

#[test]
fn a_lazy_dfa_builds_only_what_is_visited_and_reports_its_limit() {
    let v = Arc::new(Vocabulary::byte_level());
    let constraint = Constraint::Regex("[a-z]{0,200}".into());
    let idx = Arc::new(TokenIndex::build(&constraint, &v, &CompileOptions::default()).unwrap());
    let stats = idx.stats();
    assert!(stats.lazy && stats.lazy_dfa);
    assert!(stats.dfa_states < 5, "{stats:?}");
    let mut guide = Guide::new(Arc::clone(&idx));
    for _ in 0..10 {
        guide.advance(u32::from(b'q')).unwrap();
    }
    assert!(idx.stats().dfa_states < 15);
    // Past `max_dfa_states`, advance is a typed error and the guide stays where it was.
    let options = CompileOptions::default().with_max_dfa_states(8);
    let idx = Arc::new(TokenIndex::build(&constraint, &v, &options).unwrap());
    let mut guide = Guide::new(Arc::clone(&idx));
    let mut failed = None;
    for step in 0..20 {
        if let Err(e) = guide.advance(u32::from(b'q')) {
            failed = Some((step, e));
            break;
        }
    }
    let (step, error) = failed.expect("the state limit is reached");
    assert!(
        matches!(
            error,
            Error::LimitExceeded {
                limit: "max_dfa_states",
                ..
            }
        ),
        "{error:?}"
    );
    assert!(step > 2 && guide.allows(u32::from(b'q')), "step {step}");
    assert!(idx.complete().is_err());
}

#[test]
fn concurrent_guides_on_one_lazy_index_see_the_complete_dfa_masks() {
    // Four threads walk seeded random paths over one lazy index while a fifth completes it; every mask
    // and accepting flag must equal the complete minimal DFA's at the same text.
    use rand::{Rng, SeedableRng};
    let v = byte_complete(vec![b"ab".to_vec(), b"\"a".to_vec(), b"12".to_vec()]);
    let constraint = Constraint::JsonSchema(serde_json::json!({
        "type": "object",
        "properties": {
            "k": {"type": "string", "maxLength": 5},
            "n": {"type": "integer", "minimum": -50, "maximum": 5000},
            "e": {"enum": ["alpha", "beta", 3]}
        },
        "required": ["k", "n"],
        "additionalProperties": false
    }));
    let (lazy, complete) = lazy_and_complete(&constraint, &v).unwrap();
    std::thread::scope(|scope| {
        scope.spawn(|| lazy.complete().unwrap());
        for seed in 0..4u64 {
            let (lazy, complete, v) = (Arc::clone(&lazy), Arc::clone(&complete), Arc::clone(&v));
            scope.spawn(move || {
                let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
                for _ in 0..30 {
                    let (mut a, mut b) = (
                        Guide::new(Arc::clone(&lazy)),
                        Guide::new(Arc::clone(&complete)),
                    );
                    for _ in 0..60 {
                        let mask = allowed(&a);
                        assert_eq!(mask, allowed(&b));
                        assert_eq!(a.is_accepting(), b.is_accepting());
                        let text: Vec<u32> = mask.into_iter().filter(|&t| !v.is_eos(t)).collect();
                        if text.is_empty() {
                            break;
                        }
                        let token = text[rng.random_range(0..text.len())];
                        a.advance(token).unwrap();
                        b.advance(token).unwrap();
                    }
                }
            });
        }
    });
    let stats = lazy.stats();
    assert_eq!(stats.index_states, stats.dfa_states, "{stats:?}");
}
