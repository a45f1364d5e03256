//! Small helpers said once for the whole crate: the UTC calendar date of a Unix time (flight
//! folder names, `follower check`'s clock line) and a lock that survives a poisoned mutex.

use std::sync::{Mutex, MutexGuard};

/// A UTC calendar date and time.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Utc {
    pub year: i64,
    pub month: u32,
    pub day: u32,
    pub hour: u32,
    pub minute: u32,
    pub second: u32,
}

impl Utc {
    /// The UTC date and time of `unix_s` seconds since 1970 (Howard Hinnant's days-to-civil
    /// algorithm, proleptic Gregorian; negative times are before 1970).
    pub fn from_unix(unix_s: i64) -> Utc {
        let days = unix_s.div_euclid(86_400);
        let secs = unix_s.rem_euclid(86_400);
        let z = days + 719_468;
        let era = z.div_euclid(146_097);
        let doe = z - era * 146_097;
        let yoe = (doe - doe / 1460 + doe / 36_524 - doe / 146_096) / 365;
        let doy = doe - (365 * yoe + yoe / 4 - yoe / 100);
        let mp = (5 * doy + 2) / 153;
        let day = (doy - (153 * mp + 2) / 5 + 1) as u32;
        let month = if mp < 10 { mp + 3 } else { mp - 9 } as u32;
        Utc {
            year: yoe + era * 400 + i64::from(month <= 2),
            month,
            day,
            hour: (secs / 3600) as u32,
            minute: (secs / 60 % 60) as u32,
            second: (secs % 60) as u32,
        }
    }

    /// `YYYYMMDD-HHMMSS`, for file names.
    pub fn compact(&self) -> String {
        format!("{:04}{:02}{:02}-{:02}{:02}{:02}", self.year, self.month, self.day, self.hour, self.minute, self.second)
    }
}

impl std::fmt::Display for Utc {
    /// `YYYY-MM-DD HH:MM:SS UTC`.
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(
            f,
            "{:04}-{:02}-{:02} {:02}:{:02}:{:02} UTC",
            self.year, self.month, self.day, self.hour, self.minute, self.second
        )
    }
}

/// Locks `m`, taking the data as it is if another thread panicked while holding it: a panic
/// elsewhere must not stop the link or the recorder.
pub fn lock<T>(m: &Mutex<T>) -> MutexGuard<'_, T> {
    m.lock().unwrap_or_else(|e| e.into_inner())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn utc_dates() {
        let s = |t| Utc::from_unix(t).to_string();
        assert_eq!(s(0), "1970-01-01 00:00:00 UTC");
        assert_eq!(s(951_782_400), "2000-02-29 00:00:00 UTC");
        assert_eq!(s(1_798_761_599), "2026-12-31 23:59:59 UTC");
        assert_eq!(s(-1), "1969-12-31 23:59:59 UTC");
        assert_eq!(Utc::from_unix(1_797_260_645).compact(), "20261214-150405");
    }

    #[test]
    fn a_poisoned_lock_still_gives_the_data() {
        let m = std::sync::Arc::new(Mutex::new(5));
        let m2 = m.clone();
        let _ = std::thread::spawn(move || {
            let _g = m2.lock().unwrap();
            panic!("deliberate panic while holding the lock (this test checks the poisoned case)");
        })
        .join();
        assert!(m.is_poisoned());
        assert_eq!(*lock(&m), 5);
    }
}
