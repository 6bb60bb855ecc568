//! The `ambres` command line.
fn main() {}
