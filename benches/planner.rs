//! Criterion benches of the planner module (filled in by its issue).
fn main() {}
