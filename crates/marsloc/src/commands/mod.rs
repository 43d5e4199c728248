//! The `marsloc` verbs.

pub mod dataset;
pub mod dem;
pub mod demo;
pub mod embed;
pub mod evaluate;
pub mod localize;
pub mod methods;
pub mod sim;
pub mod train;
pub mod traverse;
pub mod tune;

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

/// A config read from a TOML file, or its defaults when no file is given;
/// errors name the file.
pub fn read_toml_or_default<T: serde::de::DeserializeOwned + Default>(
    path: Option<&std::path::Path>,
) -> anyhow::Result<T> {
    use anyhow::Context;
    match path {
        Some(p) => {
            let text = std::fs::read_to_string(p).with_context(|| format!("{}", p.display()))?;
            toml::from_str(&text).with_context(|| format!("{}", p.display()))
        }
        None => Ok(T::default()),
    }
}
