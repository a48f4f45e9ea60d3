//! Frame sources and vehicle links that need no hardware: image files, a recorded flight
//! (`--record DIR`, replayed), and a link that prints its commands as JSON lines.

use crate::fly::{Command, Frame, FrameSource, LinkError, Odometry, SourceError, VehicleLink};
use std::io::Write;
use std::path::{Path, PathBuf};

/// Frames from image files, in the order given (`--source files:A.png,B.png,...`).
pub struct FilesSource {
    paths: Vec<PathBuf>,
    next: usize,
}

impl FilesSource {
    pub fn new(paths: Vec<PathBuf>) -> Self {
        Self { paths, next: 0 }
    }

    /// The frame pairs of a recorded flight (`DIR/cycle-NNNN/a.png` and `b.png`), in order.
    pub fn recording(dir: &Path) -> Result<Self, SourceError> {
        let rd = std::fs::read_dir(dir)
            .map_err(|e| SourceError::Lost(format!("reading {}: {e}", dir.display())))?;
        let mut cycles: Vec<PathBuf> = rd
            .filter_map(|e| e.ok().map(|e| e.path()))
            .filter(|p| {
                p.is_dir()
                    && p.file_name()
                        .and_then(|n| n.to_str())
                        .is_some_and(|n| n.starts_with("cycle-"))
            })
            .collect();
        cycles.sort();
        if cycles.is_empty() {
            return Err(SourceError::Lost(format!(
                "{}: no cycle-NNNN folders (not a recording made with --record?)",
                dir.display()
            )));
        }
        let mut paths = Vec::new();
        for c in cycles {
            let (a, b) = (c.join("a.png"), c.join("b.png"));
            if a.exists() && b.exists() {
                paths.push(a);
                paths.push(b);
            }
        }
        Ok(Self::new(paths))
    }
}

impl FrameSource for FilesSource {
    fn grab(&mut self) -> Result<Frame, SourceError> {
        let Some(p) = self.paths.get(self.next) else {
            return Err(SourceError::Ended);
        };
        self.next += 1;
        let img = deepfly_stereo::eval::load_grey(p)
            .map_err(|e| SourceError::Bad(format!("{}: {e}", p.display())))?;
        Ok(Frame {
            image: img,
            time_s: self.next as f64,
        })
    }

    fn describe(&self) -> String {
        match self.paths.get(self.next.saturating_sub(1)) {
            Some(p) => format!("files ({})", p.display()),
            None => "files".into(),
        }
    }
}

/// Prints every command as a JSON line (on stdout, or any writer) and reports it done: for
/// piping into another program, and for trying the loop without a vehicle.
pub struct PrintLink<W: Write> {
    out: W,
}

impl PrintLink<std::io::Stdout> {
    pub fn stdout() -> Self {
        Self {
            out: std::io::stdout(),
        }
    }
}

impl<W: Write> PrintLink<W> {
    pub fn new(out: W) -> Self {
        Self { out }
    }
    pub fn into_inner(self) -> W {
        self.out
    }
}

impl<W: Write> VehicleLink for PrintLink<W> {
    fn execute(&mut self, cmd: &Command) -> Result<(), LinkError> {
        let line = serde_json::to_string(cmd).expect("commands serialise");
        writeln!(self.out, "{line}")
            .and_then(|_| self.out.flush())
            .map_err(|e| LinkError::Lost(format!("writing the command: {e}")))
    }
    fn odometry(&mut self) -> Option<Odometry> {
        None
    }
    fn describe(&self) -> String {
        "stdout".into()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn print_link_writes_one_json_line_per_command() {
        let mut l = PrintLink::new(Vec::new());
        l.execute(&Command::Slide { right_m: -0.25 }).unwrap();
        l.execute(&Command::Land).unwrap();
        let text = String::from_utf8(l.into_inner()).unwrap();
        assert_eq!(
            text,
            "{\"command\":\"slide\",\"right_m\":-0.25}\n{\"command\":\"land\"}\n"
        );
    }

    #[test]
    fn files_end_and_bad_files_are_named() {
        let dir = tempfile::tempdir().unwrap();
        let a = dir.path().join("a.png");
        image::GrayImage::from_pixel(8, 8, image::Luma([9]))
            .save(&a)
            .unwrap();
        let junk = dir.path().join("junk.png");
        std::fs::write(&junk, b"nope").unwrap();
        let mut s = FilesSource::new(vec![a, junk]);
        assert_eq!(s.grab().unwrap().image.width(), 8);
        let e = s.grab().unwrap_err();
        assert!(e.to_string().contains("junk.png"), "{e}");
        assert!(matches!(s.grab(), Err(SourceError::Ended)));
        let e = FilesSource::recording(dir.path()).err().unwrap();
        assert!(e.to_string().contains("no cycle-NNNN"), "{e}");
    }
}
