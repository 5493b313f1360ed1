//! What `pwfcd link` and `pwfcd trainer` say to each other over Zenoh and
//! to the daemon: the key expressions, the announcement a far side builds
//! its services from, the far side's reports, and the link's status.
//!
//! On the network every key starts with `pwfc/PREFIX/`, PREFIX the loop's
//! `service.prefix`:
//!
//! | key                         | from → to                   | payload |
//! |-----------------------------|-----------------------------|---------|
//! | `pwfc/PREFIX/trs/SERVICE`   | the loop's link → far sides | one TRS sample's bytes as iceoryx2 holds them (header, then the slice); attachment: [`SampleStamp`] |
//! | `pwfc/PREFIX/link/announce` | the loop's link → far sides | [`Announce`] as JSON, every [`ANNOUNCE_INTERVAL_S`] |
//! | `pwfc/PREFIX/link/report/ZID` | a far side → the loop's link | [`PeerReport`] as JSON, every [`ANNOUNCE_INTERVAL_S`] |
//! | `pwfc/PREFIX/filter/offer`  | a trainer → the loop's link | a filter package (`telemetry::filter_file::package`) |
//!
//! Nothing else crosses: the loop's link subscribes to the reports and the
//! offers and to nothing that reaches the camera, the DM or the hardware
//! services.

use serde::{Deserialize, Serialize};

/// The root of every key pwfc puts on the network.
pub const KEY_ROOT: &str = "pwfc";

/// How often the loop's link announces itself and a far side reports.
pub const ANNOUNCE_INTERVAL_S: f64 = 0.5;

/// A far side that has not reported for this long is gone (status drops it).
pub const PEER_SILENT_S: f64 = 3.0;

/// The key of `tail` (`trs/pol`, `link/announce`, …) under `prefix`.
pub fn key(prefix: &str, tail: &str) -> String {
    format!("{KEY_ROOT}/{prefix}/{tail}")
}

/// The key of the offers a trainer sends.
pub fn offer_key(prefix: &str) -> String {
    key(prefix, "filter/offer")
}

/// The key of the loop link's announcement.
pub fn announce_key(prefix: &str) -> String {
    key(prefix, "link/announce")
}

/// The key a far side reports on (`zid`: its Zenoh id).
pub fn report_key(prefix: &str, zid: &str) -> String {
    key(prefix, &format!("link/report/{zid}"))
}

/// Every far side's reports.
pub fn reports_key(prefix: &str) -> String {
    key(prefix, "link/report/*")
}

/// The attachment of every forwarded sample: when the loop's link sent it
/// (CLOCK_REALTIME ns: the hosts' clocks must agree, by PTP or NTP, for
/// the latency to mean anything across machines) and how many samples of
/// that service the link had sent before it (a gap is a sample lost on the
/// way). 16 bytes, little-endian.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct SampleStamp {
    pub sent_unix_ns: u64,
    pub sequence: u64,
}

impl SampleStamp {
    pub const BYTES: usize = 16;

    pub fn to_bytes(self) -> [u8; 16] {
        let mut b = [0u8; 16];
        b[..8].copy_from_slice(&self.sent_unix_ns.to_le_bytes());
        b[8..].copy_from_slice(&self.sequence.to_le_bytes());
        b
    }

    pub fn from_bytes(b: &[u8]) -> Option<SampleStamp> {
        if b.len() != Self::BYTES {
            return None;
        }
        Some(SampleStamp {
            sent_unix_ns: u64::from_le_bytes(b[..8].try_into().ok()?),
            sequence: u64::from_le_bytes(b[8..].try_into().ok()?),
        })
    }
}

/// CLOCK_REALTIME now, ns since the Unix epoch.
pub fn unix_ns() -> u64 {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(0, |d| d.as_nanos() as u64)
}

/// One service the loop's link carries, as announced.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct AnnouncedService {
    /// The short name (`pol`, …: `protocol::services::Trs::key`).
    pub service: String,
    /// The slice length of its samples (0: a fixed-size sample).
    pub slice_len: usize,
    /// Bytes of one sample as forwarded.
    pub sample_bytes: usize,
}

/// What the loop's link announces: enough for a far side to make the same
/// services under its own prefix and for a trainer to train for this loop.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Announce {
    /// The loop's prefix.
    pub prefix: String,
    /// The pwfc interface version (`protocol::services::INTERFACE_VERSION`):
    /// a far side of another version refuses the link, naming both.
    pub interface_version: u32,
    pub services: Vec<AnnouncedService>,
    /// The actuators the POL has.
    pub actuators: usize,
    /// `telemetry::filter_file::geometry_fingerprint` of the loop's
    /// geometry: a filter trained for another is refused.
    pub geometry: String,
    /// The `[loop]` and `[predictor]` sections of the configuration the
    /// loop's host runs (the serving link's, which is the daemon's file),
    /// as JSON, and the daemon's running settings over them (key → value,
    /// the status's): a trainer trains with both.
    pub sections: serde_json::Value,
    pub settings: serde_json::Map<String, serde_json::Value>,
    /// Whether the daemon takes filters from a remote trainer
    /// (predictor.trainer is not "local").
    pub takes_filters: bool,
    /// The loop's frame rate over the last second, Hz.
    pub frame_rate_hz: f64,
}

/// Latencies in µs.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct LatencyUs {
    pub p50: f64,
    pub p99: f64,
    pub max: f64,
}

/// One service as a far side received it.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct ReceivedService {
    pub service: String,
    pub received: u64,
    /// Samples the loop's link sent that never arrived (sequence gaps).
    pub lost: u64,
    /// Samples that arrived and could not be published locally (wrong size).
    pub refused: u64,
    pub bytes: u64,
    /// Over the last report interval.
    pub samples_per_s: f64,
    pub mbytes_per_s: f64,
    /// The loop's link sent it → this side had it, over the run.
    pub latency_us: LatencyUs,
}

/// What a far side (`pwfcd link mirror`, `pwfcd trainer`) reports to the
/// loop's link.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct PeerReport {
    pub zid: String,
    /// "mirror" or "trainer".
    pub role: String,
    /// The host name the far side runs on.
    pub host: String,
    /// A mirror's local prefix, where its services appear.
    #[serde(default)]
    pub local_prefix: String,
    pub services: Vec<ReceivedService>,
    /// A trainer's last filter offered: its id and when (Unix s).
    #[serde(default)]
    pub last_offer: Option<(u64, f64)>,
}

/// One service as the loop's link forwards it.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct ForwardedService {
    pub service: String,
    pub forwarded: u64,
    /// Frames missing between the samples the link read from the loop's
    /// iceoryx2 service: the link fell behind (its buffer of
    /// link.buffer_frames overflowed, oldest first), or the loop itself
    /// lost frames (status's frames_lost says which).
    pub missed: u64,
    /// Samples Zenoh would not send (its session closing).
    #[serde(default)]
    pub failed: u64,
    pub bytes: u64,
    pub samples_per_s: f64,
    pub mbytes_per_s: f64,
}

/// The last filter a remote trainer offered, and what became of it.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct RemoteFilter {
    /// The trainer's id for it (the daemon renumbers what it accepts).
    pub offered_id: u64,
    /// The Zenoh id of the trainer.
    pub from: String,
    pub received_unix_s: f64,
    pub bytes: usize,
    pub accepted: bool,
    /// The daemon's or the link's words: validated and swapped in, or why not.
    pub message: String,
}

/// The loop's link as `pwfcctl status` shows it (the link reports it to
/// the daemon each [`ANNOUNCE_INTERVAL_S`]; the daemon keeps the last).
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct LinkStatus {
    /// The Zenoh endpoints it listens on.
    pub listen: Vec<String>,
    /// Whether the transport is TLS (mutual with client certificates).
    pub tls: bool,
    pub mtls: bool,
    pub zid: String,
    /// Far sides heard within [`PEER_SILENT_S`].
    pub peers: Vec<PeerReport>,
    pub services: Vec<ForwardedService>,
    pub last_filter: Option<RemoteFilter>,
    /// Far sides that went silent or disconnected since the start.
    pub peers_lost: u64,
    /// Seconds since the link's last report when the daemon built this
    /// status (filled by the daemon; over a few seconds: the link is gone).
    #[serde(default)]
    pub report_age_s: f64,
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_stamp_round_trips_and_a_wrong_length_is_refused() {
        let s = SampleStamp {
            sent_unix_ns: 1_766_000_000_123_456_789,
            sequence: 42,
        };
        assert_eq!(SampleStamp::from_bytes(&s.to_bytes()), Some(s));
        assert_eq!(SampleStamp::from_bytes(&[0; 15]), None);
        assert_eq!(key("pwfc", "trs/pol"), "pwfc/pwfc/trs/pol");
        assert_eq!(report_key("a", "z1"), "pwfc/a/link/report/z1");
    }
}
