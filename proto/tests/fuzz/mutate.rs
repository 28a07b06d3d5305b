//! Mutations of the README's example blocks: bit flips, truncations, insertions and
//! deletions, number substitutions, deleted and duplicated fields, replaced subtrees.

use super::*;

/// The README's valid examples, (type, body): what the mutations start from.
pub(super) fn examples() -> Vec<(String, String)> {
    let out: Vec<(String, String)> = readme_blocks()
        .into_iter()
        .filter_map(|(_, e, body)| match e {
            Expect::Valid(t) => Some((t, body)),
            Expect::Reject(..) => None,
        })
        .collect();
    assert!(out.len() >= 9, "README has {} examples", out.len());
    out
}

/// What replaces a number.
#[derive(Clone, Debug)]
pub(super) enum Sub {
    /// Must be refused: not JSON (`NaN`, `Infinity`), beyond f64 (`1e999`, huge
    /// exponents), or beyond ±1e12 (`1e13`).
    Refused(&'static str),
    /// The number negated.
    Negate,
    /// Anything else (zero, tiny exponents, long digit strings, bad syntax).
    Other(String),
}

#[derive(Clone, Debug)]
pub(super) enum Mutation {
    FlipBit(Index, u8),
    Truncate(Index),
    Insert(Index, char),
    Delete(Index),
    Number(Index, Sub),
    DeleteField(Index),
    DuplicateField(Index, bool),
    Replace(Index, Value),
    /// `depth` nested arrays (or objects) in place of a value, closed or not.
    DepthBomb(Index, usize, bool, bool),
    /// A string of `len` repetitions of `unit` (JSON-escaped text) in place of a value.
    LongString(Index, usize, &'static str),
}

pub(super) fn sub() -> impl Strategy<Value = Sub> {
    prop_oneof![
        6 => prop::sample::select(vec![
            "NaN", "-NaN", "Infinity", "-Infinity", "inf", "1e999", "-1e999", "1e13", "-1e13",
            "1.0e13", "1e+99999999999999999999", "-1e99999", "1e308", "1.7976931348623157e308",
            "123456789012345e300",
        ])
        .prop_map(Sub::Refused),
        2 => Just(Sub::Negate),
        3 => prop_oneof![
            prop::sample::select(vec![
                "0", "-0", "0.0", "1e-99999999999999", "1e-400", "5e-324", "1e12", "-1e12",
                "0.000000000000000000000000000001", "1.", ".5", "01", "+1", "0x10", "1e",
                "--1", "- 1", "1_000", "\"1\"", "null", "true", "[]", "{}",
            ])
            .prop_map(|s| Sub::Other(s.to_string())),
            (1usize..400).prop_map(|n| Sub::Other(format!("1{}", "0".repeat(n)))),
            (1usize..400).prop_map(|n| Sub::Other(format!("0.{}1", "0".repeat(n)))),
            any::<f64>().prop_map(|x| Sub::Other(format!("{x:e}"))),
        ],
    ]
}

pub(super) fn mutation() -> impl Strategy<Value = Mutation> {
    prop_oneof![
        3 => (any::<Index>(), 0u8..8).prop_map(|(i, b)| Mutation::FlipBit(i, b)),
        2 => any::<Index>().prop_map(Mutation::Truncate),
        3 => (
            any::<Index>(),
            prop_oneof![
                prop::sample::select(vec![
                    '{', '}', '[', ']', '"', ',', ':', '\\', '-', '.', 'e', '0', '9', ' ', '\n',
                    '\u{0}', '\u{7f}', 'é', '\u{feff}', '\u{10ffff}', '/', '*',
                ]),
                any::<char>(),
            ]
        )
            .prop_map(|(i, c)| Mutation::Insert(i, c)),
        3 => any::<Index>().prop_map(Mutation::Delete),
        8 => (any::<Index>(), sub()).prop_map(|(i, s)| Mutation::Number(i, s)),
        3 => any::<Index>().prop_map(Mutation::DeleteField),
        2 => (any::<Index>(), any::<bool>()).prop_map(|(i, same)| Mutation::DuplicateField(i, same)),
        4 => (any::<Index>(), tree()).prop_map(|(i, v)| Mutation::Replace(i, v)),
        1 => (
            any::<Index>(),
            prop::sample::select(vec![127usize, 128, 129, 1000, 10_000, 100_000, 200_000]),
            any::<bool>(),
            any::<bool>(),
        )
            .prop_map(|(i, d, closed, objects)| Mutation::DepthBomb(i, d, closed, objects)),
        1 => (
            any::<Index>(),
            prop_oneof![0usize..100, 60usize..70, 1000usize..1100, 100_000usize..300_000],
            prop::sample::select(vec!["a", "é", "\\u0000", "\\n", "\\\\", "/", "\\ud83d\\ude00", "\\ud800"]),
        )
            .prop_map(|(i, n, unit)| Mutation::LongString(i, n, unit)),
    ]
}

/// Byte ranges of the number tokens outside strings.
pub(super) fn number_spans(b: &[u8]) -> Vec<std::ops::Range<usize>> {
    let mut out = Vec::new();
    let mut in_string = false;
    let mut i = 0;
    while i < b.len() {
        let c = b[i];
        if in_string {
            match c {
                b'\\' => i += 1,
                b'"' => in_string = false,
                _ => {}
            }
            i += 1;
            continue;
        }
        match c {
            b'"' => {
                in_string = true;
                i += 1;
            }
            b'-' | b'0'..=b'9' => {
                let start = i;
                i += 1;
                while i < b.len() && matches!(b[i], b'0'..=b'9' | b'.' | b'e' | b'E' | b'+' | b'-')
                {
                    i += 1;
                }
                out.push(start..i);
            }
            _ => i += 1,
        }
    }
    out
}

#[derive(Clone, Debug)]
pub(super) enum Step {
    Key(String),
    At(usize),
}

/// Paths to every node of `v` (the root first), depth first.
pub(super) fn paths(v: &Value) -> Vec<Vec<Step>> {
    let mut out = Vec::new();
    let mut stack = vec![(v, Vec::new())];
    while let Some((v, path)) = stack.pop() {
        match v {
            Value::Object(m) => {
                for (k, c) in m {
                    let mut p = path.clone();
                    p.push(Step::Key(k.clone()));
                    stack.push((c, p));
                }
            }
            Value::Array(a) => {
                for (i, c) in a.iter().enumerate() {
                    let mut p = path.clone();
                    p.push(Step::At(i));
                    stack.push((c, p));
                }
            }
            _ => {}
        }
        out.push(path);
    }
    out
}

pub(super) fn node_mut<'a>(v: &'a mut Value, path: &[Step]) -> Option<&'a mut Value> {
    let mut v = v;
    for s in path {
        v = match s {
            Step::Key(k) => v.get_mut(k.as_str())?,
            Step::At(i) => v.get_mut(*i)?,
        };
    }
    Some(v)
}

pub(super) const PLACEHOLDER: &str = "\u{1}dyad-fuzz-placeholder\u{1}";

/// Replaces node `which` of the document by raw JSON text.
pub(super) fn replace_raw(doc: &mut Vec<u8>, which: &Index, raw: &str) {
    let Ok(mut v) = serde_json::from_slice::<Value>(doc) else {
        return;
    };
    let p = paths(&v);
    let path = &p[which.index(p.len())];
    if let Some(n) = node_mut(&mut v, path) {
        *n = Value::String(PLACEHOLDER.into());
    }
    let text = v.to_string();
    let quoted = serde_json::to_string(PLACEHOLDER).unwrap_or_default();
    *doc = text.replacen(&quoted, raw, 1).into_bytes();
}

/// Object members in document order: (path of the object, key).
pub(super) fn members(v: &Value) -> Vec<(Vec<Step>, String)> {
    let mut out = Vec::new();
    for path in paths(v) {
        let mut node = v;
        for s in &path {
            node = match s {
                Step::Key(k) => &node[k.as_str()],
                Step::At(i) => &node[*i],
            };
        }
        if let Value::Object(m) = node {
            for k in m.keys() {
                out.push((path.clone(), k.clone()));
            }
        }
    }
    out
}

/// Writes `v` as JSON, with the member `dup` (counted across the document) written
/// twice: the second time with the same value or with `null`.
pub(super) fn write_dup(v: &Value, dup: usize, same: bool, seen: &mut usize, out: &mut String) {
    match v {
        Value::Object(m) => {
            out.push('{');
            let mut first = true;
            for (k, c) in m {
                let this = *seen;
                *seen += 1;
                let copies = if this == dup { 2 } else { 1 };
                for copy in 0..copies {
                    if !first {
                        out.push(',');
                    }
                    first = false;
                    out.push_str(&serde_json::to_string(k).unwrap_or_default());
                    out.push(':');
                    if copy == 1 && !same {
                        out.push_str("null");
                    } else {
                        write_dup(c, dup, same, seen, out);
                    }
                }
            }
            out.push('}');
        }
        Value::Array(a) => {
            out.push('[');
            for (i, c) in a.iter().enumerate() {
                if i > 0 {
                    out.push(',');
                }
                write_dup(c, dup, same, seen, out);
            }
            out.push(']');
        }
        leaf => out.push_str(&leaf.to_string()),
    }
}

/// Applies `m` to `doc`; `true` if it substituted a number that must be refused.
pub(super) fn apply(doc: &mut Vec<u8>, m: &Mutation) -> bool {
    match m {
        Mutation::FlipBit(i, bit) => {
            if !doc.is_empty() {
                let at = i.index(doc.len());
                doc[at] ^= 1 << bit;
            }
        }
        Mutation::Truncate(i) => {
            let at = i.index(doc.len() + 1);
            doc.truncate(at);
        }
        Mutation::Insert(i, c) => {
            let at = i.index(doc.len() + 1);
            let mut buf = [0u8; 4];
            let bytes = c.encode_utf8(&mut buf).as_bytes().to_vec();
            doc.splice(at..at, bytes);
        }
        Mutation::Delete(i) => {
            if !doc.is_empty() {
                doc.remove(i.index(doc.len()));
            }
        }
        Mutation::Number(i, s) => {
            let spans = number_spans(doc);
            if spans.is_empty() {
                return false;
            }
            let span = spans[i.index(spans.len())].clone();
            let text = match s {
                Sub::Refused(t) => t.to_string(),
                Sub::Negate => match doc[span.start] {
                    b'-' => String::from_utf8_lossy(&doc[span.start + 1..span.end]).into_owned(),
                    _ => format!("-{}", String::from_utf8_lossy(&doc[span.clone()])),
                },
                Sub::Other(t) => t.clone(),
            };
            doc.splice(span, text.into_bytes());
            return matches!(s, Sub::Refused(_));
        }
        Mutation::DeleteField(i) => {
            let Ok(mut v) = serde_json::from_slice::<Value>(doc) else {
                return false;
            };
            let ms = members(&v);
            if ms.is_empty() {
                return false;
            }
            let (path, k) = &ms[i.index(ms.len())];
            if let Some(Value::Object(o)) = node_mut(&mut v, path) {
                o.remove(k.as_str());
            }
            *doc = v.to_string().into_bytes();
        }
        Mutation::DuplicateField(i, same) => {
            let Ok(v) = serde_json::from_slice::<Value>(doc) else {
                return false;
            };
            let n = members(&v).len();
            if n == 0 {
                return false;
            }
            let mut out = String::new();
            write_dup(&v, i.index(n), *same, &mut 0, &mut out);
            *doc = out.into_bytes();
        }
        Mutation::Replace(i, with) => {
            replace_raw(doc, i, &with.to_string());
        }
        Mutation::DepthBomb(i, depth, closed, objects) => {
            let (open, close) = if *objects {
                ("{\"a\":", "}")
            } else {
                ("[", "]")
            };
            let mut raw = open.repeat(*depth);
            if *closed {
                raw.push_str(if *objects { "1" } else { "" });
                raw.push_str(&close.repeat(*depth));
            }
            replace_raw(doc, i, &raw);
        }
        Mutation::LongString(i, len, unit) => {
            let raw = format!("\"{}\"", unit.repeat(*len));
            replace_raw(doc, i, &raw);
        }
    }
    false
}

impl Mutation {
    /// The mutation for logs, without pages of nested brackets.
    pub(super) fn describe(&self) -> String {
        match self {
            Mutation::DepthBomb(_, d, closed, objects) => format!(
                "DepthBomb(depth {d}, {}, {})",
                if *closed { "closed" } else { "open" },
                if *objects { "objects" } else { "arrays" }
            ),
            Mutation::LongString(_, n, unit) => format!("LongString({n} × {unit:?})"),
            m => shorten(&format!("{m:?}"), 120),
        }
    }
}
