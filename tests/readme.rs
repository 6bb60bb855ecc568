//! The README's library example is `examples/resolve_with_mock.rs` (which `cargo test` compiles) with its
//! comments left out: every code line of the README's Rust block must appear in the example, in order.

#[test]
fn readme_example_mirrors_the_compiled_example() {
    let readme = include_str!("../README.md");
    let example = include_str!("../examples/resolve_with_mock.rs");
    let block = readme
        .split("```rust\n")
        .nth(1)
        .and_then(|rest| rest.split("\n```").next())
        .expect("README has a Rust block");
    let example_lines: Vec<&str> = example
        .lines()
        .map(str::trim)
        .filter(|l| !l.is_empty() && !l.starts_with("//"))
        .collect();
    let mut at = 0;
    for line in block.lines().map(str::trim).filter(|l| !l.is_empty()) {
        match example_lines[at..].iter().position(|l| *l == line) {
            Some(i) => at += i + 1,
            None => {
                panic!("README line {line:?} is not in examples/resolve_with_mock.rs (in order)")
            }
        }
    }
    assert!(at > 10, "the README block has the whole example");
}
