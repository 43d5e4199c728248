//! The `marsloc` verbs.

pub mod dataset;
pub mod dem;
pub mod sim;
pub mod traverse;

/// An error and its causes on one line, without repeating a cause the
/// message already contains.
pub fn one_line(e: &anyhow::Error) -> String {
    let mut out = e.to_string();
    for cause in e.chain().skip(1) {
        let c = cause.to_string();
        if !out.contains(&c) {
            out.push_str(": ");
            out.push_str(&c);
        }
    }
    out.replace('\n', " ")
}
