//! docs/training.md has a row `` | `section.key` | `` for every field of `TrainConfig`'s sections
//! and `model.teacher`'s kinds, whose `kind` row names each kind; every `` `section.key` `` of its
//! prose is a real key. The names come from the types: serde's derived `Deserialize` hands them to
//! `deserialize_struct`, or to the error's `unknown_variant` / `unknown_field`.

use serde::de::value::MapDeserializer;
use serde::de::{Deserialize, Deserializer, Visitor};
use std::collections::BTreeSet;
use std::fmt;
use train::config::{
    DataSection, ModelSection, OptimSection, OutputSection, TeacherSection, TrainConfig,
};

/// Backticked names that are files, not keys (`model.safetensors`).
const FILES: [&str; 7] = [
    ".json",
    ".jsonl",
    ".safetensors",
    ".toml",
    ".md",
    ".png",
    ".bin",
];

/// The error that carries the names out (`Ok`), or anything else serde reports (`Err`).
#[derive(Debug)]
struct Found(Result<&'static [&'static str], String>);

impl fmt::Display for Found {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "{self:?}")
    }
}
impl std::error::Error for Found {}
impl serde::de::Error for Found {
    fn custom<T: fmt::Display>(msg: T) -> Self {
        Found(Err(msg.to_string()))
    }
    fn unknown_field(_: &str, expected: &'static [&'static str]) -> Self {
        Found(Ok(expected))
    }
    fn unknown_variant(_: &str, expected: &'static [&'static str]) -> Self {
        Found(Ok(expected))
    }
}

/// A deserializer that records the field names a struct asks for, then stops.
struct FieldRecorder;

impl<'de> Deserializer<'de> for FieldRecorder {
    type Error = Found;
    fn deserialize_any<V: Visitor<'de>>(self, _: V) -> Result<V::Value, Found> {
        Err(Found(Err("not a struct".into())))
    }
    fn deserialize_struct<V: Visitor<'de>>(
        self,
        _name: &'static str,
        fields: &'static [&'static str],
        _: V,
    ) -> Result<V::Value, Found> {
        Err(Found(Ok(fields)))
    }
    serde::forward_to_deserialize_any! {
        bool i8 i16 i32 i64 i128 u8 u16 u32 u64 u128 f32 f64 char str string bytes byte_buf
        option unit unit_struct newtype_struct seq tuple tuple_struct map enum identifier
        ignored_any
    }
}

fn names(result: Result<impl fmt::Debug, Found>) -> &'static [&'static str] {
    let Err(Found(Ok(names))) = result else {
        panic!("expected the type to report its names, got {result:?}")
    };
    names
}

fn fields<'de, T: Deserialize<'de> + fmt::Debug>() -> &'static [&'static str] {
    names(T::deserialize(FieldRecorder))
}

/// `model.teacher` (tagged by `kind`): an unknown kind names the kinds, an unknown key the fields.
fn teacher(entries: &[(&'static str, &'static str)]) -> &'static [&'static str] {
    let map = MapDeserializer::<_, Found>::new(entries.iter().copied());
    names(TeacherSection::deserialize(map))
}

/// The dotted key a backticked span starts with (`optim.steps = 500` → `optim.steps`).
fn key_of(span: &str) -> &str {
    let span = span.trim_start_matches(['[', '<']);
    let end = span.find(|c: char| !(c.is_ascii_lowercase() || "0123456789_.".contains(c)));
    span[..end.unwrap_or(span.len())].trim_end_matches('.')
}

#[test]
fn every_config_key_is_documented_in_training_md() {
    let sections = fields::<TrainConfig>();
    let types = [
        fields::<ModelSection>(),
        fields::<DataSection>(),
        fields::<OptimSection>(),
        fields::<OutputSection>(),
    ];
    assert_eq!(sections, ["model", "data", "optim", "output"]);
    let mut keys = BTreeSet::new();
    for (section, names) in sections.iter().zip(types) {
        keys.extend(names.iter().map(|n| format!("{section}.{n}")));
    }
    let kinds = teacher(&[("kind", "?")]);
    keys.insert("model.teacher.kind".to_string());
    for kind in kinds {
        let kind_fields = teacher(&[("kind", kind), ("?", "")]);
        keys.extend(kind_fields.iter().map(|f| format!("model.teacher.{f}")));
    }

    let path = concat!(env!("CARGO_MANIFEST_DIR"), "/../../docs/training.md");
    let doc = std::fs::read_to_string(path).expect("read docs/training.md");
    let first_span = |line: &str| line.split('`').nth(1).unwrap_or("").to_string();
    let rows: Vec<&str> = doc.lines().filter(|l| l.starts_with("| `")).collect();
    let documented: BTreeSet<String> = rows.iter().map(|l| first_span(l)).collect();
    let missing: Vec<&String> = keys.iter().filter(|k| !documented.contains(*k)).collect();

    let mut fenced = false; // code blocks are examples, not prose
    let prose = (doc.lines())
        .filter(|l| {
            fenced ^= l.starts_with("```");
            !fenced && !l.starts_with("```")
        })
        .collect::<Vec<_>>()
        .join("\n");
    let unknown: BTreeSet<&str> = (prose.split('`').skip(1).step_by(2))
        .map(key_of)
        .filter(|k| matches!(k.split_once('.'), Some((s, _)) if sections.contains(&s)))
        .filter(|k| !keys.contains(*k) && !FILES.iter().any(|f| k.ends_with(f)))
        .collect();

    let kind_row = rows.iter().find(|l| first_span(l) == "model.teacher.kind");
    let unnamed: Vec<&&str> = (kinds.iter())
        .filter(|k| !kind_row.is_some_and(|row| row.contains(&format!("`{k}`"))))
        .collect();

    assert!(
        missing.is_empty() && unknown.is_empty() && unnamed.is_empty(),
        "docs/training.md is out of step with crates/train/src/config.rs:\n\
         keys without a `| `key` |` row: {missing:?}\n\
         keys the page names that TrainConfig does not have: {unknown:?}\n\
         teacher kinds the `model.teacher.kind` row does not name: {unnamed:?}"
    );
}
