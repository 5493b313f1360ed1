//! `[logging]`: the log level and format.

use crate::Validator;
use serde::{Deserialize, Serialize};

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum LogFormat {
    Text,
    Json,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct LoggingConfig {
    pub level: String,
    pub format: LogFormat,
}

impl Default for LoggingConfig {
    fn default() -> Self {
        LoggingConfig {
            level: "info".into(),
            format: LogFormat::Text,
        }
    }
}

impl LoggingConfig {
    pub(crate) fn validate(&self, v: &mut Validator) {
        if !["error", "warn", "info", "debug", "trace"].contains(&self.level.as_str()) {
            v.push_str(
                "logging.level",
                &format!("{:?}", self.level),
                "one of error, warn, info, debug, trace",
                "the level names of tracing",
            );
        }
    }
}
