//! Scene errors: every problem names the key path it is about.
use std::fmt;

/// One problem with one key of a scene, e.g. `time.end: must be >= 0, got -1`.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct FieldError {
    /// Dotted key path (`output.fields[2]`), or empty for the whole file.
    pub path: String,
    /// What was wrong and what was expected.
    pub message: String,
}

impl fmt::Display for FieldError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        if self.path.is_empty() {
            f.write_str(&self.message)
        } else {
            write!(f, "{}: {}", self.path, self.message)
        }
    }
}

/// Every problem found in a scene, in the order the keys were read.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub struct SceneError {
    /// At least one error.
    pub errors: Vec<FieldError>,
}

impl SceneError {
    /// A scene error with a single problem.
    pub fn one(path: impl Into<String>, message: impl Into<String>) -> Self {
        SceneError {
            errors: vec![FieldError {
                path: path.into(),
                message: message.into(),
            }],
        }
    }

    /// Whether any error names exactly this key path.
    pub fn names(&self, path: &str) -> bool {
        self.errors.iter().any(|e| e.path == path)
    }
}

impl fmt::Display for SceneError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        for (i, e) in self.errors.iter().enumerate() {
            if i > 0 {
                f.write_str("\n")?;
            }
            write!(f, "{e}")?;
        }
        Ok(())
    }
}

/// Collects errors while a scene is read, so that one pass reports all of them.
#[derive(Debug, Default)]
pub struct Errors(std::cell::RefCell<Vec<FieldError>>);

impl Errors {
    /// Records a problem with `path`.
    pub fn push(&self, path: impl Into<String>, message: impl Into<String>) {
        self.0.borrow_mut().push(FieldError {
            path: path.into(),
            message: message.into(),
        });
    }

    /// True when nothing has been recorded.
    pub fn is_empty(&self) -> bool {
        self.0.borrow().is_empty()
    }

    /// `Ok(value)` when no error was recorded, else every error.
    pub fn into_result<T>(self, value: T) -> Result<T, SceneError> {
        let errors = self.0.into_inner();
        if errors.is_empty() {
            Ok(value)
        } else {
            Err(SceneError { errors })
        }
    }
}
