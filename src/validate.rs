//! One way to say that a config value is wrong: [`Invalid`] names the key (`link.keepalive_rate_hz`)
//! and says what it must be and what it was, and the checks below are the only phrasing of it.
//! Every section's `validate` (the core's in `crate::config`, the edges' in their own modules)
//! returns it, so a bad file reads the same whichever section it is in.

use std::fmt::Display;

/// A config value that is not valid.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("config key `{key}`: {message}")]
pub struct Invalid {
    /// The key, with its section (`recorder.queue_steps`).
    pub key: String,
    /// What it must be, and what it was.
    pub message: String,
}

impl Invalid {
    /// `key` is not valid: `message`.
    pub fn new(key: impl Into<String>, message: impl Display) -> Self {
        Invalid { key: key.into(), message: message.to_string() }
    }
}

impl From<Invalid> for String {
    fn from(e: Invalid) -> String {
        e.to_string()
    }
}

/// `v` must be finite.
pub fn finite(key: &str, v: f64) -> Result<f64, Invalid> {
    if v.is_finite() {
        Ok(v)
    } else {
        Err(Invalid::new(key, format!("must be a finite number, got {v}")))
    }
}

/// `v` must be finite and > 0.
pub fn positive(key: &str, v: f64) -> Result<f64, Invalid> {
    let v = finite(key, v)?;
    if v > 0.0 {
        Ok(v)
    } else {
        Err(Invalid::new(key, format!("must be > 0, got {v}")))
    }
}

/// `v` must be finite and >= 0.
pub fn non_negative(key: &str, v: f64) -> Result<f64, Invalid> {
    let v = finite(key, v)?;
    if v >= 0.0 {
        Ok(v)
    } else {
        Err(Invalid::new(key, format!("must be >= 0, got {v}")))
    }
}

/// `v` must be finite and in `[lo, hi]`.
pub fn in_range(key: &str, v: f64, lo: f64, hi: f64) -> Result<f64, Invalid> {
    let v = finite(key, v)?;
    if (lo..=hi).contains(&v) {
        Ok(v)
    } else {
        Err(Invalid::new(key, format!("must be in [{lo}, {hi}], got {v}")))
    }
}

/// `v` must be finite, > 0 and at most `max` (in `unit`): a timeout or a period that becomes a
/// `Duration` (a huge one would panic there).
pub fn positive_at_most(key: &str, v: f64, max: f64, unit: &str) -> Result<f64, Invalid> {
    let v = positive(key, v)?;
    if v <= max {
        Ok(v)
    } else {
        Err(Invalid::new(key, format!("must be at most {max} {unit}, got {v}")))
    }
}

/// An integer `v` must be in `[lo, hi]`.
pub fn int_in_range<T: PartialOrd + Display + Copy>(key: &str, v: T, lo: T, hi: T) -> Result<T, Invalid> {
    if lo <= v && v <= hi {
        Ok(v)
    } else {
        Err(Invalid::new(key, format!("must be in [{lo}, {hi}], got {v}")))
    }
}

/// A text that must not be empty (or only white space); returns it trimmed.
pub fn not_empty<'a>(key: &str, v: &'a str) -> Result<&'a str, Invalid> {
    match v.trim() {
        "" => Err(Invalid::new(key, "must not be empty")),
        t => Ok(t),
    }
}

/// A 3-vector of finite numbers.
pub fn finite3(key: &str, v: [f64; 3]) -> Result<nalgebra::Vector3<f64>, Invalid> {
    for (i, x) in v.iter().enumerate() {
        finite(&format!("{key}[{i}]"), *x)?;
    }
    Ok(nalgebra::Vector3::from(v))
}

/// `lo` (named `lo_key`) must be strictly below `hi` (named `hi_key`).
pub fn ordered(lo_key: &str, lo: f64, hi_key: &str, hi: f64) -> Result<(), Invalid> {
    if lo < hi {
        Ok(())
    } else {
        Err(Invalid::new(lo_key, format!("must be below `{hi_key}` ({hi}), got {lo} (inverted limits)")))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn each_check_names_the_key_and_the_value() {
        let e = positive("link.attitude_rate_hz", -2.0).unwrap_err();
        assert_eq!(e.to_string(), "config key `link.attitude_rate_hz`: must be > 0, got -2");
        assert!(finite("a.b", f64::NAN).unwrap_err().message.contains("NaN"));
        assert_eq!(positive_at_most("f.t", 5.0, 3600.0, "s"), Ok(5.0));
        assert!(positive_at_most("f.t", 1e300, 3600.0, "s").unwrap_err().message.contains("at most 3600 s"));
        assert_eq!(int_in_range("r.q", 0usize, 1, 10).unwrap_err().message, "must be in [1, 10], got 0");
        assert_eq!(not_empty("r.dir", "  x "), Ok("x"));
        assert!(not_empty("r.dir", " ").is_err());
        assert!(ordered("t.min", 2.0, "t.max", 1.0).unwrap_err().message.contains("inverted"));
        assert_eq!(finite3("c.o", [0.0, f64::INFINITY, 0.0]).unwrap_err().key, "c.o[1]");
    }
}
