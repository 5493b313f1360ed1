//! What is wrong with a configuration, said so that a person can fix it:
//! the key, the value, what is allowed and why; syntax errors with their
//! line and column; retired keys with what replaced them.

use std::fmt;

/// One value outside its allowed range.
#[derive(Debug, Clone, PartialEq)]
pub struct Problem {
    pub key: String,
    pub value: String,
    pub allowed: String,
    pub why: String,
}

impl fmt::Display for Problem {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(
            f,
            "{} = {} is not allowed: allowed {}; {}",
            self.key,
            Clipped(&self.value),
            self.allowed,
            self.why
        )
    }
}

/// Text from outside (a value, a parser's message quoting the input) as an
/// error shows it: at most [`CLIPPED_CHARS`] characters and how many more
/// there were, so a huge array is not echoed back whole.
struct Clipped<'a>(&'a str);

const CLIPPED_CHARS: usize = 300;

impl fmt::Display for Clipped<'_> {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        let total = self.0.chars().count();
        if total <= CLIPPED_CHARS {
            return f.write_str(self.0);
        }
        let head: String = self.0.chars().take(CLIPPED_CHARS).collect();
        write!(f, "{head}… ({} more characters)", total - CLIPPED_CHARS)
    }
}

/// Why a configuration could not be used.
#[derive(Debug)]
pub enum ConfigError {
    Io {
        path: String,
        error: std::io::Error,
    },
    Syntax {
        source: String,
        line: usize,
        column: usize,
        message: String,
    },
    Override {
        assignment: String,
        message: String,
    },
    Invalid {
        source: String,
        problems: Vec<Problem>,
    },
    /// A run-time `set` that cannot be applied.
    Setting {
        key: String,
        message: String,
    },
}

impl fmt::Display for ConfigError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            ConfigError::Io { path, error } => {
                write!(f, "cannot read config file {path}: {error}")
            }
            ConfigError::Syntax {
                source,
                line,
                column,
                message,
            } => write!(f, "{source}:{line}:{column}: {}", Clipped(message)),
            ConfigError::Override {
                assignment,
                message,
            } => write!(
                f,
                "--set {}: {} (write it as section.key=value, e.g. loop.gain=0.3)",
                Clipped(assignment),
                Clipped(message)
            ),
            ConfigError::Setting { key, message } => write!(f, "{key}: {}", Clipped(message)),
            ConfigError::Invalid { source, problems } => {
                write!(f, "{source}: {} invalid value(s):", problems.len())?;
                for p in problems {
                    write!(f, "\n  - {p}")?;
                }
                Ok(())
            }
        }
    }
}

impl std::error::Error for ConfigError {}

/// Keys an earlier pwfc read, and what replaced them: a config file or a
/// `--set` that still names one is told what to write instead.
const RETIRED_KEYS: &[(&str, &str)] = &[
    (
        "realtime.half_precision_gain",
        "renamed on 2026-12-17: write realtime.gain_precision = \"f32\", \"f16\" or \"bf16\" (false was \"f32\", true \"f16\"; the default is now \"bf16\")",
    ),
    (
        "sim.drop_frames_after_stall",
        "replaced on 2026-12-21: write sim.after_stall = \"burst\", \"drop\" or \"pause\" (true was \"drop\", false \"pause\"; the default is now \"burst\")",
    ),
];

/// serde's message for an unknown field, with what replaced it if it is a
/// retired key (serde names the field without its section).
pub(crate) fn with_retired_hint(message: &str) -> String {
    let hint = RETIRED_KEYS.iter().find(|(key, _)| {
        let field = key.rsplit('.').next().unwrap_or(key);
        message.contains(&format!("unknown field `{field}`"))
    });
    match hint {
        Some((key, what)) => format!("{key} was {what}"),
        None => message.to_string(),
    }
}

pub(crate) fn syntax_error(text: &str, source: &str, e: &toml::de::Error) -> ConfigError {
    let (line, column) = match e.span() {
        Some(span) => line_column(text, span.start),
        None => (1, 1),
    };
    ConfigError::Syntax {
        source: source.to_string(),
        line,
        column,
        message: with_retired_hint(e.message().trim()),
    }
}

/// 1-based line and column (in characters) of a byte offset.
fn line_column(text: &str, offset: usize) -> (usize, usize) {
    let before = &text[..offset.min(text.len())];
    let line = before.matches('\n').count() + 1;
    let column = before.rsplit('\n').next().map_or(0, |l| l.chars().count()) + 1;
    (line, column)
}
