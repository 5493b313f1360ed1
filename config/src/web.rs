//! `[web]`: `pwfcd web`, the browser view of a running daemon.

use crate::Validator;
use serde::{Deserialize, Serialize};

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct WebConfig {
    /// Address and port the view listens on. Loopback by default; any
    /// other address is the operator's explicit choice (warned in the log).
    pub bind: String,
    /// A file holding the operator credential (at least 16 characters,
    /// sent as the `X-Pwfc-Token` header); empty: the view is read-only.
    pub token_file: String,
    /// The directory of the on/off experiment the page shows (the `--out`
    /// of `pwfcctl experiment onoff` or `pwfcd experiment onoff`: its
    /// summary.md, timeseries.png and histogram.png); empty: none.
    pub onoff_dir: String,
}

impl Default for WebConfig {
    fn default() -> Self {
        WebConfig {
            bind: "127.0.0.1:8740".into(),
            token_file: String::new(),
            onoff_dir: String::new(),
        }
    }
}

impl WebConfig {
    /// The address to listen on, if it reads as one.
    pub fn bind_addr(&self) -> Option<std::net::SocketAddr> {
        self.bind.parse().ok()
    }

    pub(crate) fn validate(&self, v: &mut Validator) {
        if self.bind_addr().is_none() {
            v.push_str(
                "web.bind",
                &format!("{:?}", self.bind),
                "an IP address and port, such as \"127.0.0.1:8740\"",
                "the address pwfcd web listens on",
            );
        }
    }
}
