//! `[link]`: the section of the config file (as written, [`LinkConfig`]), its validation into
//! [`LinkParams`], and the MAVLink 2 signing key it names.

use std::path::{Path, PathBuf};

use serde::Deserialize;

use crate::validate::{int_in_range, not_empty, positive, Invalid};

/// `[link]` in the config file, as written.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct LinkConfig {
    /// Any `mavlink::connect` address: `serial:/dev/ttyACM0:921600` (default),
    /// `udpout:127.0.0.1:14540`, `udpin:0.0.0.0:14550`, `tcpout:127.0.0.1:5760`. `--link`
    /// overrides it.
    pub address: String,
    /// The system id this binary uses until the autopilot's first HEARTBEAT gives its own
    /// (default 1). After that the binary sends with the autopilot's system id.
    pub system_id: u8,
    /// Only accept the autopilot with this system id (1..=255); 0 (default) locks on to the
    /// first autopilot HEARTBEAT.
    pub autopilot_system_id: u8,
    /// The least rate of the setpoint stream when frames stop: the sender repeats (zero)
    /// setpoints at this rate (Hz, default 20, at least 10).
    pub keepalive_rate_hz: f64,
    /// Also command a yaw rate that turns the follower toward the leader (mask 1479 instead
    /// of 3527; default false).
    pub yaw_rate_control: bool,
    /// Yaw rate per radian of bearing to the leader (1/s, default 1.0).
    pub yaw_rate_gain_per_s: f64,
    /// Saturation of that yaw rate (deg/s, default 20).
    pub max_yaw_rate_dps: f64,
    /// `--engage`: stream setpoints this long before requesting the mode (s, default 1.5; PX4
    /// accepts OFFBOARD only after about 1 s of stream).
    pub engage_stream_s: f64,
    /// `--engage`: seconds between mode requests until the HEARTBEAT confirms it (default 1.0).
    pub engage_retry_s: f64,
    /// `--engage`: give up after this many unconfirmed requests (default 5).
    pub engage_max_attempts: u32,
    /// MAVLink 2 signing key file: 32 raw bytes or 64 hexadecimal digits. Empty (default): no
    /// signing. Relative paths resolve against the repository root (the config folder's
    /// parent). With a key, output is signed and unsigned or badly signed input is refused.
    pub signing_key_file: String,
    /// The signing link id (default 0).
    pub signing_link_id: u8,
    /// Ask for ATTITUDE and de-rotate the camera measurement by the follower's roll and pitch
    /// before the filter (default false).
    pub attitude_derotation: bool,
    /// ATTITUDE rate to request (Hz, default 50).
    pub attitude_rate_hz: f64,
    /// An ATTITUDE older than this is not used (s, default 0.2).
    pub attitude_max_age_s: f64,
    /// Most STATUSTEXTs per second to the ground station (default 5; extra ones are dropped
    /// and counted).
    pub statustext_max_per_s: f64,
}

impl Default for LinkConfig {
    fn default() -> Self {
        LinkConfig {
            address: "serial:/dev/ttyACM0:921600".into(),
            system_id: 1,
            autopilot_system_id: 0,
            keepalive_rate_hz: 20.0,
            yaw_rate_control: false,
            yaw_rate_gain_per_s: 1.0,
            max_yaw_rate_dps: 20.0,
            engage_stream_s: 1.5,
            engage_retry_s: 1.0,
            engage_max_attempts: 5,
            signing_key_file: String::new(),
            signing_link_id: 0,
            attitude_derotation: false,
            attitude_rate_hz: 50.0,
            attitude_max_age_s: 0.2,
            statustext_max_per_s: 5.0,
        }
    }
}

/// A MAVLink 2 signing key.
#[derive(Clone)]
pub struct SigningKey {
    /// The secret.
    pub key: [u8; 32],
    /// The file it came from.
    pub path: PathBuf,
}

impl std::fmt::Debug for SigningKey {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "SigningKey({})", self.path.display())
    }
}

/// The validated `[link]` section.
#[derive(Debug, Clone)]
pub struct LinkParams {
    /// The address (`--link` may replace it).
    pub address: String,
    /// See [`LinkConfig::system_id`].
    pub system_id: u8,
    /// `Some(id)` to accept only that autopilot.
    pub autopilot_system_id: Option<u8>,
    /// The keepalive period (s).
    pub keepalive_period_s: f64,
    /// Yaw-rate control on.
    pub yaw_rate_control: bool,
    /// Yaw-rate gain (1/s).
    pub yaw_rate_gain_per_s: f64,
    /// Yaw-rate limit (rad/s).
    pub max_yaw_rate_rps: f64,
    /// See [`LinkConfig::engage_stream_s`].
    pub engage_stream_s: f64,
    /// See [`LinkConfig::engage_retry_s`].
    pub engage_retry_s: f64,
    /// See [`LinkConfig::engage_max_attempts`].
    pub engage_max_attempts: u32,
    /// The signing key, when signing is on.
    pub signing: Option<SigningKey>,
    /// The signing link id.
    pub signing_link_id: u8,
    /// Attitude de-rotation on.
    pub attitude_derotation: bool,
    /// See [`LinkConfig::attitude_rate_hz`].
    pub attitude_rate_hz: f64,
    /// See [`LinkConfig::attitude_max_age_s`].
    pub attitude_max_age_s: f64,
    /// See [`LinkConfig::statustext_max_per_s`].
    pub statustext_max_per_s: f64,
}

fn pos(key: &str, v: f64) -> Result<f64, Invalid> {
    positive(&format!("link.{key}"), v)
}

/// Reads a signing key file: 32 raw bytes, or 64 hexadecimal digits (surrounding white space
/// ignored).
pub fn load_signing_key(path: &Path) -> Result<[u8; 32], String> {
    // At most a little more than the longest key: a path to a device or a huge file (a wrong
    // `signing_key_file = "/dev/zero"`) must not hang the start or fill the memory.
    let mut bytes = Vec::with_capacity(128);
    std::fs::File::open(path)
        .and_then(|f| std::io::Read::read_to_end(&mut std::io::Read::take(f, 4096), &mut bytes))
        .map_err(|e| format!("cannot read {}: {e}", path.display()))?;
    if bytes.len() == 32 {
        let mut k = [0u8; 32];
        k.copy_from_slice(&bytes);
        return Ok(k);
    }
    let text = std::str::from_utf8(&bytes).map(str::trim).unwrap_or("");
    if text.len() == 64 && text.bytes().all(|b| b.is_ascii_hexdigit()) {
        let mut k = [0u8; 32];
        for (i, k) in k.iter_mut().enumerate() {
            *k = u8::from_str_radix(&text[2 * i..2 * i + 2], 16).map_err(|e| e.to_string())?;
        }
        return Ok(k);
    }
    Err(format!(
        "{} is not a signing key: want 32 raw bytes or 64 hexadecimal digits, found {} bytes{}",
        path.display(),
        bytes.len(),
        if bytes.len() >= 4096 { " or more" } else { "" }
    ))
}

impl LinkParams {
    /// Opens the transport these parameters name, signing included: the one `follower fly`
    /// and `follower check` talk over.
    pub fn open_transport(&self) -> std::io::Result<Box<dyn super::transport::Transport>> {
        let signing =
            self.signing.as_ref().map(|k| super::transport::Signing { key: k.key, link_id: self.signing_link_id });
        super::transport::open(&self.address, signing)
    }
}

impl LinkConfig {
    /// Checks every field, loads the signing key; relative paths resolve against `root`. The
    /// error names the key.
    pub fn validate(&self, root: &Path) -> Result<LinkParams, Invalid> {
        let address = not_empty("link.address", &self.address)?;
        int_in_range("link.system_id", self.system_id, 1, 255)?;
        let keepalive = pos("keepalive_rate_hz", self.keepalive_rate_hz)?;
        if keepalive < 10.0 {
            return Err(Invalid::new(
                "link.keepalive_rate_hz",
                format!("must be at least 10 (the setpoint stream never drops below 10 Hz), got {keepalive}"),
            ));
        }
        let signing = if self.signing_key_file.trim().is_empty() {
            None
        } else {
            let p = Path::new(self.signing_key_file.trim());
            let path = if p.is_absolute() { p.to_path_buf() } else { root.join(p) };
            let key = load_signing_key(&path).map_err(|e| Invalid::new("link.signing_key_file", e))?;
            Some(SigningKey { key, path })
        };
        int_in_range("link.engage_max_attempts", self.engage_max_attempts, 1, u32::MAX)?;
        Ok(LinkParams {
            address: address.to_string(),
            system_id: self.system_id,
            autopilot_system_id: (self.autopilot_system_id != 0).then_some(self.autopilot_system_id),
            keepalive_period_s: 1.0 / keepalive,
            yaw_rate_control: self.yaw_rate_control,
            yaw_rate_gain_per_s: pos("yaw_rate_gain_per_s", self.yaw_rate_gain_per_s)?,
            max_yaw_rate_rps: pos("max_yaw_rate_dps", self.max_yaw_rate_dps)?.to_radians(),
            engage_stream_s: pos("engage_stream_s", self.engage_stream_s)?,
            engage_retry_s: pos("engage_retry_s", self.engage_retry_s)?,
            engage_max_attempts: self.engage_max_attempts,
            signing,
            signing_link_id: self.signing_link_id,
            attitude_derotation: self.attitude_derotation,
            attitude_rate_hz: pos("attitude_rate_hz", self.attitude_rate_hz)?,
            attitude_max_age_s: pos("attitude_max_age_s", self.attitude_max_age_s)?,
            statustext_max_per_s: pos("statustext_max_per_s", self.statustext_max_per_s)?,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn config_defaults_validate() {
        let c: LinkConfig = toml::from_str("").unwrap();
        let p = c.validate(Path::new("/")).unwrap();
        assert_eq!(p.address, "serial:/dev/ttyACM0:921600");
        assert!((p.keepalive_period_s - 0.05).abs() < 1e-12);
        assert!(p.signing.is_none());
        assert!(toml::from_str::<LinkConfig>("nope = 1").is_err());
    }

    #[test]
    fn config_errors_name_the_key() {
        for (k, v) in [
            ("keepalive_rate_hz", "5.0"),
            ("keepalive_rate_hz", "nan"),
            ("system_id", "0"),
            ("yaw_rate_gain_per_s", "-1.0"),
            ("engage_max_attempts", "0"),
            ("signing_key_file", "\"/nonexistent/key\""),
        ] {
            let c: LinkConfig = toml::from_str(&format!("{k} = {v}")).unwrap();
            let e = c.validate(Path::new("/")).unwrap_err().to_string();
            assert!(e.contains(&format!("link.{k}")), "{k}: {e}");
        }
    }

    #[test]
    fn signing_keys_raw_or_hex() {
        let dir = tempfile::tempdir().unwrap();
        let raw = dir.path().join("raw.key");
        std::fs::write(&raw, [7u8; 32]).unwrap();
        assert_eq!(load_signing_key(&raw).unwrap(), [7u8; 32]);
        let hex = dir.path().join("hex.key");
        std::fs::write(&hex, format!("{}\n", "0a".repeat(32))).unwrap();
        assert_eq!(load_signing_key(&hex).unwrap(), [10u8; 32]);
        let bad = dir.path().join("bad.key");
        std::fs::write(&bad, "short").unwrap();
        assert!(load_signing_key(&bad).is_err());
        let c = LinkConfig { signing_key_file: "hex.key".into(), ..Default::default() };
        assert_eq!(c.validate(dir.path()).unwrap().signing.unwrap().key, [10u8; 32]);
    }

    /// Issue 7 (hardening): a key file that never ends (a device) or is huge is refused at once.
    #[test]
    fn issue7_an_endless_or_huge_key_file_is_refused_without_reading_it_all() {
        let e = load_signing_key(Path::new("/dev/zero")).unwrap_err();
        assert!(e.contains("not a signing key") && e.contains("4096 bytes"), "{e}");
        let dir = tempfile::tempdir().unwrap();
        let big = dir.path().join("big.key");
        std::fs::write(&big, vec![b'a'; 1 << 20]).unwrap();
        assert!(load_signing_key(&big).unwrap_err().contains("4096 bytes"));
    }
}
