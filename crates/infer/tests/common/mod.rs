//! What the loopback tests with third-party peers share: free ports, and the rule for a peer
//! that is not installed (skip with a notice here; under CI=true, fail — `make test` installs
//! every peer).

#![allow(dead_code)] // each test file uses part of it

use std::process::{Command, Stdio};
use std::sync::{Mutex, MutexGuard};

pub fn free_udp_port() -> u16 {
    let s = std::net::UdpSocket::bind("127.0.0.1:0").unwrap();
    s.local_addr().unwrap().port()
}

/// Whether `program args` runs and succeeds; `what` names the peer in the notice.
pub fn have(program: &str, args: &[&str], what: &str) -> bool {
    let ok = Command::new(program)
        .args(args)
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .status()
        .is_ok_and(|s| s.success());
    if !ok {
        assert!(
            std::env::var("CI").is_err(),
            "CI must have {what} (make test installs it)"
        );
        eprintln!("skipping: {what} is not installed (make test installs it)");
    }
    ok
}

static SERIAL: Mutex<()> = Mutex::new(());

/// One peer test at a time in a test binary: their timeouts are seconds, and several Python
/// peers starting at once on a 2-core machine would eat into them.
pub fn serial() -> MutexGuard<'static, ()> {
    SERIAL.lock().unwrap_or_else(|e| e.into_inner())
}
