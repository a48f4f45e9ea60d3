//! Atomic file writes: a temporary file in the same folder, flushed to disk, then renamed over
//! the target, so a reader (or a crash) sees the old file or the new one, never a mix.

use std::fs::{self, File};
use std::io::{self, Write};
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicU64, Ordering};

static COUNTER: AtomicU64 = AtomicU64::new(0);

fn temp_path(path: &Path) -> PathBuf {
    let name = path
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_default();
    let n = COUNTER.fetch_add(1, Ordering::Relaxed);
    path.with_file_name(format!(".{name}.tmp.{}.{n}", std::process::id()))
}

/// Writes `path` atomically with whatever `fill` writes. If `fill` fails (or the process dies)
/// part-way, `path` keeps its old content and the temporary file is removed (when we live).
pub fn write_atomic_with<F>(path: &Path, fill: F) -> io::Result<()>
where
    F: FnOnce(&mut dyn Write) -> io::Result<()>,
{
    let tmp = temp_path(path);
    let result = (|| {
        let mut file = File::create(&tmp)?;
        {
            let mut w = io::BufWriter::new(&mut file);
            fill(&mut w)?;
            w.flush()?;
        }
        file.sync_all()?;
        drop(file);
        fs::rename(&tmp, path)?;
        // Make the rename itself durable.
        #[cfg(unix)]
        if let Some(dir) = path.parent() {
            let dir = if dir.as_os_str().is_empty() {
                Path::new(".")
            } else {
                dir
            };
            File::open(dir)?.sync_all()?;
        }
        Ok(())
    })();
    if result.is_err() {
        let _ = fs::remove_file(&tmp);
    }
    result
}

/// Writes `bytes` to `path` atomically.
pub fn write_atomic(path: &Path, bytes: &[u8]) -> io::Result<()> {
    write_atomic_with(path, |w| w.write_all(bytes))
}

/// Writes `bytes` to `path` atomically unless the file already holds exactly these bytes, so
/// an untouched file is never rewritten (its mtime and content stay as they were). Returns
/// whether it wrote.
pub fn write_if_changed(path: &Path, bytes: &[u8]) -> io::Result<bool> {
    match fs::read(path) {
        Ok(old) if old == bytes => return Ok(false),
        Ok(_) => {}
        Err(e) if e.kind() == io::ErrorKind::NotFound => {}
        Err(e) => return Err(e),
    }
    write_atomic(path, bytes)?;
    Ok(true)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn interrupted_write_keeps_the_old_file() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("label.json");
        write_atomic(&p, b"old content").unwrap();
        // The writer dies half-way: 4 KiB written, then an error (a full disk, a crash).
        let err = write_atomic_with(&p, |w| {
            w.write_all(&[b'x'; 4096])?;
            Err(io::Error::other("interrupted"))
        })
        .unwrap_err();
        assert_eq!(err.to_string(), "interrupted");
        assert_eq!(fs::read(&p).unwrap(), b"old content");
        // No temporary file is left behind.
        let names: Vec<_> = fs::read_dir(dir.path())
            .unwrap()
            .map(|e| e.unwrap().file_name())
            .collect();
        assert_eq!(names, vec![std::ffi::OsString::from("label.json")]);
    }

    const CHILD_ENV: &str = "DEEPFLY_ATOMIC_WRITER_CHILD";

    /// Not a check of its own: the body of the child process that
    /// `killed_writer_leaves_old_or_new` starts (with `--ignored`) and kills. Ignored so that it
    /// never counts as a passing test in a normal run.
    #[test]
    #[ignore = "child process of killed_writer_leaves_old_or_new"]
    fn writer_child_process() {
        let Ok(p) = std::env::var(CHILD_ENV) else {
            return;
        };
        let (a, b) = (vec![b'A'; 2_000_000], vec![b'B'; 3_000_000]);
        loop {
            write_atomic(Path::new(&p), &b).unwrap();
            write_atomic(Path::new(&p), &a).unwrap();
        }
    }

    #[test]
    fn killed_writer_leaves_old_or_new() {
        // kill -9 of a process in the middle of a stream of atomic writes of 2 MB and 3 MB
        // files: afterwards the file holds one complete version, never a mix or a prefix.
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("data.bin");
        fs::write(&p, vec![b'A'; 2_000_000]).unwrap();
        let mut child = std::process::Command::new(std::env::current_exe().unwrap())
            .args([
                "atomic::tests::writer_child_process",
                "--exact",
                "--ignored",
                "--nocapture",
            ])
            .env(CHILD_ENV, &p)
            .stdout(std::process::Stdio::null())
            .spawn()
            .unwrap();
        // Read while it writes; the child must be seen to replace the file (B) at least once,
        // or this test would pass without a writer.
        let start = std::time::Instant::now();
        let mut seen_b = false;
        while start.elapsed() < std::time::Duration::from_secs(20)
            && !(seen_b && start.elapsed().as_millis() > 300)
        {
            let got = fs::read(&p).unwrap();
            let whole_a = got.len() == 2_000_000 && got.iter().all(|&c| c == b'A');
            let whole_b = got.len() == 3_000_000 && got.iter().all(|&c| c == b'B');
            assert!(whole_a || whole_b, "read {} bytes of a mix", got.len());
            seen_b |= whole_b;
        }
        assert!(seen_b, "the writer process never wrote");
        child.kill().unwrap(); // SIGKILL on unix
        child.wait().unwrap();
        let got = fs::read(&p).unwrap();
        let whole_a = got.len() == 2_000_000 && got.iter().all(|&c| c == b'A');
        let whole_b = got.len() == 3_000_000 && got.iter().all(|&c| c == b'B');
        assert!(
            whole_a || whole_b,
            "file holds {} bytes of a mix",
            got.len()
        );
    }

    #[test]
    fn unchanged_file_is_not_rewritten() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("l.json");
        assert!(write_if_changed(&p, b"{}").unwrap());
        let before = fs::metadata(&p).unwrap().modified().unwrap();
        std::thread::sleep(std::time::Duration::from_millis(20));
        assert!(!write_if_changed(&p, b"{}").unwrap());
        assert_eq!(fs::metadata(&p).unwrap().modified().unwrap(), before);
        assert!(write_if_changed(&p, b"{\"a\":1}").unwrap());
        assert_eq!(fs::read(&p).unwrap(), b"{\"a\":1}");
    }
}
