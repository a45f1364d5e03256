//! CPU affinity of the thread that runs the flight core (`inference.cpu_affinity`).
//!
//! On a big.LITTLE board (the ODROID XU4: Cortex-A7 cores 0-3, Cortex-A15 cores 4-7) the
//! scheduler may put the frame loop on a little core, which runs the network several times
//! slower. `inference.cpu_affinity = [4]` pins the thread that runs `Pipeline::step` to CPU 4
//! (a list allows a set of CPUs, e.g. `[4, 5, 6, 7]`: any big core). Empty (the default)
//! leaves the scheduler alone.
//!
//! Design:
//! - The config layer only checks the list (ids below [`MAX_CPUS`], no duplicates): it makes
//!   no system call, so a config validates the same on a build machine as on the drone.
//! - [`pin_current_thread`] applies it with `sched_setaffinity(0, ...)`, which on Linux acts
//!   on the calling thread only. Threads inherit the mask of the thread that creates them, so
//!   `follower fly` pins just before its frame loop, after the link's, the recorder's and the
//!   watchdog's threads exist: they stay free to run on any core. With `inference.intra_threads
//!   = 1` (the default) ONNX Runtime computes on the calling thread, so the whole core is on
//!   the pinned CPU; extra intra-op threads (created with the session) are not pinned.
//! - A CPU that does not exist or is not allowed to this process (a cgroup cpuset) makes the
//!   call fail with EINVAL: that is an error naming the key and the CPUs that are allowed, not
//!   a silent fall-back.

use std::io;

/// The largest CPU id + 1 that `inference.cpu_affinity` accepts (the kernel's `CPU_SETSIZE`).
pub const MAX_CPUS: usize = 1024;

/// Checks a CPU list from the config: ids in `0..MAX_CPUS`, no duplicates. The message is
/// for the config key's error.
pub fn validate_cpu_list(cpus: &[u32]) -> Result<Vec<usize>, String> {
    let mut out: Vec<usize> = Vec::with_capacity(cpus.len());
    for &c in cpus {
        let c = c as usize;
        if c >= MAX_CPUS {
            return Err(format!("CPU {c} is out of range (0..{MAX_CPUS})"));
        }
        if out.contains(&c) {
            return Err(format!("CPU {c} is listed twice"));
        }
        out.push(c);
    }
    Ok(out)
}

/// The CPUs the calling thread may run on.
pub fn current_thread_cpus() -> io::Result<Vec<usize>> {
    // SAFETY: cpu_set_t is plain data; sched_getaffinity writes at most size_of::<cpu_set_t>()
    // bytes into it.
    unsafe {
        let mut set: libc::cpu_set_t = std::mem::zeroed();
        if libc::sched_getaffinity(0, std::mem::size_of::<libc::cpu_set_t>(), &mut set) != 0 {
            return Err(io::Error::last_os_error());
        }
        Ok((0..MAX_CPUS).filter(|&c| libc::CPU_ISSET(c, &set)).collect())
    }
}

/// The CPU the calling thread runs on now.
pub fn current_cpu() -> Option<usize> {
    // SAFETY: no arguments; returns -1 on error.
    let c = unsafe { libc::sched_getcpu() };
    usize::try_from(c).ok()
}

/// Formats a CPU list as `0-3,6`.
pub fn format_cpus(cpus: &[usize]) -> String {
    let mut v = cpus.to_vec();
    v.sort_unstable();
    let mut parts: Vec<String> = Vec::new();
    let mut i = 0;
    while i < v.len() {
        let mut j = i;
        while j + 1 < v.len() && v[j + 1] == v[j] + 1 {
            j += 1;
        }
        parts.push(if i == j { v[i].to_string() } else { format!("{}-{}", v[i], v[j]) });
        i = j + 1;
    }
    parts.join(",")
}

/// Checks, without changing anything, that this process may run on every CPU of `cpus`, so that
/// `follower fly` can refuse a wrong `inference.cpu_affinity` before it opens anything.
pub fn check_allowed(cpus: &[usize]) -> Result<(), String> {
    if cpus.is_empty() {
        return Ok(());
    }
    let allowed =
        current_thread_cpus().map_err(|e| format!("inference.cpu_affinity: cannot read this process's CPUs: {e}"))?;
    let missing: Vec<usize> = cpus.iter().copied().filter(|c| !allowed.contains(c)).collect();
    if missing.is_empty() {
        Ok(())
    } else {
        Err(format!(
            "inference.cpu_affinity names CPU {} that this process may not use; it may run on CPUs {}",
            format_cpus(&missing),
            format_cpus(&allowed)
        ))
    }
}

/// Pins the calling thread to `cpus` (see the module docs). An empty list does nothing.
/// The error names `inference.cpu_affinity` and the CPUs this process may use.
pub fn pin_current_thread(cpus: &[usize]) -> Result<(), String> {
    if cpus.is_empty() {
        return Ok(());
    }
    // SAFETY: as in `current_thread_cpus`; CPU_SET is only called with ids < MAX_CPUS (checked
    // here: the list may come from code, not only from a validated config).
    let r = unsafe {
        let mut set: libc::cpu_set_t = std::mem::zeroed();
        for &c in cpus {
            if c >= MAX_CPUS {
                return Err(format!("inference.cpu_affinity: CPU {c} is out of range (0..{MAX_CPUS})"));
            }
            libc::CPU_SET(c, &mut set);
        }
        libc::sched_setaffinity(0, std::mem::size_of::<libc::cpu_set_t>(), &set)
    };
    if r != 0 {
        let e = io::Error::last_os_error();
        let allowed = current_thread_cpus().map(|c| format_cpus(&c)).unwrap_or_else(|_| "unknown".into());
        return Err(format!(
            "inference.cpu_affinity = [{}]: cannot pin the pipeline thread ({e}); this process may run on CPUs {allowed}",
            cpus.iter().map(|c| c.to_string()).collect::<Vec<_>>().join(", ")
        ));
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn validation_checks_range_and_duplicates() {
        assert_eq!(validate_cpu_list(&[]).unwrap(), Vec::<usize>::new());
        assert_eq!(validate_cpu_list(&[4, 5]).unwrap(), vec![4, 5]);
        assert!(validate_cpu_list(&[1024]).unwrap_err().contains("out of range"));
        assert!(validate_cpu_list(&[2, 2]).unwrap_err().contains("twice"));
    }

    #[test]
    fn cpu_lists_format_as_ranges() {
        assert_eq!(format_cpus(&[0, 1, 2, 3, 6]), "0-3,6");
        assert_eq!(format_cpus(&[5]), "5");
        assert_eq!(format_cpus(&[]), "");
    }

    /// On this machine: a fresh thread pinned to the last CPU it may use runs there, and its
    /// mask is exactly that CPU; the thread that spawned it keeps its own mask.
    #[test]
    fn pinning_pins_the_calling_thread_only() {
        let before = current_thread_cpus().unwrap();
        assert!(!before.is_empty());
        let target = *before.last().unwrap();
        let (mask, ran_on) = std::thread::spawn(move || {
            pin_current_thread(&[target]).unwrap();
            // Give the scheduler a moment to migrate (it does at once; this is belt and braces).
            std::thread::yield_now();
            let mut on = Vec::new();
            for _ in 0..50 {
                on.push(current_cpu().unwrap());
                std::hint::black_box((0..10_000u64).sum::<u64>());
            }
            (current_thread_cpus().unwrap(), on)
        })
        .join()
        .unwrap();
        assert_eq!(mask, vec![target]);
        assert!(ran_on.iter().all(|&c| c == target), "ran on {ran_on:?}, pinned to {target}");
        assert_eq!(current_thread_cpus().unwrap(), before, "the spawning thread's mask is unchanged");
        // An empty list is a no-op.
        pin_current_thread(&[]).unwrap();
        assert_eq!(current_thread_cpus().unwrap(), before);
    }

    #[test]
    fn a_cpu_that_is_not_there_is_an_error_naming_the_key() {
        let e = std::thread::spawn(|| pin_current_thread(&[MAX_CPUS - 1])).join().unwrap().unwrap_err();
        assert!(e.contains("inference.cpu_affinity") && e.contains("may run on CPUs"), "{e}");
        let e = pin_current_thread(&[MAX_CPUS]).unwrap_err();
        assert!(e.contains("out of range"), "{e}");
        let e = check_allowed(&[MAX_CPUS - 1]).unwrap_err();
        assert!(e.contains("inference.cpu_affinity") && e.contains("1023"), "{e}");
        check_allowed(&current_thread_cpus().unwrap()).unwrap();
        check_allowed(&[]).unwrap();
    }
}
