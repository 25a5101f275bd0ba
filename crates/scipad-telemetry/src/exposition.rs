//! A strict parser of the Prometheus text exposition format (version 0.0.4), for tests and
//! tools that read our `/metrics`.
//!
//! Checks what a scraper relies on: `# HELP` / `# TYPE` lines, metric and label names,
//! quoted label values with their escapes, float values (`+Inf`, `-Inf`, `NaN`), optional
//! timestamps, every sample belonging to a declared family (with the `_total`, `_bucket`,
//! `_sum`, `_count`, `_created` suffixes its type allows), no series twice, and histograms
//! whose buckets are cumulative and end in `+Inf` equal to `_count`. Errors name the line.

use std::collections::{BTreeMap, HashSet};

/// One sample line.
#[derive(Debug, Clone, PartialEq)]
pub struct Sample {
    pub name: String,
    pub labels: BTreeMap<String, String>,
    pub value: f64,
    pub timestamp_ms: Option<i64>,
}

/// A family's `# TYPE` and `# HELP`.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct FamilyInfo {
    pub kind: String,
    pub help: Option<String>,
}

/// A parsed scrape.
#[derive(Debug, Clone, Default)]
pub struct Exposition {
    pub families: BTreeMap<String, FamilyInfo>,
    pub samples: Vec<Sample>,
}

/// What is wrong, and where.
#[derive(Debug, thiserror::Error)]
#[error("line {line}: {message}")]
pub struct ParseError {
    pub line: usize,
    pub message: String,
}

impl Exposition {
    /// The value of the sample `name` whose labels are exactly `labels`.
    pub fn value(&self, name: &str, labels: &[(&str, &str)]) -> Option<f64> {
        self.samples
            .iter()
            .find(|s| {
                s.name == name
                    && s.labels.len() == labels.len()
                    && labels
                        .iter()
                        .all(|(k, v)| s.labels.get(*k).map(String::as_str) == Some(*v))
            })
            .map(|s| s.value)
    }

    /// Every sample named `name`.
    pub fn series<'a>(&'a self, name: &'a str) -> impl Iterator<Item = &'a Sample> + 'a {
        self.samples.iter().filter(move |s| s.name == name)
    }

    /// The `# TYPE` of a family.
    pub fn family_type(&self, family: &str) -> Option<&str> {
        self.families.get(family).map(|f| f.kind.as_str())
    }
}

fn err(line: usize, message: impl Into<String>) -> ParseError {
    ParseError {
        line,
        message: message.into(),
    }
}

fn is_metric_name(s: &str) -> bool {
    let mut c = s.chars();
    matches!(c.next(), Some(ch) if ch.is_ascii_alphabetic() || ch == '_' || ch == ':')
        && c.all(|ch| ch.is_ascii_alphanumeric() || ch == '_' || ch == ':')
}

fn is_label_name(s: &str) -> bool {
    let mut c = s.chars();
    matches!(c.next(), Some(ch) if ch.is_ascii_alphabetic() || ch == '_')
        && c.all(|ch| ch.is_ascii_alphanumeric() || ch == '_')
}

/// A float as the format writes it.
pub fn parse_value(s: &str) -> Option<f64> {
    match s {
        "+Inf" | "Inf" => Some(f64::INFINITY),
        "-Inf" => Some(f64::NEG_INFINITY),
        "NaN" => Some(f64::NAN),
        _ => {
            // Rust's parser accepts "inf"/"infinity"; the format does not.
            if s.chars()
                .any(|c| c.is_ascii_alphabetic() && c != 'e' && c != 'E')
            {
                return None;
            }
            s.parse().ok()
        }
    }
}

/// The family a sample name belongs to, given the declared families.
fn family_of<'a>(name: &'a str, families: &BTreeMap<String, FamilyInfo>) -> Option<&'a str> {
    // The classic format names a counter's family with its `_total` (as Go's client does).
    if let Some(f) = families.get(name) {
        if f.kind != "histogram" {
            return Some(name);
        }
    }
    for (suffix, kinds) in [
        ("_total", &["counter"][..]),
        ("_created", &["counter", "histogram", "summary"][..]),
        ("_bucket", &["histogram"][..]),
        ("_sum", &["histogram", "summary"][..]),
        ("_count", &["histogram", "summary"][..]),
    ] {
        if let Some(base) = name.strip_suffix(suffix) {
            if families
                .get(base)
                .is_some_and(|f| kinds.contains(&f.kind.as_str()))
            {
                return Some(base);
            }
        }
    }
    None
}

/// The sample names a family of `kind` may have.
fn sample_names(family: &str, kind: &str) -> Vec<String> {
    let suffixes: &[&str] = match kind {
        "counter" => &["", "_total", "_created"],
        "histogram" => &["_bucket", "_sum", "_count", "_created"],
        "summary" => &["", "_sum", "_count", "_created"],
        _ => &[""],
    };
    suffixes.iter().map(|s| format!("{family}{s}")).collect()
}

fn parse_labels(s: &str, line: usize) -> Result<(BTreeMap<String, String>, &str), ParseError> {
    // `s` starts after '{'.
    let mut labels = BTreeMap::new();
    let mut rest = s;
    loop {
        rest = rest.trim_start();
        if let Some(r) = rest.strip_prefix('}') {
            return Ok((labels, r));
        }
        let eq = rest
            .find('=')
            .ok_or_else(|| err(line, "a label without `=`"))?;
        let name = rest[..eq].trim();
        if !is_label_name(name) {
            return Err(err(line, format!("`{name}` is not a valid label name")));
        }
        rest = rest[eq + 1..].trim_start();
        let body = rest
            .strip_prefix('"')
            .ok_or_else(|| err(line, format!("the value of label `{name}` is not quoted")))?;
        let mut value = String::new();
        let mut chars = body.char_indices();
        let end = loop {
            match chars.next() {
                None => return Err(err(line, format!("label `{name}`: unterminated value"))),
                Some((i, '"')) => break i,
                Some((_, '\\')) => match chars.next() {
                    Some((_, '\\')) => value.push('\\'),
                    Some((_, '"')) => value.push('"'),
                    Some((_, 'n')) => value.push('\n'),
                    other => {
                        return Err(err(
                            line,
                            format!("label `{name}`: bad escape {:?}", other.map(|o| o.1)),
                        ))
                    }
                },
                Some((_, c)) => value.push(c),
            }
        };
        if labels.insert(name.to_string(), value).is_some() {
            return Err(err(line, format!("label `{name}` given twice")));
        }
        rest = body[end + 1..].trim_start();
        if let Some(r) = rest.strip_prefix(',') {
            rest = r;
        } else if !rest.starts_with('}') {
            return Err(err(line, "expected `,` or `}` after a label"));
        }
    }
}

/// Parses a scrape.
///
/// # Errors
/// The first line that breaks the format, with its number (from 1).
pub fn parse(text: &str) -> Result<Exposition, ParseError> {
    let mut out = Exposition::default();
    let mut seen: HashSet<(String, Vec<(String, String)>)> = HashSet::new();
    for (i, raw) in text.lines().enumerate() {
        let line = i + 1;
        let l = raw.trim();
        if l.is_empty() {
            continue;
        }
        if let Some(comment) = l.strip_prefix('#') {
            let mut parts = comment.trim_start().splitn(3, ' ');
            match parts.next() {
                Some("HELP") => {
                    let name = parts.next().unwrap_or_default();
                    if !is_metric_name(name) {
                        return Err(err(line, format!("HELP: `{name}` is not a metric name")));
                    }
                    let help = parts.next().unwrap_or_default();
                    let help = help.replace("\\n", "\n").replace("\\\\", "\\");
                    out.families.entry(name.to_string()).or_default().help = Some(help);
                }
                Some("TYPE") => {
                    let name = parts.next().unwrap_or_default();
                    if !is_metric_name(name) {
                        return Err(err(line, format!("TYPE: `{name}` is not a metric name")));
                    }
                    let kind = parts.next().unwrap_or_default().trim();
                    if !["counter", "gauge", "histogram", "summary", "untyped"].contains(&kind) {
                        return Err(err(
                            line,
                            format!("TYPE of `{name}`: unknown type `{kind}`"),
                        ));
                    }
                    let f = out.families.entry(name.to_string()).or_default();
                    if !f.kind.is_empty() {
                        return Err(err(line, format!("`{name}` has a second TYPE line")));
                    }
                    let names = sample_names(name, kind);
                    if out.samples.iter().any(|s| names.contains(&s.name)) {
                        return Err(err(line, format!("TYPE of `{name}` after its samples")));
                    }
                    f.kind = kind.to_string();
                }
                _ => {} // Other comments are allowed.
            }
            continue;
        }
        let name_end = l.find(['{', ' ', '\t']).unwrap_or(l.len());
        let name = &l[..name_end];
        if !is_metric_name(name) {
            return Err(err(line, format!("`{name}` is not a metric name")));
        }
        let (labels, rest) = match l[name_end..].strip_prefix('{') {
            Some(r) => parse_labels(r, line)?,
            None => (BTreeMap::new(), &l[name_end..]),
        };
        let mut fields = rest.split_whitespace();
        let value_text = fields
            .next()
            .ok_or_else(|| err(line, format!("`{name}` has no value")))?;
        let value = parse_value(value_text)
            .ok_or_else(|| err(line, format!("`{name}`: `{value_text}` is not a number")))?;
        let timestamp_ms = match fields.next() {
            None => None,
            Some(t) => Some(
                t.parse::<i64>()
                    .map_err(|_| err(line, format!("`{name}`: bad timestamp `{t}`")))?,
            ),
        };
        if let Some(extra) = fields.next() {
            return Err(err(line, format!("`{name}`: unexpected `{extra}`")));
        }
        if family_of(name, &out.families).is_none() {
            return Err(err(
                line,
                format!("sample `{name}` belongs to no family declared by a TYPE line"),
            ));
        }
        let key = (
            name.to_string(),
            labels
                .iter()
                .map(|(k, v)| (k.clone(), v.clone()))
                .collect::<Vec<_>>(),
        );
        if !seen.insert(key) {
            return Err(err(
                line,
                format!("series `{name}` {labels:?} appears twice"),
            ));
        }
        out.samples.push(Sample {
            name: name.to_string(),
            labels,
            value,
            timestamp_ms,
        });
    }
    check_histograms(&out)?;
    Ok(out)
}

/// Buckets cumulative, `+Inf` present and equal to `_count`.
fn check_histograms(e: &Exposition) -> Result<(), ParseError> {
    for (name, f) in &e.families {
        if f.kind != "histogram" {
            continue;
        }
        let bucket = format!("{name}_bucket");
        // Group the buckets by their labels other than `le`.
        let mut groups: BTreeMap<Vec<(String, String)>, Vec<(f64, f64)>> = BTreeMap::new();
        for s in e.series(&bucket) {
            let le = s
                .labels
                .get("le")
                .and_then(|v| parse_value(v))
                .ok_or_else(|| err(0, format!("{bucket}: a bucket without a numeric `le`")))?;
            let rest: Vec<_> = s
                .labels
                .iter()
                .filter(|(k, _)| *k != "le")
                .map(|(k, v)| (k.clone(), v.clone()))
                .collect();
            groups.entry(rest).or_default().push((le, s.value));
        }
        for (rest, mut buckets) in groups {
            buckets.sort_by(|a, b| a.0.total_cmp(&b.0));
            if buckets.windows(2).any(|w| w[1].1 < w[0].1) {
                return Err(err(
                    0,
                    format!("{bucket} {rest:?}: buckets are not cumulative"),
                ));
            }
            let last = buckets.last().expect("a group has a bucket");
            if last.0 != f64::INFINITY {
                return Err(err(0, format!("{bucket} {rest:?}: no `+Inf` bucket")));
            }
            let count_name = format!("{name}_count");
            let labels: Vec<(&str, &str)> =
                rest.iter().map(|(k, v)| (k.as_str(), v.as_str())).collect();
            if let Some(count) = e.value(&count_name, &labels) {
                if count != last.1 {
                    return Err(err(
                        0,
                        format!(
                            "{count_name} {rest:?} is {count}, the +Inf bucket {}",
                            last.1
                        ),
                    ));
                }
            }
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    const GOOD: &str = "# HELP a_total Things.\n# TYPE a_total counter\na_total 3\n\
# TYPE g gauge\ng{x=\"1\",y=\"q\\\"uote\\\\\\n\"} -1.5e-3 1700000000000\ng{x=\"2\"} NaN\n\
# TYPE h histogram\nh_bucket{le=\"0.1\"} 1\nh_bucket{le=\"+Inf\"} 2\nh_sum 0.3\nh_count 2\n";

    #[test]
    fn parses_types_labels_escapes_values_and_timestamps() {
        let e = parse(GOOD).unwrap();
        assert_eq!(e.family_type("a_total"), Some("counter"));
        assert_eq!(e.families["a_total"].help.as_deref(), Some("Things."));
        assert_eq!(e.value("a_total", &[]), Some(3.0));
        let g = e.series("g").next().unwrap();
        assert_eq!(g.labels["y"], "q\"uote\\\n");
        assert_eq!(g.value, -1.5e-3);
        assert_eq!(g.timestamp_ms, Some(1_700_000_000_000));
        assert!(e.value("g", &[("x", "2")]).unwrap().is_nan());
        assert_eq!(e.value("h_count", &[]), Some(2.0));
    }

    #[test]
    fn rejects_what_a_scraper_would() {
        let cases = [
            ("x 1\n", "no family"),
            ("# TYPE x gauge\nx{a=1} 1\n", "not quoted"),
            ("# TYPE x gauge\nx one\n", "not a number"),
            ("# TYPE x gauge\nx inf\n", "not a number"),
            ("# TYPE x gauge\nx 1\nx 2\n", "twice"),
            ("# TYPE x gauge\n# TYPE x gauge\n", "second TYPE"),
            ("# TYPE x widget\n", "unknown type"),
            ("# TYPE 1x gauge\n", "not a metric name"),
            ("# TYPE x gauge\nx{a=\"1\" 1\n", "expected"),
            (
                "# TYPE h histogram\nh_bucket{le=\"1\"} 2\nh_bucket{le=\"+Inf\"} 1\n",
                "cumulative",
            ),
            ("# TYPE h histogram\nh_bucket{le=\"1\"} 2\n", "+Inf"),
            (
                "# TYPE h histogram\nh_bucket{le=\"+Inf\"} 2\nh_count 3\n",
                "+Inf bucket",
            ),
            ("# TYPE c counter\nc_bucket 1\n", "no family"),
            ("# TYPE g gauge\ng_total 1\n", "no family"),
            (
                "# TYPE x gauge\nx 1\n# TYPE x_total counter\nx 2\n",
                "twice",
            ),
            ("x_total 1\n# TYPE x_total counter\n", "no family"),
        ];
        for (text, want) in cases {
            let e = parse(text).expect_err(text);
            assert!(e.to_string().contains(want), "{text:?}: {e}");
        }
        assert_eq!(parse("# TYPE x gauge\nx 1\nx 2\n").unwrap_err().line, 3);
    }
}
