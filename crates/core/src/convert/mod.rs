//! Label import and export: COCO JSON, YOLO txt and Pascal VOC XML, so CVAT, Label Studio and
//! LabelImg users can move labels in and out.
//!
//! Coordinates cross exactly: every conversion is done in f64 from the f32 box and rounded back
//! to f32 once, so `export → import` gives the same f32 values (no 1 px drift). The pixel
//! conventions:
//!
//! | format | box | deepfly `(x0, y0, x1, y1)` |
//! |---|---|---|
//! | COCO | `bbox = [x, y, w, h]`, continuous pixels | `x = x0, w = x1 - x0` |
//! | YOLO | `class cx cy w h`, fractions of the map | `cx = (x0 + x1) / 2W, w = (x1 - x0) / W` |
//! | VOC  | `xmin ymin xmax ymax`, 1-based inclusive pixel indices (the devkit's) | `xmin = x0 + 1, xmax = x1` |
//!
//! States: only labelled and verified maps are exported. COCO keeps the state in an extra
//! image field `deepfly_state`; YOLO and VOC have no place for it, so their imports give
//! `labelled`. A labelled map with no boxes ("no navigable space") is a COCO image without
//! annotations, an empty YOLO file, or a VOC file without objects; a map absent from the
//! export is unlabelled. Import never touches a label whose boxes and state are unchanged.

mod coco;
mod voc;
mod yolo;

use crate::boxes::{FrameSize, NavBox, sort_left_to_right};
use crate::dataset::{Dataset, DatasetError, Label, LabelState};
use std::path::{Path, PathBuf};

/// The category name deepfly uses in every format.
pub const CATEGORY: &str = "navigable";

/// A foreign label format.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum LabelFormat {
    /// One `annotations.json` (COCO detection format).
    Coco,
    /// `labels/ID.txt` per map and `classes.txt` (YOLO / Darknet).
    Yolo,
    /// `ID.xml` per map (Pascal VOC, as LabelImg writes it).
    Voc,
}

impl std::str::FromStr for LabelFormat {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s.to_ascii_lowercase().as_str() {
            "coco" => Ok(Self::Coco),
            "yolo" => Ok(Self::Yolo),
            "voc" | "pascal-voc" => Ok(Self::Voc),
            _ => Err(format!("unknown label format `{s}` (coco, yolo or voc)")),
        }
    }
}

impl std::fmt::Display for LabelFormat {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(match self {
            Self::Coco => "coco",
            Self::Yolo => "yolo",
            Self::Voc => "voc",
        })
    }
}

/// One map's labels as read from a foreign file.
#[derive(Debug, Clone, PartialEq)]
pub struct Imported {
    pub id: String,
    /// Left to right.
    pub boxes: Vec<NavBox>,
    /// The state, where the format keeps it (COCO export of deepfly); else `labelled`.
    pub state: LabelState,
}

/// A problem in a foreign file.
#[derive(Debug, Clone, PartialEq)]
pub struct ImportProblem {
    pub path: PathBuf,
    pub message: String,
}

impl std::fmt::Display for ImportProblem {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "{}: {}", self.path.display(), self.message)
    }
}

/// Errors of import and export.
#[derive(Debug, thiserror::Error)]
pub enum ConvertError {
    #[error("{}: {source}", path.display())]
    Io {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("{} problem(s) in the {format} labels; nothing was imported:\n{}", problems.len(), problems.iter().map(|p| format!("  {p}")).collect::<Vec<_>>().join("\n"))]
    Invalid {
        format: LabelFormat,
        problems: Vec<ImportProblem>,
    },
    #[error(transparent)]
    Dataset(#[from] DatasetError),
}

pub(crate) fn io_err(path: &Path) -> impl FnOnce(std::io::Error) -> ConvertError + '_ {
    move |source| ConvertError::Io {
        path: path.to_path_buf(),
        source,
    }
}

/// What an export wrote.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct ExportSummary {
    /// Maps exported (labelled or verified).
    pub maps: usize,
    /// Boxes exported.
    pub boxes: usize,
    /// Unlabelled maps left out.
    pub skipped_unlabelled: usize,
    /// Files written.
    pub files: Vec<PathBuf>,
}

/// What an import changed.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct ImportSummary {
    /// Label files written (new or changed).
    pub written: usize,
    /// Labels already identical, not rewritten.
    pub unchanged: usize,
}

impl ExportSummary {
    /// The line both CLIs print after an export of `format` to `out`.
    pub fn message(&self, format: LabelFormat, out: &Path) -> String {
        format!(
            "exported {} maps ({} boxes) as {format} to {}; {} unlabelled maps left out",
            self.maps,
            self.boxes,
            out.display(),
            self.skipped_unlabelled
        )
    }
}

impl ImportSummary {
    /// The line both CLIs print after an import of `format` labels into `dataset`.
    pub fn message(&self, format: LabelFormat, dataset: &Path) -> String {
        format!(
            "imported {format} labels into {}: {} written, {} unchanged",
            dataset.display(),
            self.written,
            self.unchanged
        )
    }
}

/// The labelled samples of a dataset, for exporters: `(id, label)`.
fn answered(ds: &Dataset) -> (Vec<(&str, &Label)>, usize) {
    let mut out = Vec::new();
    let mut skipped = 0;
    for s in ds.samples() {
        if s.label.state.has_answer() {
            out.push((s.id.as_str(), &s.label));
        } else {
            skipped += 1;
        }
    }
    (out, skipped)
}

/// Exports the labelled maps of `ds` into the folder `out` (created if needed).
pub fn export(
    ds: &Dataset,
    format: LabelFormat,
    out: &Path,
) -> Result<ExportSummary, ConvertError> {
    std::fs::create_dir_all(out).map_err(io_err(out))?;
    let (items, skipped) = answered(ds);
    let files = match format {
        LabelFormat::Coco => coco::export(ds, &items, out)?,
        LabelFormat::Yolo => yolo::export(ds.size(), &items, out)?,
        LabelFormat::Voc => voc::export(ds, &items, out)?,
    };
    Ok(ExportSummary {
        maps: items.len(),
        boxes: items.iter().map(|(_, l)| l.boxes.len()).sum(),
        skipped_unlabelled: skipped,
        files,
    })
}

/// Reads foreign labels for maps of `size` from `input` (COCO: the JSON file; YOLO: the folder
/// with `labels/` or the txt files; VOC: the folder of XML files). Every problem is collected;
/// any problem fails the read, so a partial import never happens.
pub fn read(
    format: LabelFormat,
    input: &Path,
    size: FrameSize,
) -> Result<Vec<Imported>, ConvertError> {
    let mut problems = Vec::new();
    let mut items = match format {
        LabelFormat::Coco => coco::read(input, size, &mut problems)?,
        LabelFormat::Yolo => yolo::read(input, size, &mut problems)?,
        LabelFormat::Voc => voc::read(input, size, &mut problems)?,
    };
    let mut seen = std::collections::HashSet::new();
    for it in &items {
        if !seen.insert(it.id.as_str()) {
            problems.push(ImportProblem {
                path: input.to_path_buf(),
                message: format!("map `{}` appears more than once", it.id),
            });
        }
        if it.boxes.len() > crate::MAX_BOXES {
            problems.push(ImportProblem {
                path: input.to_path_buf(),
                message: format!(
                    "map `{}` has {} boxes, at most {}",
                    it.id,
                    it.boxes.len(),
                    crate::MAX_BOXES
                ),
            });
        }
    }
    if !problems.is_empty() {
        return Err(ConvertError::Invalid { format, problems });
    }
    for it in &mut items {
        sort_left_to_right(&mut it.boxes);
    }
    items.sort_by(|a, b| a.id.cmp(&b.id));
    Ok(items)
}

/// Reads foreign labels and writes them into `ds`. Every imported map must be in the dataset.
/// A label whose boxes and state are unchanged keeps its file untouched (and its flag and note);
/// a changed one is written atomically.
pub fn import(
    ds: &mut Dataset,
    format: LabelFormat,
    input: &Path,
) -> Result<ImportSummary, ConvertError> {
    let items = read(format, input, ds.size())?;
    let unknown: Vec<ImportProblem> = items
        .iter()
        .filter(|it| ds.sample(&it.id).is_none())
        .map(|it| ImportProblem {
            path: input.to_path_buf(),
            message: format!(
                "map `{}` is not in the dataset {}",
                it.id,
                ds.root().display()
            ),
        })
        .collect();
    if !unknown.is_empty() {
        return Err(ConvertError::Invalid {
            format,
            problems: unknown,
        });
    }
    let mut summary = ImportSummary::default();
    for it in items {
        let old = ds.sample(&it.id).expect("checked above").label.clone();
        // YOLO and VOC cannot say "verified": keep a verified label verified if its boxes
        // did not change.
        let state = if old.state == LabelState::Verified
            && it.state == LabelState::Labelled
            && old.boxes == it.boxes
        {
            LabelState::Verified
        } else {
            it.state
        };
        let new = Label {
            state,
            boxes: it.boxes,
            ..old.clone()
        };
        if new == old && ds.label_path(&it.id).exists() {
            summary.unchanged += 1;
            continue;
        }
        if ds.save_label(&it.id, &new)? {
            summary.written += 1;
        } else {
            summary.unchanged += 1;
        }
    }
    Ok(summary)
}

/// f32 box corners → f64, where the conversions happen.
pub(crate) fn corners(b: &NavBox) -> [f64; 4] {
    [b.x0 as f64, b.y0 as f64, b.x1 as f64, b.y1 as f64]
}

/// Builds a validated box from f64 corners (rounded to f32 once), or a message.
pub(crate) fn make_box(c: [f64; 4], size: FrameSize) -> Result<NavBox, String> {
    let b = NavBox {
        x0: c[0] as f32,
        y0: c[1] as f32,
        x1: c[2] as f32,
        y1: c[3] as f32,
    };
    b.validate(size).map(|_| b).map_err(|e| e.to_string())
}

/// Shortest text form of an f64 that parses back to the same value ("13" for 13.0).
pub(crate) fn num(v: f64) -> String {
    format!("{v}")
}

/// Files in `dir` ending in `.ext`, sorted, except `skip`.
pub(crate) fn list_files(dir: &Path, ext: &str, skip: &str) -> Result<Vec<PathBuf>, ConvertError> {
    let mut paths: Vec<PathBuf> = std::fs::read_dir(dir)
        .map_err(io_err(dir))?
        .flatten()
        .map(|e| e.path())
        .filter(|p| {
            p.extension().is_some_and(|e| e == ext) && p.file_name().is_some_and(|n| n != skip)
        })
        .collect();
    paths.sort();
    Ok(paths)
}

/// The file stem of a path-like name ("maps/000001.png" → "000001").
pub(crate) fn stem(name: &str) -> String {
    let base = name.rsplit(['/', '\\']).next().unwrap_or(name);
    match base.rsplit_once('.') {
        Some((s, _)) if !s.is_empty() => s.to_string(),
        _ => base.to_string(),
    }
}
