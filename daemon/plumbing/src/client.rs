//! A client of the control socket (protocol::control): what pwfcctl and
//! `pwfcctl experiment onoff` talk to the daemon with.

use protocol::control::{self, Command, Reply, Status};
use std::io::{BufRead, BufReader, Write};
use std::os::unix::net::UnixStream;
use std::path::Path;
use std::time::Duration;

const CLOSED: &str = "the daemon closed the connection";
const NOT_SENT: &str = "cannot send the request";

/// Why a call did not succeed.
#[derive(Debug)]
pub enum Failure {
    /// No daemon answers on any candidate socket.
    Connect(String),
    /// The daemon answered with an error.
    Reply(Reply),
    /// The connection failed or the reply was unreadable.
    Io(String),
}

/// A connection to a daemon's control socket.
pub struct Client {
    reader: BufReader<UnixStream>,
    writer: UnixStream,
    next_id: u64,
    /// Where it connected, for [`Client::call`]'s one reconnection.
    path: std::path::PathBuf,
    timeout_s: f64,
}

impl std::fmt::Display for Failure {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Failure::Connect(m) | Failure::Io(m) => f.write_str(m),
            Failure::Reply(r) => f.write_str(
                r.error
                    .as_ref()
                    .map_or("an error without a reason", |e| e.message.as_str()),
            ),
        }
    }
}

impl std::error::Error for Failure {}

impl Client {
    /// Connect to `socket`, or to the daemon on `prefix` where the default
    /// paths say ([`control::candidate_sockets`]); replies wait `timeout_s`.
    pub fn connect(socket: Option<&Path>, prefix: &str, timeout_s: f64) -> Result<Client, Failure> {
        let candidates = match socket {
            Some(p) => vec![p.to_path_buf()],
            None => control::candidate_sockets(prefix),
        };
        let mut tried = Vec::new();
        for path in &candidates {
            match Self::open(path, timeout_s) {
                Ok(c) => return Ok(c),
                Err(e) => tried.push(format!("{}: {e}", path.display())),
            }
        }
        Err(Failure::Connect(format!(
            "no pwfcd answers for prefix {:?} (tried {}). Is it running (systemctl status pwfcd)? Give the socket with --socket or $PWFC_SOCKET.",
            prefix,
            tried.join("; ")
        )))
    }

    fn open(path: &Path, timeout_s: f64) -> Result<Client, String> {
        let s = UnixStream::connect(path).map_err(|e| e.to_string())?;
        let t = Some(Duration::from_secs_f64(timeout_s.max(0.1)));
        s.set_read_timeout(t).ok();
        s.set_write_timeout(t).ok();
        let writer = s.try_clone().map_err(|e| e.to_string())?;
        Ok(Client {
            reader: BufReader::new(s),
            writer,
            next_id: 1,
            path: path.to_path_buf(),
            timeout_s,
        })
    }

    /// Send a request; returns its id.
    pub fn send(&mut self, c: &Command) -> Result<u64, Failure> {
        let id = self.next_id;
        self.next_id += 1;
        self.writer
            .write_all(control::request_line(id, c).as_bytes())
            .map_err(|e| Failure::Io(format!("{NOT_SENT}: {e}")))?;
        Ok(id)
    }

    /// The next reply line (a stream's event or an answer).
    pub fn receive(&mut self) -> Result<Reply, Failure> {
        let mut line = String::new();
        match self.reader.read_line(&mut line) {
            Ok(0) => Err(Failure::Io(CLOSED.into())),
            Ok(_) => serde_json::from_str(&line)
                .map_err(|e| Failure::Io(format!("unreadable reply {line:?}: {e}"))),
            Err(e) => Err(Failure::Io(format!("no reply: {e}"))),
        }
    }

    /// Send a request and wait for its reply's result. The daemon closes a
    /// connection idle for `control.idle_timeout_s` without reading from it
    /// again: a request that finds it closed (refused on sending, or the
    /// connection ended before any reply) was never seen, and is sent once
    /// more on a new connection to the same socket.
    pub fn call(&mut self, c: &Command) -> Result<serde_json::Value, Failure> {
        match self.call_once(c) {
            Err(Failure::Io(why)) if why.starts_with(CLOSED) || why.starts_with(NOT_SENT) => {
                let fresh = Self::open(&self.path, self.timeout_s).map_err(|e| {
                    Failure::Io(format!(
                        "{why}; connecting again to {}: {e}",
                        self.path.display()
                    ))
                })?;
                *self = Client {
                    next_id: self.next_id,
                    ..fresh
                };
                self.call_once(c)
            }
            other => other,
        }
    }

    fn call_once(&mut self, c: &Command) -> Result<serde_json::Value, Failure> {
        let id = self.send(c)?;
        loop {
            let r = self.receive()?;
            if r.id != id && r.id != 0 {
                continue;
            }
            return if r.ok {
                Ok(r.result.unwrap_or_default())
            } else {
                Err(Failure::Reply(r))
            };
        }
    }

    /// Stop waiting for replies (a stream that has no end of its own).
    pub fn wait_forever(&mut self) {
        self.reader.get_ref().set_read_timeout(None).ok();
    }

    /// The daemon's status.
    pub fn status(&mut self) -> Result<Status, Failure> {
        let v = self.call(&Command::Status)?;
        serde_json::from_value(v).map_err(|e| Failure::Io(format!("unreadable status: {e}")))
    }
}
