//! Criterion benches of the volume module (filled in by its issue).
fn main() {}
