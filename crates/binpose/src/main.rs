//! binpose command-line tool.
fn main() {}
