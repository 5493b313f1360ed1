//! `[control]`: the control socket (pwfcctl's way in) and who may change the
//! loop through it.

use crate::Validator;
use serde::{Deserialize, Serialize};

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ControlConfig {
    /// The socket's path; empty: the default for the prefix
    /// (`protocol::control::default_socket`).
    pub socket: String,
    /// Permission bits of the socket, octal. 0660: the daemon's user and
    /// `socket_group` connect; nobody else.
    pub socket_mode: String,
    /// Group that owns the socket (a name or a number); empty: the daemon's own.
    pub socket_group: String,
    /// Users (names or uids) who may change the loop; everyone who can
    /// connect may read. The daemon's own user always may.
    pub operators: Vec<String>,
    /// Groups (names or gids) whose members may change the loop.
    pub operator_groups: Vec<String>,
    /// Connections served at once; more are told so and closed.
    pub max_clients: u32,
    /// Of those, kept for operators: a peer that may only read cannot hold
    /// more than `max_clients − operator_slots`, so it cannot lock the
    /// operators out.
    pub operator_slots: u32,
    /// A connection that sends no request for this long is closed (a
    /// `subscribe` stream, which the daemon writes to, is not idle).
    pub idle_timeout_s: f64,
}

impl Default for ControlConfig {
    fn default() -> Self {
        ControlConfig {
            socket: String::new(),
            socket_mode: "0660".into(),
            socket_group: String::new(),
            operators: Vec::new(),
            operator_groups: Vec::new(),
            max_clients: 128,
            operator_slots: 16,
            idle_timeout_s: 60.0,
        }
    }
}

impl ControlConfig {
    /// The socket's mode bits.
    pub fn socket_mode_bits(&self) -> Option<u32> {
        u32::from_str_radix(self.socket_mode.trim_start_matches("0o"), 8)
            .ok()
            .filter(|m| *m <= 0o777)
    }

    /// The longest socket path a Unix socket takes (sun_path, less its NUL).
    pub const MAX_SOCKET_PATH: usize = 107;

    pub(crate) fn validate(&self, v: &mut Validator) {
        if self.socket.len() > Self::MAX_SOCKET_PATH {
            v.push_str(
                "control.socket",
                &self.socket,
                &format!("a path of at most {} bytes", Self::MAX_SOCKET_PATH),
                "a Unix socket's path is limited by the kernel (sun_path)",
            );
        }
        if self.socket_mode_bits().is_none() {
            v.push_str(
                "control.socket_mode",
                &self.socket_mode,
                "octal permission bits such as \"0660\"",
                "the socket's mode decides who may connect",
            );
        }
        v.range(
            "control.max_clients",
            self.max_clients as f64,
            1.0,
            4096.0,
            "each connection is a task in the control server",
        );
        if self.max_clients >= 2 {
            v.range(
                "control.operator_slots",
                self.operator_slots as f64,
                1.0,
                self.max_clients as f64 - 1.0,
                "connections kept for operators: at least 1, and fewer than control.max_clients so that readers may connect",
            );
        }
        v.range(
            "control.idle_timeout_s",
            self.idle_timeout_s,
            1.0,
            86400.0,
            "seconds a connection may stay open without a request",
        );
        for (key, list) in [
            ("control.operators", &self.operators),
            ("control.operator_groups", &self.operator_groups),
        ] {
            for name in list {
                if name.is_empty() || name.contains(char::is_whitespace) {
                    v.push_str(
                        key,
                        name,
                        "user or group names, or numeric ids",
                        "an empty or spaced name matches nobody",
                    );
                }
            }
        }
    }
}
