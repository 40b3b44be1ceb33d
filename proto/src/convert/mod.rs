//! Conversions between the wire types (prost, [`crate::v1`]) and the domain types of
//! `drfsearch-sim`, once, for both ends of the wire.
//!
//! Why here: the coordinator decodes inline scenes and shard results and encodes leases; the
//! worker decodes leases and encodes results. Had each its own copy, a distributed search could
//! drift from the in-process one; had one end's crate hold them, the other would link it (the
//! worker would link the coordinator, SQLite included, for this alone). Ballista keeps its
//! protobuf serde in the core crate that scheduler and executor share in the same way. The
//! proto crate depends on `sim` (the domain has no wire types to depend back on), so these are
//! trait impls on the generated types, `From` for encoding and `TryFrom` for decoding.
//!
//! Decoding checks what the domain needs (finite numbers, known enum values, consistent
//! lengths) and reports every bad field at once as [`Violations`], with paths relative to the
//! message decoded (`frames[3].agents[1].x`); callers put them under the message's own path
//! with [`Violations::under`]. Limits that are a server's choice (most agents, steps, scenes)
//! are not checked here: the coordinator resolves and checks requests against its own
//! configuration. Encoding never fails.
//!
//! - [`scenario`]: scenario windows (leases, inline scenes);
//! - [`results`]: metrics, cost terms and combination results (GetSceneResults);
//! - [`columns`]: a shard's results in columns (CompleteShard) and their checks;
//! - [`params`]: DRF parameters, cost weights, validator thresholds, and the window a request's
//!   settings ask for;
//! - [`inline`]: a request's dataset references replaced by the windows they name.

pub mod columns;
pub mod inline;
pub mod params;
pub mod results;
pub mod scenario;

use std::fmt;

/// One bad field of a message.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct FieldViolation {
    /// Dotted path of the field in the message (`scenes[2].inline.frames[0].ego.x`).
    pub field: String,
    /// What is wrong with it, for a person.
    pub description: String,
}

impl FieldViolation {
    pub fn new(field: impl Into<String>, description: impl Into<String>) -> Self {
        Self {
            field: field.into(),
            description: description.into(),
        }
    }
}

/// Most violations a [`Violations`] keeps: past these only a count is kept, so a message with
/// millions of bad fields (a frame of millions of empty agents) costs its first few and a
/// number, and the error that reaches the client stays small.
pub const MAX_VIOLATIONS: usize = 100;

/// Every bad field found while decoding a message (or validating a request), in the order
/// found: the first [`MAX_VIOLATIONS`] of them, and how many more there were.
#[derive(Debug, Clone, Default, PartialEq, Eq, thiserror::Error)]
pub struct Violations(pub Vec<FieldViolation>, u64);

impl fmt::Display for Violations {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        // The count first: a message cut short still says how many there were.
        if self.1 > 0 {
            write!(f, "{} problems, the first {}: ", self.count(), self.0.len())?;
        }
        // A run of the same problem at fields that differ only in their indices (every scene
        // naming the same unreadable dataset) is said once, with its first and last field.
        let mut i = 0;
        while i < self.0.len() {
            let v = &self.0[i];
            let kind = indices_blanked(&v.field);
            let same = self.0[i + 1..]
                .iter()
                .take_while(|w| w.description == v.description && indices_blanked(&w.field) == kind)
                .count();
            if i > 0 {
                f.write_str("; ")?;
            }
            if same >= 2 {
                let last = &self.0[i + same].field;
                write!(
                    f,
                    "{} (and {same} more of its kind, to {last}): {}",
                    v.field, v.description
                )?;
                i += same + 1;
            } else {
                write!(f, "{}: {}", v.field, v.description)?;
                i += 1;
            }
        }
        if self.1 > 0 {
            write!(f, "; and {} more", self.1)?;
        }
        Ok(())
    }
}

/// `field` with every run of digits replaced by `#`: `scenes[3].agents[12]` is
/// `scenes[#].agents[#]`.
fn indices_blanked(field: &str) -> String {
    let mut out = String::with_capacity(field.len());
    for c in field.chars() {
        if !c.is_ascii_digit() {
            out.push(c);
        } else if !out.ends_with('#') {
            out.push('#');
        }
    }
    out
}

impl Violations {
    /// One violation.
    pub fn one(field: impl Into<String>, description: impl Into<String>) -> Self {
        let mut v = Violations::default();
        v.push(field, description);
        v
    }

    pub fn push(&mut self, field: impl Into<String>, description: impl Into<String>) {
        if self.0.len() < MAX_VIOLATIONS {
            self.0.push(FieldViolation::new(field, description));
        } else {
            self.1 += 1;
        }
    }

    /// As [`Violations::push`], building the strings only when the violation is kept (the
    /// hot paths of per-agent and per-step checks).
    pub fn push_with(
        &mut self,
        field: impl FnOnce() -> String,
        description: impl FnOnce() -> String,
    ) {
        if self.0.len() < MAX_VIOLATIONS {
            self.0.push(FieldViolation::new(field(), description()));
        } else {
            self.1 += 1;
        }
    }

    /// Adds a violation when `v` is not finite; returns whether it was.
    pub fn finite(&mut self, field: impl FnOnce() -> String, v: f64) -> bool {
        if v.is_finite() {
            true
        } else {
            self.push_with(field, || format!("must be finite, got {v}"));
            false
        }
    }

    pub fn is_empty(&self) -> bool {
        self.0.is_empty() && self.1 == 0
    }

    /// How many violations were found, kept or not.
    pub fn count(&self) -> u64 {
        self.0.len() as u64 + self.1
    }

    /// How many violations were found past the [`MAX_VIOLATIONS`] kept.
    pub fn omitted(&self) -> u64 {
        self.1
    }

    /// The same violations with `prefix` in front of each path: `frames[0].ego` under
    /// `scenes[1].inline` is `scenes[1].inline.frames[0].ego`; an empty path becomes `prefix`.
    #[must_use]
    pub fn under(mut self, prefix: &str) -> Self {
        for v in &mut self.0 {
            v.field = join(prefix, &v.field);
        }
        self
    }

    /// Appends `other`'s violations, each under `prefix` (see [`Violations::under`]), keeping
    /// at most [`MAX_VIOLATIONS`] in all.
    pub fn extend_under(&mut self, prefix: &str, other: Violations) {
        self.append(other.under(prefix));
    }

    /// Appends `other`'s violations, keeping at most [`MAX_VIOLATIONS`] in all.
    pub fn append(&mut self, other: Violations) {
        let room = MAX_VIOLATIONS.saturating_sub(self.0.len());
        let n = other.0.len();
        self.0.extend(other.0.into_iter().take(room));
        self.1 += other.1 + n.saturating_sub(room) as u64;
    }

    /// `Ok(value)` when nothing was reported, otherwise the violations.
    pub fn into_result<T>(self, value: T) -> Result<T, Violations> {
        if self.is_empty() {
            Ok(value)
        } else {
            Err(self)
        }
    }
}

/// `path.field`, or either alone when the other is empty (`field` may start with `[i]`).
pub(crate) fn join(path: &str, field: &str) -> String {
    match (path.is_empty(), field.is_empty()) {
        (true, _) => field.to_string(),
        (false, true) => path.to_string(),
        (false, false) if field.starts_with('[') => format!("{path}{field}"),
        (false, false) => format!("{path}.{field}"),
    }
}

#[cfg(test)]
mod fuzz_props;

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn only_the_first_violations_are_kept_and_the_rest_counted() {
        let mut v = Violations::default();
        for i in 0..(MAX_VIOLATIONS + 5) {
            v.push_with(|| format!("f[{i}]"), || "bad".into());
        }
        assert_eq!(
            (v.0.len(), v.omitted(), v.count()),
            (MAX_VIOLATIONS, 5, 105)
        );
        let mut w = Violations::one("x", "bad");
        w.extend_under("s", v);
        assert_eq!((w.0.len(), w.omitted()), (MAX_VIOLATIONS, 6));
        assert_eq!(w.0[1].field, "s.f[0]");
        assert!(
            w.to_string()
                .starts_with("106 problems, the first 100: x: bad; "),
            "{w}"
        );
        assert!(w.to_string().ends_with("; and 6 more"), "{w}");
        assert!(!w.is_empty());
    }

    #[test]
    fn the_same_problem_at_fields_of_one_kind_is_said_once() {
        let mut v = Violations::one("settings.steps", "must be positive");
        for i in 0..30 {
            v.push(
                format!("scenes[{i}].dataset.dataset_path"),
                "cannot read the dataset",
            );
        }
        v.push("scenes[30].dataset.scene_index", "cannot read the dataset");
        v.push("scenes[31].agents[0]", "unknown");
        v.push("scenes[32].agents[1]", "unknown");
        assert_eq!(
            v.to_string(),
            "settings.steps: must be positive; scenes[0].dataset.dataset_path (and 29 more of its \
             kind, to scenes[29].dataset.dataset_path): cannot read the dataset; \
             scenes[30].dataset.scene_index: cannot read the dataset; scenes[31].agents[0]: \
             unknown; scenes[32].agents[1]: unknown"
        );
        // The kept list is unchanged: every field is still there for the status details.
        assert_eq!(v.count(), 34);
    }

    #[test]
    fn paths_join_under_a_prefix() {
        let mut v = Violations::default();
        v.push("frames[0].ego", "required");
        v.push("", "bad");
        v.push("[2].x", "must be finite");
        let v = v.under("scenes[1].inline");
        let fields: Vec<_> = v.0.iter().map(|f| f.field.as_str()).collect();
        assert_eq!(
            fields,
            [
                "scenes[1].inline.frames[0].ego",
                "scenes[1].inline",
                "scenes[1].inline[2].x"
            ]
        );
        assert_eq!(
            v.to_string(),
            "scenes[1].inline.frames[0].ego: required; scenes[1].inline: bad; \
             scenes[1].inline[2].x: must be finite"
        );
    }
}
