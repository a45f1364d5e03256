//! The computer: `recorder` (room and permissions for the flight recorder) and `clock`.

use super::*;

/// Free bytes for an unprivileged user on the file system holding `path` (`statvfs`).
pub fn free_bytes(path: &Path) -> std::io::Result<u64> {
    use std::os::unix::ffi::OsStrExt;
    let c = std::ffi::CString::new(path.as_os_str().as_bytes()).map_err(|_| std::io::Error::other("NUL in path"))?;
    // SAFETY: a valid C string and a zeroed statvfs out-parameter.
    let mut st: libc::statvfs = unsafe { std::mem::zeroed() };
    if unsafe { libc::statvfs(c.as_ptr(), &mut st) } != 0 {
        return Err(std::io::Error::last_os_error());
    }
    Ok((st.f_bavail as u64).saturating_mul(st.f_frsize as u64))
}

pub(super) fn writable(path: &Path) -> bool {
    use std::os::unix::ffi::OsStrExt;
    let Ok(c) = std::ffi::CString::new(path.as_os_str().as_bytes()) else { return false };
    // SAFETY: a valid C string.
    unsafe { libc::access(c.as_ptr(), libc::W_OK | libc::X_OK) == 0 }
}

pub(super) fn mib(b: f64) -> String {
    if b >= 10.0 * 1024.0 * 1024.0 * 1024.0 {
        format!("{:.1} GiB", b / (1024.0 * 1024.0 * 1024.0))
    } else {
        format!("{:.0} MiB", b / (1024.0 * 1024.0))
    }
}

/// The verdict on the recorder's space: `free` bytes on its file system, `used` by earlier
/// flights under a cap of `cap` bytes, recording about `rate` bytes a second.
pub fn space_verdict(dir: &Path, free: u64, used: u64, cap: u64, rate: f64) -> (Status, String) {
    let need = (rate * RECORDER_MIN_S) as u64;
    let headroom = cap.saturating_sub(used);
    let minutes = |b: u64| b as f64 / rate.max(1.0) / 60.0;
    let summary = format!(
        "{}: {} free, earlier flights use {} of the {} cap; about {}/min",
        dir.display(),
        mib(free as f64),
        mib(used as f64),
        mib(cap as f64),
        mib(rate * 60.0)
    );
    if headroom < need {
        return (
            Status::Fail,
            format!(
                "{summary}: only {:.1} min left under recorder.max_total_mb; delete old flights or raise the cap",
                minutes(headroom)
            ),
        );
    }
    if free < need {
        return (Status::Fail, format!("{summary}: only {:.1} min of disk left; free some space", minutes(free)));
    }
    (Status::Pass, format!("{summary}: {:.0} min of recording", minutes(free.min(headroom))))
}

pub(super) fn check_recorder(p: &RecorderParams, cfg: &Config, req: &CaptureRequest) -> Line {
    if !p.enabled {
        return Line::new("recorder", Status::Skip, "recorder.enabled = false: flights are not recorded");
    }
    // The folder, or the nearest existing folder above it (the recorder creates the rest).
    let probe = p.dir.ancestors().find(|a| a.is_dir()).map(Path::to_path_buf);
    let Some(probe) = probe else {
        return Line::new("recorder", Status::Fail, format!("{}: no existing folder above it", p.dir.display()));
    };
    if !writable(&probe) {
        let what = if probe == p.dir {
            "is not writable".to_string()
        } else {
            format!("does not exist and {} is not writable", probe.display())
        };
        return Line::new(
            "recorder",
            Status::Fail,
            format!("{} {what} by this user: flights would not be recorded", p.dir.display()),
        );
    }
    let free = match free_bytes(&probe) {
        Ok(f) => f,
        Err(e) => {
            return Line::new("recorder", Status::Fail, format!("{}: cannot read the free space: {e}", probe.display()))
        }
    };
    let used = crate::recorder::dir_size(&p.dir);
    let frame_bytes = match p.frames {
        FramesKind::ModelInput => (cfg.inference.input_width * cfg.inference.input_height) as f64,
        FramesKind::Camera => (req.width as f64) * (req.height as f64),
    };
    let rate = req.fps as f64 * (frame_bytes + RECORDER_STEP_OVERHEAD_B);
    let (s, d) = space_verdict(&p.dir, free, used, p.max_total_bytes, rate);
    Line::new("recorder", s, d)
}

/// UTC date and time, `YYYY-MM-DD HH:MM:SS UTC`.
pub fn utc_string(unix_s: i64) -> String {
    crate::civil::Utc::from_unix(unix_s).to_string()
}

/// The verdict on the clock: `now` and the build time, Unix seconds.
pub fn clock_verdict(now: i64, build: i64) -> (Status, String) {
    const YEARS_20: i64 = 20 * 365 * 86_400;
    let when = format!("system time {}, binary built {}", utc_string(now), utc_string(build));
    if now < build {
        (Status::Fail, format!("{when}: the clock is behind the build date (no RTC battery and no time sync?); flight folders and logs would carry wrong times"))
    } else if now > build + YEARS_20 {
        (Status::Fail, format!("{when}: the clock is implausibly far ahead"))
    } else {
        (Status::Pass, when)
    }
}

/// Whether the kernel considers the clock synchronised (`adjtimex`, read only); `None` when
/// it cannot tell (a seccomp filter such as the unit's `ProtectClock=` refuses the call).
pub(super) fn clock_synchronised() -> Option<bool> {
    // SAFETY: adjtimex with modes = 0 only reads; the struct is a zeroed out-parameter.
    let mut t: libc::timex = unsafe { std::mem::zeroed() };
    let r = unsafe { libc::adjtimex(&mut t) };
    match r {
        -1 => None,
        libc::TIME_ERROR => Some(false),
        _ => Some(true),
    }
}

pub(super) fn check_clock() -> Line {
    let now = match SystemTime::now().duration_since(UNIX_EPOCH) {
        Ok(d) => d.as_secs() as i64,
        Err(_) => return Line::new("clock", Status::Fail, "the system time is before 1970"),
    };
    let build: i64 = BUILD_EPOCH_S.parse().unwrap_or(0);
    let (s, mut d) = clock_verdict(now, build);
    d.push_str(match clock_synchronised() {
        Some(true) => " (kernel: synchronised)",
        Some(false) => " (kernel: not synchronised)",
        None => "",
    });
    Line::new("clock", s, d)
}
