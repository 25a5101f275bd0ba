//! The step benchmarks' command line: `--name value` pairs, any order, each at most once.
//! Cargo's own `--bench` is skipped; a flag without a value or one no benchmark reads is an
//! error naming it.

use std::fmt::Debug;
use std::str::FromStr;

pub struct Flags(Vec<(String, String)>);

impl Flags {
    pub fn from_env() -> Flags {
        let mut pairs = Vec::new();
        let mut it = std::env::args().skip(1).filter(|a| a != "--bench");
        while let Some(flag) = it.next() {
            let name = flag
                .strip_prefix("--")
                .unwrap_or_else(|| panic!("{flag}: expected --NAME VALUE"));
            let value = it.next().unwrap_or_else(|| panic!("{flag} needs a value"));
            pairs.push((name.to_string(), value));
        }
        Flags(pairs)
    }

    /// The value of `--name`, if given (and consumed).
    pub fn take(&mut self, name: &str) -> Option<String> {
        let i = self.0.iter().position(|(n, _)| n == name)?;
        Some(self.0.remove(i).1)
    }

    /// `--name` parsed, or `default`.
    pub fn get<T: FromStr>(&mut self, name: &str, default: T) -> T
    where
        T::Err: Debug,
    {
        self.take(name).map_or(default, |v| {
            v.parse().unwrap_or_else(|e| panic!("--{name} {v}: {e:?}"))
        })
    }

    /// Ends the parse: every flag given must have been read.
    pub fn finish(self) {
        if let Some((name, _)) = self.0.first() {
            panic!("unknown flag --{name}");
        }
    }
}
