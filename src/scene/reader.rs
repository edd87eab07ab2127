//! Typed reading of one TOML table with defaults, range checks and
//! unknown-key detection, reporting each problem under its key path.
//!
//! Solvers read their `[params]` and `[method]` tables through this so that
//! every preset parameter has a default, every bad value names its key, and
//! keys nobody read are reported as unknown instead of silently ignored.
use std::cell::RefCell;
use std::collections::BTreeSet;

use toml::{Table, Value};

use super::error::Errors;

/// A range a number must fall in.
#[derive(Debug, Clone, Copy)]
pub enum Bound {
    /// Any finite number.
    Any,
    /// `> 0`.
    Positive,
    /// `>= 0`.
    NonNegative,
    /// `lo <= x <= hi`.
    Within(f64, f64),
}

impl Bound {
    fn check(self, x: f64) -> Result<(), String> {
        if !x.is_finite() {
            return Err(format!("must be a finite number, got {x}"));
        }
        match self {
            Bound::Any => Ok(()),
            Bound::Positive if x > 0.0 => Ok(()),
            Bound::Positive => Err(format!("must be > 0, got {x}")),
            Bound::NonNegative if x >= 0.0 => Ok(()),
            Bound::NonNegative => Err(format!("must be >= 0, got {x}")),
            Bound::Within(lo, hi) if (lo..=hi).contains(&x) => Ok(()),
            Bound::Within(lo, hi) => Err(format!("must be in [{lo}, {hi}], got {x}")),
        }
    }
}

/// Describes a TOML value's type for error messages.
pub fn type_name(v: &Value) -> &'static str {
    match v {
        Value::String(_) => "a string",
        Value::Integer(_) => "an integer",
        Value::Float(_) => "a number",
        Value::Boolean(_) => "a boolean",
        Value::Datetime(_) => "a datetime",
        Value::Array(_) => "an array",
        Value::Table(_) => "a table",
    }
}

/// Reads the keys of one table; call [`TableReader::finish`] when done to
/// report the keys that were never read.
pub struct TableReader<'a> {
    path: String,
    table: &'a Table,
    read: RefCell<BTreeSet<String>>,
    errors: &'a Errors,
}

impl<'a> TableReader<'a> {
    /// A reader of `table`, found at key path `path` ("" for the top level).
    pub fn new(path: impl Into<String>, table: &'a Table, errors: &'a Errors) -> Self {
        TableReader {
            path: path.into(),
            table,
            read: RefCell::new(BTreeSet::new()),
            errors,
        }
    }

    /// The full path of `key` in this table.
    pub fn key_path(&self, key: &str) -> String {
        if self.path.is_empty() {
            key.to_string()
        } else {
            format!("{}.{}", self.path, key)
        }
    }

    /// Records an error against `key`.
    pub fn error(&self, key: &str, message: impl Into<String>) {
        self.errors.push(self.key_path(key), message);
    }

    /// Whether the key is present (and marks it read).
    pub fn has(&self, key: &str) -> bool {
        self.read.borrow_mut().insert(key.to_string());
        self.table.contains_key(key)
    }

    fn get(&self, key: &str) -> Option<&'a Value> {
        self.read.borrow_mut().insert(key.to_string());
        self.table.get(key)
    }

    fn number(&self, key: &str, v: &Value) -> Option<f64> {
        match v {
            Value::Float(x) => Some(*x),
            Value::Integer(i) => Some(*i as f64),
            other => {
                self.error(key, format!("expected a number, got {}", type_name(other)));
                None
            }
        }
    }

    /// An optional number within `bound`.
    pub fn opt_f64(&self, key: &str, bound: Bound) -> Option<f64> {
        let x = self.number(key, self.get(key)?)?;
        match bound.check(x) {
            Ok(()) => Some(x),
            Err(msg) => {
                self.error(key, msg);
                None
            }
        }
    }

    /// A number within `bound`, `default` when absent (or invalid, with the error recorded).
    pub fn f64(&self, key: &str, default: f64, bound: Bound) -> f64 {
        self.opt_f64(key, bound).unwrap_or(default)
    }

    /// A number that must be present.
    pub fn required_f64(&self, key: &str, bound: Bound) -> Option<f64> {
        if !self.table.contains_key(key) {
            self.error(key, "missing; expected a number");
            self.read.borrow_mut().insert(key.to_string());
            return None;
        }
        self.opt_f64(key, bound)
    }

    /// A non-negative integer within `[lo, hi]`.
    pub fn usize(&self, key: &str, default: usize, lo: usize, hi: usize) -> usize {
        let Some(v) = self.get(key) else {
            return default;
        };
        match v {
            Value::Integer(i) if *i >= lo as i64 && (*i as u64) <= hi as u64 => *i as usize,
            Value::Integer(i) => {
                self.error(key, format!("must be an integer in [{lo}, {hi}], got {i}"));
                default
            }
            other => {
                self.error(
                    key,
                    format!("expected an integer, got {}", type_name(other)),
                );
                default
            }
        }
    }

    /// A boolean.
    pub fn bool(&self, key: &str, default: bool) -> bool {
        match self.get(key) {
            None => default,
            Some(Value::Boolean(b)) => *b,
            Some(other) => {
                self.error(key, format!("expected a boolean, got {}", type_name(other)));
                default
            }
        }
    }

    /// An optional string.
    pub fn opt_string(&self, key: &str) -> Option<String> {
        match self.get(key)? {
            Value::String(s) => Some(s.clone()),
            other => {
                self.error(key, format!("expected a string, got {}", type_name(other)));
                None
            }
        }
    }

    /// A string that must be one of `choices`.
    pub fn choice(&self, key: &str, default: &str, choices: &[&str]) -> String {
        match self.opt_string(key) {
            None => default.to_string(),
            Some(s) if choices.contains(&s.as_str()) => s,
            Some(s) => {
                self.error(
                    key,
                    format!(
                        "unknown value \"{s}\"; expected one of {}",
                        choices.join(", ")
                    ),
                );
                default.to_string()
            }
        }
    }

    /// A fixed-length array of numbers, e.g. a point `[x, y]`.
    pub fn array<const N: usize>(&self, key: &str, default: [f64; N]) -> [f64; N] {
        let Some(v) = self.get(key) else {
            return default;
        };
        let Value::Array(items) = v else {
            self.error(
                key,
                format!("expected an array of {N} numbers, got {}", type_name(v)),
            );
            return default;
        };
        if items.len() != N {
            self.error(
                key,
                format!(
                    "expected an array of {N} numbers, got {} items",
                    items.len()
                ),
            );
            return default;
        }
        let mut out = default;
        for (i, item) in items.iter().enumerate() {
            match item {
                Value::Float(x) if x.is_finite() => out[i] = *x,
                Value::Integer(n) => out[i] = *n as f64,
                other => {
                    self.errors.push(
                        format!("{}[{i}]", self.key_path(key)),
                        format!("expected a finite number, got {}", type_name(other)),
                    );
                    return default;
                }
            }
        }
        out
    }

    /// A list of strings.
    pub fn strings(&self, key: &str) -> Option<Vec<String>> {
        let v = self.get(key)?;
        let Value::Array(items) = v else {
            self.error(
                key,
                format!("expected an array of strings, got {}", type_name(v)),
            );
            return None;
        };
        let mut out = Vec::with_capacity(items.len());
        for (i, item) in items.iter().enumerate() {
            match item {
                Value::String(s) => out.push(s.clone()),
                other => {
                    self.errors.push(
                        format!("{}[{i}]", self.key_path(key)),
                        format!("expected a string, got {}", type_name(other)),
                    );
                    return None;
                }
            }
        }
        Some(out)
    }

    /// A nested table (empty when absent); finish it as any other.
    pub fn table(&self, key: &str) -> Option<TableReader<'a>> {
        match self.get(key) {
            None => None,
            Some(Value::Table(t)) => Some(TableReader::new(self.key_path(key), t, self.errors)),
            Some(other) => {
                self.error(key, format!("expected a table, got {}", type_name(other)));
                None
            }
        }
    }

    /// Reports every key of the table that was never read as unknown.
    pub fn finish(self) {
        let read = self.read.borrow();
        for key in self.table.keys() {
            if !read.contains(key) {
                let expected: Vec<&str> = read.iter().map(String::as_str).collect();
                let hint = if expected.is_empty() {
                    "this table takes no keys".to_string()
                } else {
                    format!("expected one of {}", expected.join(", "))
                };
                self.errors
                    .push(self.key_path(key), format!("unknown key; {hint}"));
            }
        }
    }
}
