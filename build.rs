//! Build script: stamps the binary with its build time, for `follower check`'s clock check
//! (a board whose clock is behind the build date has no RTC battery and no time sync).
//! `SOURCE_DATE_EPOCH` (reproducible builds, the .deb) wins over the current time.

use std::time::{SystemTime, UNIX_EPOCH};

fn main() {
    println!("cargo:rerun-if-changed=build.rs");
    println!("cargo:rerun-if-env-changed=SOURCE_DATE_EPOCH");
    let epoch = std::env::var("SOURCE_DATE_EPOCH")
        .ok()
        .and_then(|s| s.trim().parse::<u64>().ok())
        .unwrap_or_else(|| SystemTime::now().duration_since(UNIX_EPOCH).map(|d| d.as_secs()).unwrap_or(0));
    println!("cargo:rustc-env=FOLLOWER_BUILD_EPOCH={epoch}");
}
