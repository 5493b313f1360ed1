//! The pwfcd configuration: one TOML file, every key with a documented
//! default (see [`DEFAULT_TOML`]), unknown keys rejected, every value checked
//! against its allowed range with a reason.
//!
//! Each section has its file, its type and its own `validate`: `loop.rs`
//! (`[loop]`), `reconstructor.rs`, `predictor.rs`, `supervisor.rs`,
//! `realtime.rs`, `service.rs`, `control.rs`, `logging.rs`, `hardware.rs`,
//! `sim.rs` (`[sim]` and its subsections). The rules that cross sections
//! are in `cross.rs`; the keys that change at run time in `runtime.rs`;
//! errors in `error.rs`.
//!
//! What it must never do: let anything start on a bad configuration, or
//! accept a key it does not know (a misspelt key is an error, not a
//! silent default).

mod control;
mod cpus;
mod cross;
mod error;
mod hardware;
mod link;
mod logging;
mod r#loop;
mod predictor;
mod realtime;
mod reconstructor;
mod runtime;
mod service;
mod sim;
mod stability;
mod supervisor;
mod web;

pub use control::ControlConfig;
pub use cpus::{online_cpus, parse_cpu_list};
pub use error::{ConfigError, Problem};
pub use hardware::{Backend, HardwareConfig};
pub use link::{Endpoint, LinkConfig};
pub use logging::{LogFormat, LoggingConfig};
pub use predictor::{PredictorConfig, Regularisation, Trainer};
pub use r#loop::LoopConfig;
pub use realtime::{GainPrecision, RealtimeConfig};
pub use reconstructor::{Pokes, ReconstructorConfig};
pub use runtime::{runtime_effect, RuntimeEffect, RUNTIME_KEYS};
pub use service::{HardwarePlacement, ServiceConfig};
pub use sim::*;
pub use stability::{integrator_gain_limit, integrator_is_stable};
pub use supervisor::SupervisorConfig;
pub use web::WebConfig;

use error::{syntax_error, with_retired_hint};
use serde::{Deserialize, Serialize};
use std::path::Path;

/// The largest configuration file read (the commented default is 20 KB).
pub const MAX_CONFIG_BYTES: u64 = 1 << 20;

/// The longest POL history n a filter may have (predictor.history); the
/// pipeline's history buffer is sized for it, so n can change at run time.
pub const MAX_HISTORY: u32 = 16;

/// The fewest held-out frames a filter is validated on (0.1 s at 1 kHz).
pub const MIN_VALIDATION_FRAMES: u32 = 100;

/// The complete default configuration, with a comment on every key.
/// `pwfcd config default` prints it; a test checks it equals [`Config::default`].
pub const DEFAULT_TOML: &str = include_str!("default.toml");

/// Every key of [`DEFAULT_TOML`] as Markdown: a table per section of the
/// key, its default and the comment the default file gives it (the
/// generated part of docs/configuration.md; `pwfcd config reference`
/// prints it, and a test checks the page holds it).
pub fn reference_markdown() -> String {
    let mut out = String::new();
    let mut comment: Vec<&str> = Vec::new();
    let mut section = String::new();
    // A key right after another, without a comment of its own, shares its.
    let mut previous: Option<String> = None;
    for line in DEFAULT_TOML.lines() {
        let line = line.trim_end();
        if let Some(name) = line.strip_prefix('[').and_then(|l| l.strip_suffix(']')) {
            section = name.to_string();
            out += &format!("\n### `[{section}]`\n\n| key | default | meaning |\n|---|---|---|\n");
            comment.clear();
            previous = None;
        } else if let Some(text) = line.strip_prefix('#') {
            comment.push(text.trim());
            previous = None;
        } else if let Some((key, value)) = line.split_once(" = ") {
            let meaning = match (&previous, comment.is_empty()) {
                (Some(p), true) => format!("As `{p}` above."),
                _ => comment.join(" ").replace('|', "\\|"),
            };
            previous = Some(format!("{section}.{key}"));
            out += &format!(
                "| `{section}.{key}` | `{}` | {meaning} |\n",
                value.replace('|', "\\|")
            );
            comment.clear();
        } else {
            // A blank line ends a comment that was not a key's (the file's
            // or a section's own words).
            comment.clear();
            previous = None;
        }
    }
    out
}

/// What the systemd deployment changes in the default: the socket's group
/// and the operators' group that `deploy/pwfcd.sysusers` creates. Each is
/// (the default's line, the deployment's line).
pub const DEPLOY_CHANGES: &[(&str, &str)] = &[
    ("socket_group = \"\"", "socket_group = \"pwfc-operators\""),
    (
        "operator_groups = []",
        "operator_groups = [\"pwfc-operators\"]",
    ),
];

/// `deploy/pwfcd.toml`: the default configuration, comments and all, with
/// [`DEPLOY_CHANGES`] made (`pwfcd config default --deploy` prints it; a
/// test checks the file in the repository is this text).
pub fn deploy_toml() -> String {
    let mut text = DEFAULT_TOML.replacen(
        "# Keys not listed here are errors. Units are in the key names.\n",
        "# Keys not listed here are errors. Units are in the key names.\n# The systemd deployment's copy (deploy/pwfcd.toml, from `pwfcd config default --deploy`):\n# the control socket belongs to the group pwfc-operators, whose members may change the loop.\n",
        1,
    );
    for (from, to) in DEPLOY_CHANGES {
        assert_eq!(text.matches(from).count(), 1, "{from} once in the default");
        text = text.replacen(from, to, 1);
    }
    text
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, Default)]
#[serde(deny_unknown_fields, default)]
pub struct Config {
    /// `[loop]`: the control law and the frame rate.
    pub r#loop: LoopConfig,
    pub reconstructor: ReconstructorConfig,
    pub predictor: PredictorConfig,
    pub realtime: RealtimeConfig,
    pub service: ServiceConfig,
    /// `[control]`: the control socket and who may change the loop.
    pub control: ControlConfig,
    pub logging: LoggingConfig,
    pub hardware: HardwareConfig,
    pub supervisor: SupervisorConfig,
    /// `[web]`: the browser view (`pwfcd web`).
    pub web: WebConfig,
    /// `[link]`: other hosts, over Zenoh (`pwfcd link`, `pwfcd trainer`).
    pub link: LinkConfig,
    pub sim: SimConfig,
}

impl Config {
    /// Read, parse and validate a config file.
    pub fn load(path: &Path, overrides: &[String]) -> Result<Config, ConfigError> {
        use std::io::Read;
        use std::os::unix::fs::OpenOptionsExt;
        let io = |error| ConfigError::Io {
            path: path.display().to_string(),
            error,
        };
        // A regular file only, opened without blocking (a FIFO would hang
        // the start), and no larger than a configuration can be.
        let mut file = std::fs::OpenOptions::new()
            .read(true)
            .custom_flags(libc::O_NONBLOCK)
            .open(path)
            .map_err(io)?;
        let meta = file.metadata().map_err(io)?;
        if !meta.is_file() || meta.len() > MAX_CONFIG_BYTES {
            return Err(io(std::io::Error::new(
                std::io::ErrorKind::InvalidInput,
                format!(
                    "not a configuration file: {} (a configuration is a regular file of at most {MAX_CONFIG_BYTES} bytes)",
                    if meta.is_file() { format!("{} bytes", meta.len()) } else { "not a regular file".into() }
                ),
            )));
        }
        let mut text = String::new();
        file.read_to_string(&mut text).map_err(io)?;
        Self::parse(&text, &path.display().to_string(), overrides)
    }

    /// The embedded default with optional `section.key=value` overrides.
    pub fn embedded(overrides: &[String]) -> Result<Config, ConfigError> {
        Self::parse("", "<embedded default>", overrides)
    }

    /// Parse TOML text named `source` (for messages), apply overrides, validate.
    pub fn parse(text: &str, source: &str, overrides: &[String]) -> Result<Config, ConfigError> {
        let mut config: Config = if overrides.is_empty() {
            toml::from_str(text).map_err(|e| syntax_error(text, source, &e))?
        } else {
            // The file on its own first: its own errors keep its name, line
            // and column instead of being blamed on the --set below.
            toml::from_str::<Config>(text).map_err(|e| syntax_error(text, source, &e))?;
            let mut table: toml::Table = text
                .parse()
                .map_err(|e: toml::de::Error| syntax_error(text, source, &e))?;
            for assignment in overrides {
                apply_override(&mut table, assignment)?;
            }
            let merged = toml::to_string(&table).expect("a TOML table serialises");
            toml::from_str(&merged).map_err(|e| ConfigError::Override {
                assignment: overrides.join(" "),
                message: with_retired_hint(e.message()),
            })?
        };
        // A setting given fixes what the worker would choose (the rule
        // `with_setting` applies too), unless the same file or --set asks
        // for the choice explicitly.
        for (setting, choice) in FIXED_BY {
            if gives(text, overrides, setting) && !gives(text, overrides, choice) {
                *config.choice_mut(choice) = false;
            }
        }
        let problems = config.validate();
        if problems.is_empty() {
            Ok(config)
        } else {
            Err(ConfigError::Invalid {
                source: source.to_string(),
                problems,
            })
        }
    }

    /// This configuration with one key changed at run time (the control
    /// socket's `set`): parsed and validated by the same code as the file,
    /// so combined limits (the integrator's stability at this m) are
    /// checked again. Only [`RUNTIME_KEYS`] may change.
    pub fn with_setting(&self, key: &str, value: toml::Value) -> Result<Config, ConfigError> {
        let refuse = |message: String| ConfigError::Setting {
            key: key.to_string(),
            message,
        };
        if runtime_effect(key).is_none() {
            let keys: Vec<&str> = RUNTIME_KEYS.iter().map(|(k, _)| *k).collect();
            let why = if self.get(key).is_some() {
                format!("{key} is fixed at start: change it in the config file and restart pwfcd")
            } else {
                format!("there is no key {key}")
            };
            return Err(refuse(format!(
                "{why}; keys that change while the loop runs: {}",
                keys.join(", ")
            )));
        }
        let mut table = toml::Table::try_from(self).expect("a config serialises");
        let (section, name) = key.split_once('.').expect("run-time keys have a section");
        let old = table
            .get(section)
            .and_then(|t| t.get(name))
            .cloned()
            .expect("a run-time key exists");
        // An integer for a float key is fine; anything else must match the type.
        let value = match (&old, value) {
            (toml::Value::Float(_), toml::Value::Integer(i)) => toml::Value::Float(i as f64),
            (_, v) => v,
        };
        if let toml::Value::Float(f) = value {
            if !f.is_finite() {
                return Err(refuse(format!("{key} must be a finite number")));
            }
        }
        if std::mem::discriminant(&old) != std::mem::discriminant(&value) {
            return Err(refuse(format!(
                "{key} takes a {}, not a {} (it is {old} now)",
                old.type_str(),
                value.type_str()
            )));
        }
        table
            .get_mut(section)
            .and_then(|t| t.as_table_mut())
            .expect("a section")
            .insert(name.to_string(), value);
        let mut config: Config = table
            .try_into()
            .map_err(|e: toml::de::Error| refuse(e.message().to_string()))?;
        // A setting given fixes what the worker would choose.
        if let Some(choice) = fixed_choice(key) {
            *config.choice_mut(choice) = false;
        }
        let problems = config.validate();
        if problems.is_empty() {
            Ok(config)
        } else {
            Err(ConfigError::Invalid {
                source: format!("set {key}"),
                problems,
            })
        }
    }

    /// The value of `section.key`, as TOML.
    pub fn get(&self, key: &str) -> Option<toml::Value> {
        let table = toml::Table::try_from(self).ok()?;
        lookup(&table, key)
    }

    /// Every run-time key ([`RUNTIME_KEYS`]) with its value, from one serialisation.
    pub fn runtime_settings(&self) -> Vec<(&'static str, toml::Value)> {
        let table = toml::Table::try_from(self).expect("a config serialises");
        RUNTIME_KEYS
            .iter()
            .filter_map(|(k, _)| lookup(&table, k).map(|v| (*k, v)))
            .collect()
    }

    /// Frame period in nanoseconds.
    pub fn frame_period_ns(&self) -> u64 {
        (1e9 / self.r#loop.frame_rate_hz).round() as u64
    }

    /// Every value outside its allowed range, each with the reason: each
    /// section's own rules (its file), then the rules that cross sections
    /// (`cross.rs`).
    pub fn validate(&self) -> Vec<Problem> {
        let mut v = Validator::default();
        self.r#loop.validate(&mut v);
        self.validate_loop_gains(&mut v);
        self.reconstructor.validate(&mut v);
        self.predictor.validate(&mut v);
        self.supervisor.validate(&mut v);
        self.service.validate(&mut v);
        self.realtime.validate(&mut v);
        self.control.validate(&mut v);
        self.logging.validate(&mut v);
        self.web.validate(&mut v);
        self.link.validate(&mut v);
        self.sim.validate(&mut v);
        self.validate_grabber_ring(&mut v);
        v.problems
    }
}

#[derive(Default)]
pub(crate) struct Validator {
    problems: Vec<Problem>,
}

impl Validator {
    pub(crate) fn range(&mut self, key: &str, value: f64, lo: f64, hi: f64, why: &str) {
        if !(value.is_finite() && value >= lo && value <= hi) {
            self.push(key, value, &format!("{lo} ≤ {key} ≤ {hi}"), why);
        }
    }
    pub(crate) fn push(&mut self, key: &str, value: f64, allowed: &str, why: &str) {
        self.push_str(key, &value.to_string(), allowed, why)
    }
    pub(crate) fn push_str(&mut self, key: &str, value: &str, allowed: &str, why: &str) {
        self.problems.push(Problem {
            key: key.into(),
            value: value.into(),
            allowed: allowed.into(),
            why: why.into(),
        });
    }
}

/// The settings that, once given (in the file, by --set or through the
/// control socket), fix what the worker would otherwise choose: (the
/// setting, the choice it turns off). The choice comes back by setting it
/// to true.
pub const FIXED_BY: [(&str, &str); 3] = [
    ("predictor.alpha_relative", "predictor.choose_alpha"),
    ("predictor.history", "predictor.choose_history"),
    ("predictor.mix", "predictor.choose_law"),
];

/// The choice `key` fixes when given ([`FIXED_BY`]).
pub fn fixed_choice(key: &str) -> Option<&'static str> {
    FIXED_BY.iter().find(|(s, _)| *s == key).map(|(_, c)| *c)
}

impl Config {
    /// The switch of a choice [`FIXED_BY`] names.
    fn choice_mut(&mut self, choice: &str) -> &mut bool {
        match choice {
            "predictor.choose_alpha" => &mut self.predictor.choose_alpha,
            "predictor.choose_history" => &mut self.predictor.choose_history,
            "predictor.choose_law" => &mut self.predictor.choose_law,
            other => unreachable!("{other} is not a choice of FIXED_BY"),
        }
    }
}

/// Whether the file `text` or one of `overrides` sets `key` (`section.name`).
fn gives(text: &str, overrides: &[String], key: &str) -> bool {
    let in_file = text
        .parse::<toml::Table>()
        .ok()
        .is_some_and(|t| lookup(&t, key).is_some());
    in_file
        || overrides
            .iter()
            .any(|o| o.split_once('=').is_some_and(|(k, _)| k.trim() == key))
}

/// `section.key` in a serialised configuration.
fn lookup(table: &toml::Table, key: &str) -> Option<toml::Value> {
    let (section, name) = key.split_once('.')?;
    table.get(section)?.get(name).cloned()
}

fn apply_override(table: &mut toml::Table, assignment: &str) -> Result<(), ConfigError> {
    let err = |message: &str| ConfigError::Override {
        assignment: assignment.to_string(),
        message: message.to_string(),
    };
    let (path, raw) = assignment
        .split_once('=')
        .ok_or_else(|| err("no '=' in the assignment"))?;
    let path: Vec<&str> = path.trim().split('.').collect();
    if path.iter().any(|p| p.is_empty()) {
        return Err(err("empty key"));
    }
    let raw = raw.trim();
    // A bare word that is not TOML (sky, kaon303) is taken as a string.
    let value = format!("v = {raw}")
        .parse::<toml::Table>()
        .ok()
        .and_then(|mut t| t.remove("v"))
        .unwrap_or_else(|| toml::Value::String(raw.to_string()));
    let (last, parents) = path.split_last().expect("non-empty path");
    let mut cursor = table;
    for part in parents {
        let entry = cursor
            .entry(part.to_string())
            .or_insert_with(|| toml::Value::Table(toml::Table::new()));
        cursor = entry
            .as_table_mut()
            .ok_or_else(|| err(&format!("`{part}` is a value, not a section")))?;
    }
    cursor.insert(last.to_string(), value);
    Ok(())
}

#[cfg(test)]
mod tests;
