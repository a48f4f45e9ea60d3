//! A `dfannotate serve` process for the socket tests. It binds port 0 and the test reads the
//! URL it prints, so tests running side by side never race for a port.

use std::io::BufRead;
use std::path::Path;
use std::process::{Child, ChildStdout, Command, Stdio};

/// A running `dfannotate serve`, killed (SIGKILL) and reaped when dropped.
pub struct Served {
    pub child: Child,
    /// `http://127.0.0.1:PORT`, no trailing slash.
    pub base: String,
    _stdout: ChildStdout,
}

impl Drop for Served {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

/// Starts `dfannotate serve DATASET --port 0` and waits for the URL it prints once bound.
pub fn serve(dataset: &Path) -> Served {
    let mut child = Command::new(env!("CARGO_BIN_EXE_dfannotate"))
        .args(["serve", dataset.to_str().unwrap(), "--port", "0"])
        .stdout(Stdio::piped())
        .spawn()
        .unwrap();
    let stdout = child.stdout.take().unwrap();
    let mut lines = std::io::BufReader::new(stdout);
    let mut line = String::new();
    lines.read_line(&mut line).unwrap();
    // "dfannotate: labelling DATASET at http://127.0.0.1:PORT/"
    let url = line
        .trim()
        .rsplit(' ')
        .next()
        .filter(|u| u.starts_with("http://127.0.0.1:") && u.ends_with('/'))
        .unwrap_or_else(|| panic!("dfannotate printed no URL: {line:?}"))
        .trim_end_matches('/')
        .to_string();
    Served {
        child,
        base: url,
        _stdout: lines.into_inner(),
    }
}
