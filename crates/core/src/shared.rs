//! The workplace's shared data beside the repository (`../shared`): the stereo scenes with
//! ground truth and the camera calibration. Tests and benchmarks read them from there (they are
//! never copied into the repository); a clone without them skips with a notice, but CI, which
//! has them, fails.

use std::path::PathBuf;

/// `../shared` relative to the repository root this crate was built from.
pub fn root() -> PathBuf {
    std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../../../shared")
}

/// `../shared/REL` if it exists. If it does not: `None` after a notice on stderr, or a panic
/// (a failing test) when `CI=true`.
pub fn locate(rel: &str) -> Option<PathBuf> {
    let p = root().join(rel);
    if p.exists() {
        return Some(p);
    }
    assert!(
        std::env::var("CI").as_deref() != Ok("true"),
        "CI must have {}",
        p.display()
    );
    eprintln!(
        "skipped: {} not found (a clone outside the workplace)",
        p.display()
    );
    None
}
