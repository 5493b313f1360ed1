//! A filter as one self-describing message: what `pwfcd trainer` sends
//! over the link and `pwfcd link serve` hands the daemon as a file.
//!
//! ```text
//! "PWFCFILT"             8 bytes
//! version                u32 little-endian (1)
//! header length          u32 little-endian (at most 1 MiB)
//! header                 JSON: Header below
//! payload                f32 little-endian: the arrays in the header's order
//! ```
//!
//! A dense filter carries `matrix` (M × nM) and `bias` (M); one trained in
//! modes carries its factors instead, `basis` (B, M × K) and `blocks` (each
//! block's F_y), and `bias`: at HAKA's order (M = 2 724, K = 800, n = 10,
//! blocks of 50) 10 MB against the dense 297 MB. The header gives the
//! payload's length and FNV-1a checksum, the geometry the filter was
//! trained for ([`protocol::hardware::WfsGeometry::fingerprint`]) and its
//! metadata, the law among it; [`decode`] checks each against the loop's.

use anyhow::{bail, Context};
use rtc::factored::{Factored, FactoredParts};
use rtc::filter::{Filter, FilterMeta};

const MAGIC: &[u8; 8] = b"PWFCFILT";
const VERSION: u32 = 1;
const MAX_HEADER_BYTES: usize = 1 << 20;

/// How the filter travels.
#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Form {
    Dense,
    Factored,
}

#[derive(serde::Serialize, serde::Deserialize)]
struct Header {
    meta: FilterMeta,
    /// The geometry it was trained for.
    geometry: String,
    form: Form,
    /// With `factored`: K, n and the block size.
    #[serde(default)]
    factored: Option<(usize, usize, usize)>,
    /// Each array's name and length, in payload order.
    arrays: Vec<(String, usize)>,
    payload_bytes: usize,
    /// "fnv1a64:…" of the payload's bytes.
    checksum: String,
}

fn checksum(payload: &[u8]) -> String {
    format!("fnv1a64:{:016x}", protocol::fnv1a64(payload))
}

/// What [`decode`] checks a package against: the loop's.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Expect {
    pub actuators: usize,
    pub geometry: String,
    pub max_bytes: usize,
}

/// `filter` as a package for a loop of `geometry` (the fingerprint): its
/// factors when it has them (before the outputs were restricted), else the
/// dense matrix.
pub fn encode(filter: &Filter, geometry: &str) -> Vec<u8> {
    let parts = filter.factored.as_ref().and_then(|f| f.parts());
    let (form, factored, arrays): (Form, _, Vec<(&str, &[f32])>) = match &parts {
        Some(p) => (
            Form::Factored,
            Some((p.modes, p.history, p.block)),
            vec![
                ("basis", &p.basis),
                ("blocks", &p.blocks),
                ("bias", &filter.bias),
            ],
        ),
        None => (
            Form::Dense,
            None,
            vec![("matrix", &filter.matrix), ("bias", &filter.bias)],
        ),
    };
    let mut payload = Vec::with_capacity(arrays.iter().map(|a| a.1.len() * 4).sum());
    for (_, values) in &arrays {
        for v in values.iter() {
            payload.extend_from_slice(&v.to_le_bytes());
        }
    }
    let header = Header {
        meta: filter.meta.clone(),
        geometry: geometry.to_string(),
        form,
        factored,
        arrays: arrays
            .iter()
            .map(|(n, v)| (n.to_string(), v.len()))
            .collect(),
        payload_bytes: payload.len(),
        checksum: checksum(&payload),
    };
    let json = serde_json::to_vec(&header).expect("a header serialises");
    let mut out = Vec::with_capacity(16 + json.len() + payload.len());
    out.extend_from_slice(MAGIC);
    out.extend_from_slice(&VERSION.to_le_bytes());
    out.extend_from_slice(&(json.len() as u32).to_le_bytes());
    out.extend_from_slice(&json);
    out.extend_from_slice(&payload);
    out
}

/// The id a package's filter had where it was built (for logs before [`decode`]).
pub fn offered_id(bytes: &[u8]) -> Option<u64> {
    let (header, _) = split(bytes).ok()?;
    Some(header.meta.id)
}

fn split(bytes: &[u8]) -> anyhow::Result<(Header, &[u8])> {
    if bytes.len() < 16 || &bytes[..8] != MAGIC {
        bail!("not a pwfc filter package (it does not start with PWFCFILT)");
    }
    let version = u32::from_le_bytes(bytes[8..12].try_into().expect("4 bytes"));
    if version != VERSION {
        bail!("a filter package of version {version}; this pwfc reads version {VERSION}: update the trainer or the daemon so both are the same pwfc");
    }
    let len = u32::from_le_bytes(bytes[12..16].try_into().expect("4 bytes")) as usize;
    if len > MAX_HEADER_BYTES || 16 + len > bytes.len() {
        bail!(
            "the package's header claims {len} bytes; the package has {} in all: it is cut short or corrupt",
            bytes.len()
        );
    }
    let header: Header = serde_json::from_slice(&bytes[16..16 + len])
        .context("the package's header is not what a pwfc trainer writes")?;
    Ok((header, &bytes[16 + len..]))
}

/// The filter in `bytes`, checked against the loop: the size it claims,
/// the checksum, the actuators and the geometry it was trained for, a
/// history pwfc runs, finite values. The dense matrix of a factored filter
/// is expanded here (the caller runs it off the real-time thread). Whether
/// it may go live is the daemon's validation's to decide.
pub fn decode(bytes: &[u8], expect: &Expect) -> anyhow::Result<Filter> {
    if bytes.len() > expect.max_bytes {
        bail!(
            "the filter package is {} bytes, over the {} bytes link.max_filter_mib allows",
            bytes.len(),
            expect.max_bytes
        );
    }
    let (h, payload) = split(bytes)?;
    if payload.len() != h.payload_bytes {
        bail!(
            "the package carries {} bytes of values; its header says {}: it was cut short or added to on the way",
            payload.len(),
            h.payload_bytes
        );
    }
    let found = checksum(payload);
    if found != h.checksum {
        bail!(
            "the package's values do not match its checksum ({found}; the header says {}): corrupted or tampered with on the way",
            h.checksum
        );
    }
    if h.geometry != expect.geometry {
        bail!(
            "the filter was trained for another geometry ({}; this loop's is {}): retrain it on this loop's POL",
            h.geometry,
            expect.geometry
        );
    }
    let m = h.meta.actuators;
    if m != expect.actuators {
        bail!(
            "the filter is for {m} actuators; this loop has {}",
            expect.actuators
        );
    }
    let n = h.meta.history;
    if n == 0 || n > config::MAX_HISTORY as usize {
        bail!(
            "the filter's history is {n}: pwfc runs 1 to {}",
            config::MAX_HISTORY
        );
    }
    let mut arrays = std::collections::HashMap::new();
    let mut at = 0usize;
    for (name, len) in &h.arrays {
        let end = len
            .checked_mul(4)
            .and_then(|b| b.checked_add(at))
            .filter(|&e| e <= payload.len())
            .ok_or_else(|| anyhow::anyhow!("the array {name} runs past the payload"))?;
        let values: Vec<f32> = payload[at..end]
            .chunks_exact(4)
            .map(|c| f32::from_le_bytes(c.try_into().expect("4 bytes")))
            .collect();
        if values.iter().any(|v| !v.is_finite()) {
            bail!("the filter's {name} holds values that are not finite numbers");
        }
        arrays.insert(name.as_str(), values);
        at = end;
    }
    if at != payload.len() {
        bail!(
            "the arrays fill {at} of the payload's {} bytes",
            payload.len()
        );
    }
    let mut take = |name: &str, len: Option<usize>| -> anyhow::Result<Vec<f32>> {
        let v = arrays
            .remove(name)
            .ok_or_else(|| anyhow::anyhow!("the package has no {name}"))?;
        if let Some(len) = len {
            if v.len() != len {
                bail!("the filter's {name} holds {} values, not {len}", v.len());
            }
        }
        Ok(v)
    };
    let bias = take("bias", Some(m))?;
    match (h.form, h.factored) {
        (Form::Dense, _) => {
            let matrix = take("matrix", Some(m * m * n))?;
            Ok(Filter {
                meta: h.meta,
                matrix,
                bias,
                head_reconstructor: Vec::new(),
                factored: None,
            })
        }
        (Form::Factored, Some((modes, history, block))) => {
            if history != n {
                bail!("the factors are for history {history}, the metadata says {n}");
            }
            let parts = FactoredParts {
                modes,
                history,
                block,
                basis: take("basis", None)?,
                blocks: take("blocks", None)?,
            };
            let factored = Factored::from_parts(m, &parts).map_err(anyhow::Error::msg)?;
            Ok(Filter::from_factored(h.meta, factored, bias))
        }
        (Form::Factored, None) => bail!("a factored package without its sizes"),
    }
}

/// [`decode`] from a file (a regular file within `expect.max_bytes`).
pub fn read(path: &std::path::Path, expect: &Expect) -> anyhow::Result<Filter> {
    let bytes = crate::inputs::read_regular(path, expect.max_bytes as u64)
        .with_context(|| format!("cannot read the filter package {}", path.display()))?;
    decode(&bytes, expect).with_context(|| format!("{}", path.display()))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn expect(m: usize) -> Expect {
        Expect {
            actuators: m,
            geometry: "geometry:0123".into(),
            max_bytes: 64 << 20,
        }
    }

    /// A dense filter comes back value for value; each kind of damage is
    /// refused with its reason.
    #[test]
    fn a_package_comes_back_whole_and_damage_is_refused() {
        let m = 20;
        let mut f = Filter::persistence(m, 3);
        for (i, v) in f.matrix.iter_mut().enumerate() {
            *v += (i as f32 * 0.01).sin();
        }
        f.meta.id = 7;
        (f.meta.alpha_relative, f.meta.alpha) = (1e-3, 2.5);
        let bytes = encode(&f, "geometry:0123");
        assert_eq!(offered_id(&bytes), Some(7));
        let back = decode(&bytes, &expect(m)).unwrap();
        assert_eq!(back.matrix, f.matrix);
        assert_eq!(back.bias, f.bias);
        assert_eq!(
            serde_json::to_string(&back.meta).unwrap(),
            serde_json::to_string(&f.meta).unwrap()
        );
        let refused = |b: &[u8], e: &Expect, says: &str| {
            let err = match decode(b, e) {
                Ok(_) => panic!("accepted: {says}"),
                Err(e) => format!("{e:#}"),
            };
            assert!(err.contains(says), "{err}");
        };
        let mut tampered = bytes.clone();
        let last = tampered.len() - 5;
        tampered[last] ^= 0x40;
        refused(&tampered, &expect(m), "do not match its checksum");
        refused(&bytes[..bytes.len() - 4], &expect(m), "cut short");
        let mut other = expect(m);
        other.geometry = "geometry:ffff".into();
        refused(&bytes, &other, "another geometry");
        refused(&bytes, &expect(m + 1), "for 20 actuators");
        other = expect(m);
        other.max_bytes = 100;
        refused(&bytes, &other, "link.max_filter_mib");
        refused(b"PWFCFILX", &expect(m), "not a pwfc filter package");
        let mut v2 = bytes.clone();
        v2[8] = 2;
        refused(&v2, &expect(m), "version 2");
        let mut nan = f.clone();
        nan.bias[3] = f32::NAN;
        refused(&encode(&nan, "geometry:0123"), &expect(m), "not finite");
    }
}
