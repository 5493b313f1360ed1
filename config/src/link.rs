//! `[link]`: telemetry to other hosts and filters back, over Zenoh
//! (`pwfcd link serve`, `pwfcd link mirror`, `pwfcd trainer`).

use crate::Validator;
use serde::{Deserialize, Serialize};

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct LinkConfig {
    /// Zenoh endpoints `pwfcd link serve` listens on.
    pub listen: Vec<String>,
    /// Zenoh endpoints the far side connects to.
    pub connect: Vec<String>,
    /// TRS services carried, by short name.
    pub services: Vec<String>,
    pub tls_root_ca: String,
    pub tls_certificate: String,
    pub tls_private_key: String,
    pub mtls: bool,
    pub insecure_network: bool,
    pub mirror_prefix: String,
    pub max_filter_mib: u32,
    pub buffer_frames: u32,
}

impl Default for LinkConfig {
    fn default() -> Self {
        LinkConfig {
            listen: vec!["tcp/127.0.0.1:7447".into()],
            connect: vec!["tcp/127.0.0.1:7447".into()],
            services: ["pol", "residual", "slopes", "commands", "metrics"]
                .map(String::from)
                .to_vec(),
            tls_root_ca: String::new(),
            tls_certificate: String::new(),
            tls_private_key: String::new(),
            mtls: false,
            insecure_network: false,
            mirror_prefix: String::new(),
            max_filter_mib: 64,
            buffer_frames: 1000,
        }
    }
}

/// A Zenoh endpoint as pwfc takes it: `tcp/` or `tls/`, a host and a port.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Endpoint {
    pub tls: bool,
    pub host: String,
    pub port: u16,
}

impl Endpoint {
    pub fn parse(s: &str) -> Result<Endpoint, String> {
        let (scheme, rest) = s.split_once('/').ok_or_else(|| {
            format!("{s:?} is not a Zenoh endpoint such as \"tcp/127.0.0.1:7447\"")
        })?;
        let tls = match scheme {
            "tcp" => false,
            "tls" => true,
            other => {
                return Err(format!(
                    "{s:?}: pwfc's link speaks tcp/ or tls/, not {other}/"
                ))
            }
        };
        // Zenoh's own options after '#' or '?' are not pwfc's to pass on.
        if rest.contains(['#', '?']) {
            return Err(format!(
                "{s:?}: give the address and port only (no Zenoh endpoint options)"
            ));
        }
        let (host, port) = rest
            .rsplit_once(':')
            .ok_or_else(|| format!("{s:?}: give a port, as in \"{scheme}/127.0.0.1:7447\""))?;
        let port: u16 = port
            .parse()
            .map_err(|_| format!("{s:?}: the port {port:?} is not a number from 0 to 65535"))?;
        let host = host
            .trim_start_matches('[')
            .trim_end_matches(']')
            .to_string();
        if host.is_empty() {
            return Err(format!("{s:?}: give a host"));
        }
        Ok(Endpoint { tls, host, port })
    }

    /// Whether the host is a loopback address (or `localhost`).
    pub fn is_loopback(&self) -> bool {
        self.host == "localhost"
            || self
                .host
                .parse::<std::net::IpAddr>()
                .is_ok_and(|a| a.is_loopback())
    }
}

impl LinkConfig {
    /// Whether any endpoint (listening or connecting) is TLS.
    pub fn uses_tls(&self) -> bool {
        self.listen
            .iter()
            .chain(&self.connect)
            .any(|e| Endpoint::parse(e).is_ok_and(|e| e.tls))
    }

    pub(crate) fn validate(&self, v: &mut Validator) {
        let allowed = "tcp/HOST:PORT or tls/HOST:PORT";
        for (key, list) in [
            ("link.listen", &self.listen),
            ("link.connect", &self.connect),
        ] {
            for e in list.iter() {
                match Endpoint::parse(e) {
                    Err(why) => v.push_str(key, e, allowed, &why),
                    Ok(ep) => {
                        if key == "link.listen"
                            && !ep.tls
                            && !ep.is_loopback()
                            && !self.insecure_network
                        {
                            v.push_str(
                                key,
                                e,
                                "a loopback address, a tls/ endpoint, or link.insecure_network = true",
                                "a plain tcp/ endpoint on a network address carries the loop's telemetry unencrypted and takes filters from anyone who reaches it",
                            );
                        }
                    }
                }
            }
        }
        if self.listen.is_empty() {
            v.push_str(
                "link.listen",
                "[]",
                "at least one endpoint",
                "pwfcd link serve listens on these",
            );
        }
        for s in &self.services {
            if protocol::services::Trs::from_key(s).is_none() {
                let keys: Vec<&str> = protocol::services::Trs::ALL
                    .iter()
                    .map(|t| t.key())
                    .collect();
                v.push_str(
                    "link.services",
                    s,
                    &keys.join(", "),
                    "the TRS services the link can carry",
                );
            }
        }
        if self.uses_tls() {
            // The certificate authority always; this side's certificate and
            // key to serve (a tls/ listen endpoint) or to be admitted (mtls).
            let serves = self
                .listen
                .iter()
                .any(|e| Endpoint::parse(e).is_ok_and(|e| e.tls));
            for (key, path, needed) in [
                ("link.tls_root_ca", &self.tls_root_ca, true),
                (
                    "link.tls_certificate",
                    &self.tls_certificate,
                    serves || self.mtls,
                ),
                (
                    "link.tls_private_key",
                    &self.tls_private_key,
                    serves || self.mtls,
                ),
            ] {
                if needed && path.is_empty() {
                    v.push_str(
                        key,
                        "\"\"",
                        "a PEM file",
                        "a tls/ endpoint needs the certificate authority, and this side's certificate and private key where it listens or with mtls",
                    );
                }
            }
        } else if self.mtls {
            v.push_str(
                "link.mtls",
                "true",
                "false, or tls/ endpoints",
                "mutual TLS needs tls/ endpoints",
            );
        }
        if !self.mirror_prefix.is_empty() {
            crate::service::check_prefix(v, "link.mirror_prefix", &self.mirror_prefix);
        }
        v.range(
            "link.max_filter_mib",
            self.max_filter_mib as f64,
            1.0,
            4096.0,
            "the largest filter package a trainer may offer, MiB",
        );
        v.range(
            "link.buffer_frames",
            self.buffer_frames as f64,
            1.0,
            100_000.0,
            "samples the serving link buffers from each service",
        );
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn endpoints_parse_and_a_network_listener_needs_tls_or_consent() {
        let e = Endpoint::parse("tls/[::1]:7447").unwrap();
        assert!(e.tls && e.is_loopback() && e.port == 7447);
        assert!(!Endpoint::parse("tcp/10.1.2.3:7447").unwrap().is_loopback());
        assert!(Endpoint::parse("udp/1.2.3.4:5").is_err());
        assert!(Endpoint::parse("tcp/1.2.3.4").is_err());
        assert!(Endpoint::parse("tcp/1.2.3.4:7447#iface=eth0").is_err());
        let refused = |set: &str| {
            let e = crate::Config::embedded(&[set.to_string()]).unwrap_err();
            e.to_string()
        };
        assert!(refused("link.listen=[\"tcp/0.0.0.0:7447\"]").contains("link.listen"));
        assert!(refused("link.listen=[\"tls/0.0.0.0:7447\"]").contains("link.tls_root_ca"));
        assert!(refused("link.services=[\"camera\"]").contains("link.services"));
        // A connecting side without mutual TLS needs the authority only.
        let far = |extra: &[&str]| {
            let mut sets = vec!["link.connect=[\"tls/10.0.0.1:7447\"]".to_string()];
            sets.extend(extra.iter().map(|s| s.to_string()));
            crate::Config::embedded(&sets).map_err(|e| e.to_string())
        };
        assert!(far(&[]).unwrap_err().contains("link.tls_root_ca"));
        far(&["link.tls_root_ca=\"/etc/pwfc/ca.pem\""]).unwrap();
        assert!(
            far(&["link.tls_root_ca=\"/etc/pwfc/ca.pem\"", "link.mtls=true"])
                .unwrap_err()
                .contains("link.tls_certificate")
        );
        crate::Config::embedded(&[
            "link.listen=[\"tcp/0.0.0.0:7447\"]".into(),
            "link.insecure_network=true".into(),
        ])
        .unwrap();
    }
}
