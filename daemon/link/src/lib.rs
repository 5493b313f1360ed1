//! pwfc beyond one host, over Zenoh (docs/link.md).
//!
//! - [`serve`]: `pwfcd link serve`, beside the daemon. It subscribes to
//!   the chosen TRS services like any recorder (the loop never waits for
//!   it: its iceoryx2 buffers overflow oldest first, counted), puts each
//!   sample once on the network, and takes filters a remote trainer offers,
//!   checks them and hands them to the daemon, which validates them on its
//!   own POL. It publishes nothing into the loop's iceoryx2 services and
//!   subscribes on the network to nothing but the far sides' reports and
//!   the offers.
//! - [`mirror`]: `pwfcd link mirror`, on another host: the same services
//!   under a local prefix, so `pwfcd record` and the Python subscriber work
//!   there unchanged.
//! - [`trainer`]: `pwfcd trainer`, on another host: builds the filter from
//!   the POL it hears and offers it back.
//!
//! Why Zenoh's own crate and not iceoryx2's Zenoh tunnel: the tunnel
//! (iceoryx2 0.10's link crates) calls itself a prototype and carries every
//! service it discovers in both directions, the camera's and the DM's among
//! them; here each direction is one explicit list (telemetry out, filters
//! in), with pwfc's counters for what was dropped where.

pub mod mirror;
pub mod serve;
pub mod trainer;

use anyhow::{anyhow, Context};
use config::{Endpoint, LinkConfig};
use protocol::services::{FrameMetrics, Payload, TelemetryHeader, Trs};
use protocol::CommandHeader;

/// Which end of the link a Zenoh session is.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Side {
    /// `pwfcd link serve`: listens on `link.listen`.
    Serve,
    /// `pwfcd link mirror`, `pwfcd trainer`: connect to `link.connect`.
    Connect,
}

/// Zenoh's configuration for one side, from `[link]` alone (never from
/// Zenoh's own files or environment): no multicast scouting and no
/// gossip (nothing is found or announced beyond the endpoints given), the
/// serving side a peer that listens on `link.listen` only, a connecting
/// side a peer of `link.connect` that listens on nothing; TLS from the
/// configured files when an endpoint is tls/.
pub fn zenoh_config(link: &LinkConfig, side: Side) -> anyhow::Result<zenoh::Config> {
    let mut c = zenoh::Config::default();
    let set = |c: &mut zenoh::Config, key: &str, value: String| {
        c.insert_json5(key, &value)
            .map_err(|e| anyhow!("Zenoh setting {key} = {value}: {e}"))
    };
    let list = |v: &[String]| serde_json::to_string(v).expect("strings serialise");
    for e in link.listen.iter().chain(&link.connect) {
        Endpoint::parse(e).map_err(|why| anyhow!("[link]: {why}"))?;
    }
    match side {
        Side::Serve => {
            set(&mut c, "mode", "\"peer\"".into())?;
            set(&mut c, "listen/endpoints", list(&link.listen))?;
            set(&mut c, "connect/endpoints", "[]".into())?;
        }
        Side::Connect => {
            // A peer that listens on nothing and keeps trying its endpoints
            // (the serving side may start later, or come back after a cut).
            set(&mut c, "mode", "\"peer\"".into())?;
            set(&mut c, "connect/endpoints", list(&link.connect))?;
            set(&mut c, "listen/endpoints", "[]".into())?;
            set(&mut c, "connect/timeout_ms", "0".into())?;
            set(&mut c, "connect/exit_on_failure", "true".into())?;
        }
    }
    // Room for 16 batches (1 MiB) in the send queue; a sample waits for
    // room (the serving link publishes with CongestionControl::Block: its
    // own thread waits, never the loop, whose samples meanwhile queue in the
    // link's iceoryx2 buffer, link.buffer_frames, and past it are lost
    // oldest first, counted as missed). A link that stays full for 2 s is
    // closed (a dead network), and the link goes on without that peer.
    // With Zenoh's defaults (2 batches, drop after 1 ms) a 60 s run at 1 kHz
    // lost 17 samples of each service on the way here, 2026-12-25.
    set(&mut c, "transport/link/tx/queue/size/data", "16".into())?;
    set(
        &mut c,
        "transport/link/tx/queue/congestion_control/block/wait_before_close",
        "2000000".into(),
    )?;
    set(&mut c, "scouting/multicast/enabled", "false".into())?;
    set(&mut c, "scouting/gossip/enabled", "false".into())?;
    // Zenoh's admin space answers queries about this process; pwfc asks it
    // nothing, so nobody else may either.
    set(&mut c, "adminspace/enabled", "false".into())?;
    if link.uses_tls() {
        let file = |key: &str, path: &str| -> anyhow::Result<String> {
            check_pem(key, path)?;
            Ok(serde_json::to_string(path).expect("a string serialises"))
        };
        set(
            &mut c,
            "transport/link/tls/root_ca_certificate",
            file("link.tls_root_ca", &link.tls_root_ca)?,
        )?;
        let (cert, key) = match side {
            Side::Serve => ("listen_certificate", "listen_private_key"),
            Side::Connect => ("connect_certificate", "connect_private_key"),
        };
        if side == Side::Serve || link.mtls {
            set(
                &mut c,
                &format!("transport/link/tls/{cert}"),
                file("link.tls_certificate", &link.tls_certificate)?,
            )?;
            set(
                &mut c,
                &format!("transport/link/tls/{key}"),
                file("link.tls_private_key", &link.tls_private_key)?,
            )?;
        }
        set(
            &mut c,
            "transport/link/tls/enable_mtls",
            link.mtls.to_string(),
        )?;
    }
    Ok(c)
}

/// A certificate or key file must be a regular file that another user
/// cannot have replaced: owned by this user or root, not writable by
/// others (a private key not readable by them either).
fn check_pem(key: &str, path: &str) -> anyhow::Result<()> {
    use std::os::unix::fs::{MetadataExt, PermissionsExt};
    let meta = std::fs::symlink_metadata(path)
        .with_context(|| format!("{key} = {path:?}: cannot read it"))?;
    if !meta.is_file() {
        return Err(anyhow!(
            "{key} = {path:?} is not a regular file (a link or a directory): give the PEM file itself"
        ));
    }
    // SAFETY: geteuid has no preconditions.
    let me = unsafe { libc::geteuid() };
    let mode = meta.permissions().mode();
    if meta.uid() != me && meta.uid() != 0 {
        return Err(anyhow!(
            "{key} = {path:?} belongs to uid {}, not to this user (uid {me}) or root: another user could have put their own certificate there",
            meta.uid()
        ));
    }
    if mode & 0o022 != 0 {
        return Err(anyhow!(
            "{key} = {path:?} is writable by others (mode {:o}): `chmod go-w {path}`",
            mode & 0o777
        ));
    }
    if key == "link.tls_private_key" && mode & 0o044 != 0 {
        return Err(anyhow!(
            "{key} = {path:?} is readable by others (mode {:o}): `chmod 600 {path}`",
            mode & 0o777
        ));
    }
    Ok(())
}

/// Open a Zenoh session, naming the endpoints in the error. A connecting
/// side tries again each second until the serving side answers or `stop`
/// (None then).
pub fn open(
    link: &LinkConfig,
    side: Side,
    stop: &std::sync::atomic::AtomicBool,
) -> anyhow::Result<Option<zenoh::Session>> {
    use zenoh::Wait;
    let endpoints = match side {
        Side::Serve => &link.listen,
        Side::Connect => &link.connect,
    };
    let config = zenoh_config(link, side)?;
    let mut said = false;
    loop {
        match zenoh::open(config.clone()).wait() {
            Ok(s) => return Ok(Some(s)),
            Err(e) if side == Side::Connect => {
                if !said {
                    tracing::info!(connect = %endpoints.join(", "), error = %e, "waiting for the loop's link (pwfcd link serve) to answer; trying each second");
                    said = true;
                }
                for _ in 0..10 {
                    if stop.load(std::sync::atomic::Ordering::Relaxed) {
                        return Ok(None);
                    }
                    std::thread::sleep(std::time::Duration::from_millis(100));
                }
            }
            Err(e) => {
                return Err(anyhow!(
                    "cannot listen on {}: {e} (is another pwfcd link serve running, or the port taken?)",
                    endpoints.join(", ")
                ))
            }
        }
    }
}

/// The services of `link.services`, in [`Trs::ALL`]'s order.
pub fn chosen(link: &LinkConfig) -> Vec<Trs> {
    Trs::ALL
        .into_iter()
        .filter(|t| link.services.iter().any(|s| s == t.key()))
        .collect()
}

/// The bytes of a value of a `#[repr(C)]` header type with no padding.
fn bytes_of<H: Copy>(h: &H) -> &[u8] {
    // SAFETY: H is one of pwfc's wire headers (TelemetryHeader,
    // CommandHeader, FrameMetrics): repr(C), Copy, fields of 4 and 8 bytes
    // laid out without padding (their sizes are the sums of their fields,
    // checked by `the_wire_headers_have_no_padding`), so every byte is
    // initialised.
    unsafe { std::slice::from_raw_parts((h as *const H).cast::<u8>(), std::mem::size_of::<H>()) }
}

/// A header back from its bytes (`bytes` at least its size).
fn header_from<H: Copy + Default>(bytes: &[u8]) -> Option<H> {
    let n = std::mem::size_of::<H>();
    if bytes.len() < n {
        return None;
    }
    let mut h = H::default();
    // SAFETY: H is a plain repr(C) wire type of only integers and floats,
    // every bit pattern of which is a value; `bytes` holds n bytes.
    unsafe {
        std::ptr::copy_nonoverlapping(bytes.as_ptr(), (&mut h as *mut H).cast::<u8>(), n);
    }
    Some(h)
}

/// One TRS sample as it crosses: the header's bytes, then the slice's
/// values, little-endian (both hosts are: pwfc runs on x86-64 and aarch64).
pub fn encode_values<H: Copy>(header: &H, values: &[f32], out: &mut Vec<u8>) {
    out.clear();
    out.extend_from_slice(bytes_of(header));
    for v in values {
        out.extend_from_slice(&v.to_le_bytes());
    }
}

/// The inverse of [`encode_values`]: None when the bytes are not a header
/// and `len` values.
pub fn decode_values<H: Copy + Default>(
    bytes: &[u8],
    len: usize,
    values: &mut Vec<f32>,
) -> Option<H> {
    let h = header_from::<H>(bytes)?;
    let rest = &bytes[std::mem::size_of::<H>()..];
    if rest.len() != len * 4 {
        return None;
    }
    values.clear();
    values.extend(
        rest.chunks_exact(4)
            .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]])),
    );
    Some(h)
}

/// Bytes of one sample of `t` as it crosses, for slices of `len`.
pub fn wire_bytes(t: Trs, len: usize) -> usize {
    match t.payload() {
        Payload::Values => std::mem::size_of::<TelemetryHeader>() + 4 * len,
        Payload::Command => std::mem::size_of::<CommandHeader>() + 4 * len,
        Payload::Metrics => std::mem::size_of::<FrameMetrics>(),
    }
}

/// The frame counter of a sample as it crosses (every payload starts with
/// its header, whose first field is the frame counter).
pub fn frame_counter(bytes: &[u8]) -> Option<u64> {
    Some(u64::from_le_bytes(bytes.get(..8)?.try_into().ok()?))
}

/// This host's name, for the peers' reports.
pub fn host_name() -> String {
    std::fs::read_to_string("/proc/sys/kernel/hostname")
        .map(|s| s.trim().to_string())
        .unwrap_or_else(|_| "unknown".into())
}

/// Latency histogram in ns, 3 significant digits up to 100 s.
pub fn histogram() -> hdrhistogram::Histogram<u64> {
    hdrhistogram::Histogram::new_with_bounds(1, 100_000_000_000, 3).expect("valid bounds")
}

pub fn latency_us(h: &hdrhistogram::Histogram<u64>) -> protocol::link::LatencyUs {
    if h.is_empty() {
        return protocol::link::LatencyUs::default();
    }
    protocol::link::LatencyUs {
        p50: h.value_at_quantile(0.5) as f64 / 1e3,
        p99: h.value_at_quantile(0.99) as f64 / 1e3,
        max: h.max() as f64 / 1e3,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The headers' bytes are all fields: the sizes are the fields' sums.
    #[test]
    fn the_wire_headers_have_no_padding() {
        assert_eq!(std::mem::size_of::<TelemetryHeader>(), 8 * 3 + 4 + 4);
        assert_eq!(std::mem::size_of::<CommandHeader>(), 24);
        let m = FrameMetrics::default();
        let fields = std::mem::size_of_val(&m.header)
            + std::mem::size_of_val(&m.step)
            + std::mem::size_of_val(&m.truth)
            + 4 * 3
            + 8 * 5
            + 4 * 4;
        assert_eq!(std::mem::size_of::<FrameMetrics>(), fields);
    }

    #[test]
    fn a_sample_crosses_value_for_value() {
        let h = TelemetryHeader {
            frame_counter: 12345,
            timestamp_ns: 99,
            filter_id: 3,
            mode: 1,
            mix: 0.5,
        };
        let values: Vec<f32> = (0..349).map(|i| i as f32 * 0.25 - 7.0).collect();
        let mut bytes = Vec::new();
        encode_values(&h, &values, &mut bytes);
        assert_eq!(bytes.len(), wire_bytes(Trs::Pol, 349));
        assert_eq!(frame_counter(&bytes), Some(12345));
        let mut back = Vec::new();
        assert_eq!(
            decode_values::<TelemetryHeader>(&bytes, 349, &mut back),
            Some(h)
        );
        assert_eq!(back, values);
        assert_eq!(
            decode_values::<TelemetryHeader>(&bytes, 348, &mut back),
            None
        );
    }
}
