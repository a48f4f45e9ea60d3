//! The dataset on disk, its loader and its checker.
//!
//! ```text
//! datasets/NAME/
//!   manifest.json        format, version, map size, provenance, splits (ids per split)
//!   maps/ID.png          8-bit greyscale normalised disparity, map_size
//!   raw/ID.png           optional (manifest "raw_disparity": true): 16-bit disparity × 256,
//!                        0 = no estimate (KITTI's convention, see disparity::DisparityMap)
//!   labels/ID.json       {"state": "unlabelled" | "labelled" | "verified", "boxes": [...]}
//!   meta/ID.json         optional: where this sample came from (a JSON object; synthetic
//!                        samples record environment, lighting, world seed and true motion)
//! ```
//!
//! A map without a label file is unlabelled. `labelled` with no boxes means "no navigable
//! space", which is different from "not labelled yet". Boxes are stored left to right.
//! Every write goes through [`crate::atomic`]; a label whose bytes would not change is not
//! rewritten.

use crate::atomic::{write_atomic, write_if_changed};
use crate::augment::Augmentation;
use crate::boxes::{BoxError, FrameSize, MAX_BOXES, NavBox, is_strictly_left_to_right};
use crate::disparity::DisparityMap;
use crate::target::{Target, TargetConfig, encode};
use image::{GrayImage, ImageDecoder, ImageReader};
use rayon::prelude::*;
use serde::{Deserialize, Serialize};
use std::collections::{BTreeMap, HashMap, HashSet};
use std::fmt;
use std::io::Cursor;
use std::path::{Path, PathBuf};

/// The `format` field of every manifest.
pub const FORMAT: &str = "deepfly-dataset";
/// The manifest version this code writes and reads.
pub const FORMAT_VERSION: u32 = 1;
/// File name of the manifest inside a dataset folder.
pub const MANIFEST: &str = "manifest.json";

/// `manifest.json`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Manifest {
    /// Always [`FORMAT`].
    pub format: String,
    /// [`FORMAT_VERSION`].
    pub version: u32,
    /// Dataset name, for people.
    pub name: String,
    /// Size of every map.
    pub map_size: FrameSize,
    /// Whether `raw/ID.png` (16-bit disparity) exists for every sample.
    #[serde(default)]
    pub raw_disparity: bool,
    /// Where the data came from.
    pub provenance: Provenance,
    /// Sample ids per split name ("train", "val", ...); each id in exactly one split.
    pub splits: BTreeMap<String, Vec<String>>,
}

impl Manifest {
    /// Reads `root/manifest.json` without checking the rest of the dataset.
    pub fn read(root: &Path) -> Result<Manifest, DatasetError> {
        let path = root.join(MANIFEST);
        let bytes = std::fs::read(&path).map_err(io_err(&path))?;
        serde_json::from_slice(&bytes).map_err(|e| DatasetError::Invalid {
            root: root.to_path_buf(),
            problems: vec![Problem {
                path,
                kind: json_problem(&e),
            }],
        })
    }

    /// Samples listed over all splits.
    pub fn sample_count(&self) -> usize {
        self.splits.values().map(|v| v.len()).sum()
    }
}

/// Where a dataset came from.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Provenance {
    /// What made it: "synthetic-shapes", "bebop-flights", "import:coco", ...
    pub source: String,
    /// The command that re-creates it, if there is one.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub command: Option<String>,
    /// Free text.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub description: Option<String>,
}

impl Provenance {
    /// A provenance with only its source (no command, no description).
    pub fn source(source: impl Into<String>) -> Self {
        Self {
            source: source.into(),
            command: None,
            description: None,
        }
    }
}

/// Labelling progress of one map.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum LabelState {
    /// Nobody has labelled it yet (a missing label file means this too).
    #[default]
    Unlabelled,
    /// Labelled: 0–3 boxes; 0 boxes = no navigable space.
    Labelled,
    /// Labelled and checked by a second look.
    Verified,
}

impl LabelState {
    pub fn as_str(&self) -> &'static str {
        match self {
            LabelState::Unlabelled => "unlabelled",
            LabelState::Labelled => "labelled",
            LabelState::Verified => "verified",
        }
    }

    /// Labelled or verified: the boxes are an answer.
    pub fn has_answer(&self) -> bool {
        !matches!(self, LabelState::Unlabelled)
    }
}

fn is_false(b: &bool) -> bool {
    !*b
}

/// `labels/ID.json`.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Label {
    pub state: LabelState,
    /// 0–3 boxes, left to right.
    #[serde(default)]
    pub boxes: Vec<NavBox>,
    /// Marked for review.
    #[serde(default, skip_serializing_if = "is_false")]
    pub flagged: bool,
    /// Free text.
    #[serde(default, skip_serializing_if = "String::is_empty")]
    pub note: String,
}

impl Label {
    /// A labelled map with these boxes (sorted left to right).
    pub fn labelled(mut boxes: Vec<NavBox>) -> Self {
        crate::boxes::sort_left_to_right(&mut boxes);
        Label {
            state: LabelState::Labelled,
            boxes,
            ..Label::default()
        }
    }

    /// The canonical file bytes (pretty JSON and a newline), so equal labels give equal files.
    pub fn to_bytes(&self) -> Vec<u8> {
        let mut v = serde_json::to_vec_pretty(self).expect("labels always serialise");
        v.push(b'\n');
        v
    }

    /// Everything wrong with this label for a map of `frame`.
    pub fn problems(&self, frame: FrameSize) -> Vec<ProblemKind> {
        let mut out = Vec::new();
        if self.boxes.len() > MAX_BOXES {
            out.push(ProblemKind::TooManyBoxes(self.boxes.len()));
        }
        for (index, b) in self.boxes.iter().enumerate() {
            if let Err(error) = b.validate(frame) {
                out.push(ProblemKind::BadBox { index, error });
            }
        }
        if let Some(slot) =
            (1..self.boxes.len()).find(|&i| !is_strictly_left_to_right(&self.boxes[i - 1..=i]))
        {
            out.push(ProblemKind::Unsorted { slot });
        }
        if self.state == LabelState::Unlabelled && !self.boxes.is_empty() {
            out.push(ProblemKind::UnlabelledWithBoxes(self.boxes.len()));
        }
        out
    }
}

/// How bad a problem is.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord)]
pub enum Severity {
    /// The dataset cannot be used until it is fixed.
    Error,
    /// Worth a look; the dataset still loads.
    Warning,
}

/// One thing wrong with a dataset.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum ProblemKind {
    #[error("cannot read: {0}")]
    Unreadable(String),
    #[error("malformed JSON at line {line}, column {column}: {message}")]
    Json {
        line: usize,
        column: usize,
        message: String,
    },
    #[error("format is `{0}`, expected `{FORMAT}`")]
    WrongFormat(String),
    #[error("format version {0} is not supported (this deepfly reads version {FORMAT_VERSION})")]
    WrongVersion(u32),
    #[error("map size {0} is not usable (both sides must be at least 1 pixel)")]
    BadMapSize(FrameSize),
    #[error(
        "sample id `{0}` must be 1-128 characters of A-Z a-z 0-9 . _ -, not starting with . or -"
    )]
    BadId(String),
    #[error("sample id `{id}` is listed in split `{first}` and again in split `{second}`")]
    DuplicateId {
        id: String,
        first: String,
        second: String,
    },
    #[error("split name `{0}` is empty or not a plain word")]
    BadSplit(String),
    #[error("the manifest lists no samples")]
    NoSamples,
    #[error("missing map for sample `{0}`")]
    MissingMap(String),
    #[error("missing raw disparity for sample `{0}` (the manifest says raw_disparity = true)")]
    MissingRaw(String),
    #[error("image is {found}, the manifest says {expected}")]
    WrongSize {
        expected: FrameSize,
        found: FrameSize,
    },
    #[error("image is {found}, expected {expected}")]
    WrongPixelFormat {
        expected: &'static str,
        found: String,
    },
    #[error("corrupt image: {0}")]
    CorruptImage(String),
    #[error("{0} boxes, at most {MAX_BOXES} are allowed")]
    TooManyBoxes(usize),
    #[error("box {index}: {error}")]
    BadBox { index: usize, error: BoxError },
    #[error("boxes are not sorted left to right: box {slot} is not right of box {}", slot - 1)]
    Unsorted { slot: usize },
    #[error("state is `unlabelled` but the label has {0} boxes")]
    UnlabelledWithBoxes(usize),
    #[error("not listed in manifest.json")]
    Unlisted,
    #[error("leftover temporary file of an interrupted write")]
    LeftoverTemp,
    #[error("sample metadata is not a JSON object: {0}")]
    BadMeta(String),
}

impl ProblemKind {
    pub fn severity(&self) -> Severity {
        match self {
            ProblemKind::Unlisted
            | ProblemKind::LeftoverTemp
            | ProblemKind::NoSamples
            | ProblemKind::BadMeta(_) => Severity::Warning,
            _ => Severity::Error,
        }
    }
}

/// A problem and the file it is in.
#[derive(Debug, Clone, PartialEq)]
pub struct Problem {
    pub path: PathBuf,
    pub kind: ProblemKind,
}

impl Problem {
    pub fn severity(&self) -> Severity {
        self.kind.severity()
    }
}

impl fmt::Display for Problem {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        let s = match self.severity() {
            Severity::Error => "error",
            Severity::Warning => "warning",
        };
        write!(f, "{s}: {}: {}", self.path.display(), self.kind)
    }
}

/// Errors of dataset operations.
#[derive(Debug, thiserror::Error)]
pub enum DatasetError {
    #[error("{}: the dataset has {} error(s):\n{}", root.display(), problems.iter().filter(|p| p.severity() == Severity::Error).count(), list(problems))]
    Invalid {
        root: PathBuf,
        problems: Vec<Problem>,
    },
    #[error("{}: {source}", path.display())]
    Io {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("{}: {message}", path.display())]
    Image { path: PathBuf, message: String },
    #[error("sample `{0}` is not in the dataset")]
    UnknownSample(String),
    #[error("{}: refusing to write an invalid label: {}", path.display(), kinds.iter().map(|k| k.to_string()).collect::<Vec<_>>().join("; "))]
    InvalidLabel {
        path: PathBuf,
        kinds: Vec<ProblemKind>,
    },
    #[error("{}: already exists", path.display())]
    Exists { path: PathBuf },
    #[error("sample id `{0}`: {1}")]
    BadSample(String, ProblemKind),
    #[error("sample `{0}` is not labelled yet, so it has no target")]
    Unlabelled(String),
}

fn list(problems: &[Problem]) -> String {
    problems
        .iter()
        .map(|p| format!("  {p}"))
        .collect::<Vec<_>>()
        .join("\n")
}

fn io_err(path: &Path) -> impl FnOnce(std::io::Error) -> DatasetError + '_ {
    move |source| DatasetError::Io {
        path: path.to_path_buf(),
        source,
    }
}

/// Whether `id` is safe as a file stem: no separators, no traversal, no hidden files.
pub fn valid_id(id: &str) -> bool {
    !id.is_empty()
        && id.len() <= 128
        && !id.starts_with('.')
        && !id.starts_with('-')
        && id
            .chars()
            .all(|c| c.is_ascii_alphanumeric() || matches!(c, '.' | '_' | '-'))
}

/// One sample of an opened dataset.
#[derive(Debug, Clone, PartialEq)]
pub struct Sample {
    pub id: String,
    pub split: String,
    pub label: Label,
}

/// A training example built from a sample by [`Dataset::example`].
#[derive(Debug, Clone, PartialEq)]
pub struct Example {
    pub id: String,
    /// The 8-bit map after augmentation.
    pub map: GrayImage,
    /// Its boxes after augmentation, left to right.
    pub boxes: Vec<NavBox>,
    /// The regression target.
    pub target: Target,
    /// The counting head's class: the number of boxes.
    pub count: usize,
    /// What was applied.
    pub augmentation: Augmentation,
}

/// How much `check` reads.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum CheckLevel {
    /// Manifest and labels, and that every map exists; no image or metadata is read: what a
    /// labelling server needs to start on a large dataset (it serves the images as they are).
    Labels,
    /// Manifest, labels and image headers (size, pixel format): fast, what `open` does.
    Headers,
    /// Also decodes every image completely, which finds truncated or corrupt files.
    Full,
}

/// What `check` found.
#[derive(Debug, Clone, Default)]
pub struct Report {
    /// Sorted by file, then by message.
    pub problems: Vec<Problem>,
    /// Samples listed in the manifest.
    pub samples: usize,
}

impl Report {
    pub fn errors(&self) -> usize {
        self.problems
            .iter()
            .filter(|p| p.severity() == Severity::Error)
            .count()
    }

    pub fn warnings(&self) -> usize {
        self.problems.len() - self.errors()
    }
}

fn json_problem(e: &serde_json::Error) -> ProblemKind {
    // serde_json appends " at line L column C" to its message; keep the message clean.
    let message = e.to_string();
    let message = message
        .rsplit_once(" at line ")
        .map_or(message.as_str(), |(m, _)| m)
        .to_string();
    ProblemKind::Json {
        line: e.line(),
        column: e.column(),
        message,
    }
}

/// Checks an image file: exists, decodes (headers or fully), has `size` and the pixel format.
fn check_image(
    path: &Path,
    size: FrameSize,
    sixteen: bool,
    level: CheckLevel,
) -> Option<ProblemKind> {
    let expected = if sixteen {
        "16-bit greyscale"
    } else {
        "8-bit greyscale"
    };
    let reader = match ImageReader::open(path).and_then(|r| r.with_guessed_format()) {
        Ok(r) => r,
        Err(e) => return Some(ProblemKind::Unreadable(e.to_string())),
    };
    let decoder = match reader.into_decoder() {
        Ok(d) => d,
        Err(e) => return Some(ProblemKind::CorruptImage(e.to_string())),
    };
    let (w, h) = decoder.dimensions();
    let found = FrameSize::new(w, h);
    let colour = decoder.color_type();
    let want = if sixteen {
        image::ColorType::L16
    } else {
        image::ColorType::L8
    };
    if colour != want {
        return Some(ProblemKind::WrongPixelFormat {
            expected,
            found: format!("{colour:?}"),
        });
    }
    if found != size {
        return Some(ProblemKind::WrongSize {
            expected: size,
            found,
        });
    }
    if level == CheckLevel::Full {
        let mut buf = vec![0u8; decoder.total_bytes() as usize];
        if let Err(e) = decoder.read_image(&mut buf) {
            return Some(ProblemKind::CorruptImage(e.to_string()));
        }
    }
    None
}

/// A metadata file that exists but is not a JSON object (a missing one is fine).
fn check_meta(path: &Path) -> Option<ProblemKind> {
    let bytes = match std::fs::read(path) {
        Ok(b) => b,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return None,
        Err(e) => return Some(ProblemKind::Unreadable(e.to_string())),
    };
    match serde_json::from_slice::<serde_json::Value>(&bytes) {
        Ok(serde_json::Value::Object(_)) => None,
        Ok(other) => Some(ProblemKind::BadMeta(format!("found {}", json_kind(&other)))),
        Err(e) => Some(ProblemKind::BadMeta(e.to_string())),
    }
}

fn json_kind(v: &serde_json::Value) -> &'static str {
    match v {
        serde_json::Value::Null => "null",
        serde_json::Value::Bool(_) => "a boolean",
        serde_json::Value::Number(_) => "a number",
        serde_json::Value::String(_) => "a string",
        serde_json::Value::Array(_) => "an array",
        serde_json::Value::Object(_) => "an object",
    }
}

/// Reads `labels/ID.json`; a missing file is an unlabelled map.
fn read_label(path: &Path, frame: FrameSize) -> (Label, Vec<ProblemKind>) {
    let bytes = match std::fs::read(path) {
        Ok(b) => b,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return (Label::default(), vec![]),
        Err(e) => {
            return (
                Label::default(),
                vec![ProblemKind::Unreadable(e.to_string())],
            );
        }
    };
    match serde_json::from_slice::<Label>(&bytes) {
        Ok(l) => {
            let p = l.problems(frame);
            (l, p)
        }
        Err(e) => (Label::default(), vec![json_problem(&e)]),
    }
}

/// An opened dataset: manifest and every label in memory; maps are read on demand.
#[derive(Debug, Clone)]
pub struct Dataset {
    root: PathBuf,
    pub manifest: Manifest,
    samples: Vec<Sample>,
    index: HashMap<String, usize>,
}

impl Dataset {
    /// Opens a dataset, checking the manifest, every label and every image header. Any error
    /// fails the open with the full list; warnings do not.
    pub fn open(root: impl AsRef<Path>) -> Result<Dataset, DatasetError> {
        let root = root.as_ref();
        let (ds, report) = Dataset::check(root, CheckLevel::Headers);
        match ds {
            Some(ds) if report.errors() == 0 => Ok(ds),
            _ => Err(DatasetError::Invalid {
                root: root.to_path_buf(),
                problems: report.problems,
            }),
        }
    }

    /// Checks everything and lists every problem. The dataset comes back whenever the
    /// manifest could be read, even if samples have problems (their labels then default to
    /// unlabelled), so tools can still show it.
    pub fn check(root: impl AsRef<Path>, level: CheckLevel) -> (Option<Dataset>, Report) {
        Dataset::check_with_progress(root, level, &|| {})
    }

    /// [`Dataset::check`], calling `tick` once per sample checked (from worker threads), for
    /// progress bars over large datasets.
    pub fn check_with_progress(
        root: impl AsRef<Path>,
        level: CheckLevel,
        tick: &(dyn Fn() + Sync),
    ) -> (Option<Dataset>, Report) {
        let root = root.as_ref().to_path_buf();
        let mut problems = Vec::new();
        let manifest_path = root.join(MANIFEST);
        let manifest = match std::fs::read(&manifest_path) {
            Err(e) => {
                problems.push(Problem {
                    path: manifest_path,
                    kind: ProblemKind::Unreadable(e.to_string()),
                });
                None
            }
            Ok(bytes) => match serde_json::from_slice::<Manifest>(&bytes) {
                Err(e) => {
                    problems.push(Problem {
                        path: manifest_path,
                        kind: json_problem(&e),
                    });
                    None
                }
                Ok(m) => Some(m),
            },
        };
        let Some(manifest) = manifest else {
            return (
                None,
                Report {
                    problems,
                    samples: 0,
                },
            );
        };
        let mpath = root.join(MANIFEST);
        let mut push = |path: &Path, kind| {
            problems.push(Problem {
                path: path.to_path_buf(),
                kind,
            })
        };
        if manifest.format != FORMAT {
            push(&mpath, ProblemKind::WrongFormat(manifest.format.clone()));
        }
        if manifest.version != FORMAT_VERSION {
            push(&mpath, ProblemKind::WrongVersion(manifest.version));
        }
        let size = manifest.map_size;
        if size.width == 0 || size.height == 0 {
            push(&mpath, ProblemKind::BadMapSize(size));
        }
        // Ids: valid, unique across splits.
        let mut seen: HashMap<&str, &str> = HashMap::new();
        let mut ids: Vec<(String, String)> = Vec::new();
        for (split, list) in &manifest.splits {
            if split.is_empty()
                || !split
                    .chars()
                    .all(|c| c.is_ascii_alphanumeric() || c == '_' || c == '-')
            {
                push(&mpath, ProblemKind::BadSplit(split.clone()));
            }
            for id in list {
                if !valid_id(id) {
                    push(&mpath, ProblemKind::BadId(id.clone()));
                    continue;
                }
                if let Some(first) = seen.insert(id, split) {
                    push(
                        &mpath,
                        ProblemKind::DuplicateId {
                            id: id.clone(),
                            first: first.to_string(),
                            second: split.clone(),
                        },
                    );
                    continue;
                }
                ids.push((id.clone(), split.clone()));
            }
        }
        if ids.is_empty() {
            push(&mpath, ProblemKind::NoSamples);
        }
        let usable_size = size.width > 0 && size.height > 0;
        // Per sample, in parallel: label, map, raw.
        let per_sample: Vec<(Sample, Vec<Problem>)> = ids
            .par_iter()
            .map(|(id, split)| {
                let mut ps = Vec::new();
                let lpath = root.join("labels").join(format!("{id}.json"));
                let (label, lp) = read_label(&lpath, size);
                ps.extend(lp.into_iter().map(|kind| Problem {
                    path: lpath.clone(),
                    kind,
                }));
                let map = root.join("maps").join(format!("{id}.png"));
                if !map.exists() {
                    ps.push(Problem {
                        path: map,
                        kind: ProblemKind::MissingMap(id.clone()),
                    });
                } else if usable_size
                    && level != CheckLevel::Labels
                    && let Some(kind) = check_image(&map, size, false, level)
                {
                    ps.push(Problem { path: map, kind });
                }
                let mpath = root.join("meta").join(format!("{id}.json"));
                if level != CheckLevel::Labels
                    && let Some(kind) = check_meta(&mpath)
                {
                    ps.push(Problem { path: mpath, kind });
                }
                if manifest.raw_disparity {
                    let raw = root.join("raw").join(format!("{id}.png"));
                    if !raw.exists() {
                        ps.push(Problem {
                            path: raw,
                            kind: ProblemKind::MissingRaw(id.clone()),
                        });
                    } else if usable_size
                        && level != CheckLevel::Labels
                        && let Some(kind) = check_image(&raw, size, true, level)
                    {
                        ps.push(Problem { path: raw, kind });
                    }
                }
                tick();
                (
                    Sample {
                        id: id.clone(),
                        split: split.clone(),
                        label,
                    },
                    ps,
                )
            })
            .collect();
        let mut samples = Vec::with_capacity(per_sample.len());
        for (s, ps) in per_sample {
            samples.push(s);
            problems.extend(ps);
        }
        // Files nobody lists: maybe a mistake, maybe a lost write.
        let listed: HashSet<&str> = samples.iter().map(|s| s.id.as_str()).collect();
        for (dir, ext) in [
            ("maps", "png"),
            ("labels", "json"),
            ("raw", "png"),
            ("meta", "json"),
        ] {
            let Ok(entries) = std::fs::read_dir(root.join(dir)) else {
                continue;
            };
            for e in entries.flatten() {
                let p = e.path();
                let name = e.file_name().to_string_lossy().into_owned();
                if name.starts_with('.') && name.contains(".tmp.") {
                    problems.push(Problem {
                        path: p,
                        kind: ProblemKind::LeftoverTemp,
                    });
                } else if let Some(stem) = name.strip_suffix(&format!(".{ext}"))
                    && !listed.contains(stem)
                {
                    problems.push(Problem {
                        path: p,
                        kind: ProblemKind::Unlisted,
                    });
                }
            }
        }
        problems.sort_by(|a, b| {
            (a.path.as_path(), a.severity(), a.kind.to_string()).cmp(&(
                b.path.as_path(),
                b.severity(),
                b.kind.to_string(),
            ))
        });
        let index = samples
            .iter()
            .enumerate()
            .map(|(i, s)| (s.id.clone(), i))
            .collect();
        let n = samples.len();
        (
            Some(Dataset {
                root,
                manifest,
                samples,
                index,
            }),
            Report {
                problems,
                samples: n,
            },
        )
    }

    pub fn root(&self) -> &Path {
        &self.root
    }

    pub fn size(&self) -> FrameSize {
        self.manifest.map_size
    }

    /// Samples in manifest order (splits by name, ids in listed order).
    pub fn samples(&self) -> &[Sample] {
        &self.samples
    }

    pub fn sample(&self, id: &str) -> Option<&Sample> {
        self.index.get(id).map(|&i| &self.samples[i])
    }

    /// Split names, sorted.
    pub fn split_names(&self) -> Vec<&str> {
        self.manifest.splits.keys().map(|s| s.as_str()).collect()
    }

    /// The labelled or verified samples of `split` (all splits for `None`), in manifest order:
    /// what training and evaluation read.
    pub fn answered(&self, split: Option<&str>) -> Vec<&Sample> {
        self.samples
            .iter()
            .filter(|s| s.label.state.has_answer() && split.is_none_or(|sp| s.split == sp))
            .collect()
    }

    /// One training example: the map with `aug` applied, its boxes (left to right), the
    /// 12-number target (§4.2) and the count class (§6.1).
    pub fn example(
        &self,
        id: &str,
        target: &TargetConfig,
        aug: &Augmentation,
    ) -> Result<Example, DatasetError> {
        let sample = self
            .sample(id)
            .ok_or_else(|| DatasetError::UnknownSample(id.to_string()))?;
        if !sample.label.state.has_answer() {
            return Err(DatasetError::Unlabelled(id.to_string()));
        }
        let map = self.load_map(id)?;
        let (map, boxes) = aug.apply(&map, &sample.label.boxes);
        let t =
            encode(&boxes, self.size(), target.units).map_err(|e| DatasetError::InvalidLabel {
                path: self.label_path(id),
                kinds: vec![ProblemKind::BadBox { index: 0, error: e }],
            })?;
        Ok(Example {
            id: id.to_string(),
            count: boxes.len(),
            map,
            boxes,
            target: t,
            augmentation: *aug,
        })
    }

    pub fn map_path(&self, id: &str) -> PathBuf {
        self.root.join("maps").join(format!("{id}.png"))
    }

    pub fn raw_path(&self, id: &str) -> PathBuf {
        self.root.join("raw").join(format!("{id}.png"))
    }

    pub fn meta_path(&self, id: &str) -> PathBuf {
        self.root.join("meta").join(format!("{id}.json"))
    }

    /// The sample's metadata (`meta/ID.json`), if it has any.
    pub fn load_meta(&self, id: &str) -> Result<Option<serde_json::Value>, DatasetError> {
        let path = self.meta_path(id);
        let bytes = match std::fs::read(&path) {
            Ok(b) => b,
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(None),
            Err(e) => return Err(io_err(&path)(e)),
        };
        serde_json::from_slice(&bytes)
            .map(Some)
            .map_err(|e| DatasetError::BadSample(id.into(), ProblemKind::BadMeta(e.to_string())))
    }

    pub fn label_path(&self, id: &str) -> PathBuf {
        self.root.join("labels").join(format!("{id}.json"))
    }

    fn known(&self, id: &str) -> Result<(), DatasetError> {
        if self.index.contains_key(id) {
            Ok(())
        } else {
            Err(DatasetError::UnknownSample(id.to_string()))
        }
    }

    /// Reads one 8-bit map, checking its size.
    pub fn load_map(&self, id: &str) -> Result<GrayImage, DatasetError> {
        self.known(id)?;
        let path = self.map_path(id);
        let img = image::open(&path).map_err(|e| DatasetError::Image {
            path: path.clone(),
            message: e.to_string(),
        })?;
        let image::DynamicImage::ImageLuma8(g) = img else {
            return Err(DatasetError::Image {
                path,
                message: format!("image is {:?}, expected 8-bit greyscale", img.color()),
            });
        };
        let found = FrameSize::new(g.width(), g.height());
        if found != self.size() {
            return Err(DatasetError::Image {
                path,
                message: format!("image is {found}, the manifest says {}", self.size()),
            });
        }
        Ok(g)
    }

    /// Reads one raw 16-bit disparity map.
    pub fn load_raw(&self, id: &str) -> Result<DisparityMap, DatasetError> {
        self.known(id)?;
        let path = self.raw_path(id);
        let img = image::open(&path).map_err(|e| DatasetError::Image {
            path: path.clone(),
            message: e.to_string(),
        })?;
        let image::DynamicImage::ImageLuma16(g) = img else {
            return Err(DatasetError::Image {
                path,
                message: format!("image is {:?}, expected 16-bit greyscale", img.color()),
            });
        };
        let found = FrameSize::new(g.width(), g.height());
        DisparityMap::from_u16(found, g.as_raw())
            .ok()
            .filter(|m| m.size == self.size())
            .ok_or_else(|| DatasetError::Image {
                path,
                message: format!("image is {found}, the manifest says {}", self.size()),
            })
    }

    /// Saves a label after validating it. Nothing is written when the file already holds
    /// exactly this label. Returns whether the file was written.
    pub fn save_label(&mut self, id: &str, label: &Label) -> Result<bool, DatasetError> {
        self.known(id)?;
        let path = self.label_path(id);
        let kinds = label.problems(self.size());
        if !kinds.is_empty() {
            return Err(DatasetError::InvalidLabel { path, kinds });
        }
        let dir = self.root.join("labels");
        std::fs::create_dir_all(&dir).map_err(io_err(&dir))?;
        let wrote = write_if_changed(&path, &label.to_bytes()).map_err(io_err(&path))?;
        let i = self.index[id];
        self.samples[i].label = label.clone();
        Ok(wrote)
    }
}

/// Encodes an 8-bit map as PNG bytes.
pub fn png_bytes_u8(map: &GrayImage) -> Vec<u8> {
    let mut buf = Vec::new();
    map.write_to(&mut Cursor::new(&mut buf), image::ImageFormat::Png)
        .expect("PNG encoding to memory cannot fail");
    buf
}

/// Encodes a disparity map as 16-bit PNG bytes (see [`DisparityMap::to_u16`]).
pub fn png_bytes_raw(map: &DisparityMap) -> Vec<u8> {
    let img: image::ImageBuffer<image::Luma<u16>, Vec<u16>> =
        image::ImageBuffer::from_raw(map.size.width, map.size.height, map.to_u16())
            .expect("DisparityMap has width*height values");
    let mut buf = Vec::new();
    img.write_to(&mut Cursor::new(&mut buf), image::ImageFormat::Png)
        .expect("PNG encoding to memory cannot fail");
    buf
}

/// Creates a new dataset folder sample by sample; the manifest is written last, so a
/// half-written dataset is recognisably incomplete.
pub struct DatasetWriter {
    root: PathBuf,
    manifest: Manifest,
    ids: HashSet<String>,
}

impl DatasetWriter {
    /// Starts a dataset in `root`, which must not hold a manifest yet.
    pub fn create(
        root: impl AsRef<Path>,
        name: &str,
        map_size: FrameSize,
        raw_disparity: bool,
        provenance: Provenance,
    ) -> Result<Self, DatasetError> {
        let root = root.as_ref().to_path_buf();
        let mpath = root.join(MANIFEST);
        if mpath.exists() {
            return Err(DatasetError::Exists { path: mpath });
        }
        for d in ["maps", "labels"]
            .iter()
            .chain(raw_disparity.then_some(&"raw"))
        {
            let p = root.join(d);
            std::fs::create_dir_all(&p).map_err(io_err(&p))?;
        }
        Ok(Self {
            root,
            manifest: Manifest {
                format: FORMAT.to_string(),
                version: FORMAT_VERSION,
                name: name.to_string(),
                map_size,
                raw_disparity,
                provenance,
                splits: BTreeMap::new(),
            },
            ids: HashSet::new(),
        })
    }

    /// Adds one sample. The label is validated; the map must have the dataset's size.
    pub fn add(
        &mut self,
        id: &str,
        split: &str,
        map: &GrayImage,
        raw: Option<&DisparityMap>,
        label: &Label,
    ) -> Result<(), DatasetError> {
        self.check_new(id, split)?;
        self.write_sample(id, map, raw, label)?;
        self.register(id, split)
    }

    fn check_new(&self, id: &str, split: &str) -> Result<(), DatasetError> {
        if !valid_id(id) {
            return Err(DatasetError::BadSample(
                id.into(),
                ProblemKind::BadId(id.into()),
            ));
        }
        if self.ids.contains(id) {
            return Err(DatasetError::BadSample(
                id.into(),
                ProblemKind::DuplicateId {
                    id: id.into(),
                    first: "this dataset".into(),
                    second: split.into(),
                },
            ));
        }
        Ok(())
    }

    /// Writes one sample's files (map, raw disparity, label) without listing it: safe to
    /// call from many threads at once; [`DatasetWriter::register`] lists it afterwards, so
    /// the manifest's order does not depend on which thread finished first.
    pub fn write_sample(
        &self,
        id: &str,
        map: &GrayImage,
        raw: Option<&DisparityMap>,
        label: &Label,
    ) -> Result<(), DatasetError> {
        if !valid_id(id) {
            return Err(DatasetError::BadSample(
                id.into(),
                ProblemKind::BadId(id.into()),
            ));
        }
        let size = self.manifest.map_size;
        let found = FrameSize::new(map.width(), map.height());
        if found != size {
            return Err(DatasetError::BadSample(
                id.into(),
                ProblemKind::WrongSize {
                    expected: size,
                    found,
                },
            ));
        }
        let lpath = self.root.join("labels").join(format!("{id}.json"));
        let kinds = label.problems(size);
        if !kinds.is_empty() {
            return Err(DatasetError::InvalidLabel { path: lpath, kinds });
        }
        match (self.manifest.raw_disparity, raw) {
            (true, Some(r)) if r.size != size => {
                return Err(DatasetError::BadSample(
                    id.into(),
                    ProblemKind::WrongSize {
                        expected: size,
                        found: r.size,
                    },
                ));
            }
            (true, None) => {
                return Err(DatasetError::BadSample(
                    id.into(),
                    ProblemKind::MissingRaw(id.into()),
                ));
            }
            _ => {}
        }
        let mpath = self.root.join("maps").join(format!("{id}.png"));
        write_atomic(&mpath, &png_bytes_u8(map)).map_err(io_err(&mpath))?;
        if let (true, Some(r)) = (self.manifest.raw_disparity, raw) {
            let rpath = self.root.join("raw").join(format!("{id}.png"));
            write_atomic(&rpath, &png_bytes_raw(r)).map_err(io_err(&rpath))?;
        }
        if label.state.has_answer() || label.flagged || !label.note.is_empty() {
            write_if_changed(&lpath, &label.to_bytes()).map_err(io_err(&lpath))?;
        }
        Ok(())
    }

    /// Writes `meta/ID.json` (pretty JSON, a newline), atomically; the value must be an
    /// object.
    pub fn write_meta(&self, id: &str, meta: &serde_json::Value) -> Result<(), DatasetError> {
        if !valid_id(id) {
            return Err(DatasetError::BadSample(
                id.into(),
                ProblemKind::BadId(id.into()),
            ));
        }
        if !meta.is_object() {
            return Err(DatasetError::BadSample(
                id.into(),
                ProblemKind::BadMeta(format!("found {}", json_kind(meta))),
            ));
        }
        let dir = self.root.join("meta");
        std::fs::create_dir_all(&dir).map_err(io_err(&dir))?;
        let path = dir.join(format!("{id}.json"));
        let mut bytes = serde_json::to_vec_pretty(meta).expect("JSON values always serialise");
        bytes.push(b'\n');
        write_atomic(&path, &bytes).map_err(io_err(&path))
    }

    /// Lists a sample whose files are written (by [`DatasetWriter::write_sample`], or by an
    /// earlier, interrupted run) in `split`.
    pub fn register(&mut self, id: &str, split: &str) -> Result<(), DatasetError> {
        self.check_new(id, split)?;
        let map = self.root.join("maps").join(format!("{id}.png"));
        if !map.exists() {
            return Err(DatasetError::BadSample(
                id.into(),
                ProblemKind::MissingMap(id.into()),
            ));
        }
        self.ids.insert(id.to_string());
        self.manifest
            .splits
            .entry(split.to_string())
            .or_default()
            .push(id.to_string());
        Ok(())
    }

    /// The folder being written.
    pub fn root(&self) -> &Path {
        &self.root
    }

    /// Writes the manifest and opens the finished dataset.
    pub fn finish(self) -> Result<Dataset, DatasetError> {
        let mpath = self.root.join(MANIFEST);
        write_manifest(&mpath, &self.manifest)?;
        Dataset::open(&self.root)
    }
}

/// Writes a manifest atomically (pretty JSON, trailing newline).
pub fn write_manifest(path: &Path, manifest: &Manifest) -> Result<(), DatasetError> {
    let mut bytes = serde_json::to_vec_pretty(manifest).expect("manifests always serialise");
    bytes.push(b'\n');
    write_atomic(path, &bytes).map_err(io_err(path))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn examples_carry_augmented_targets() {
        let dir = tempfile::tempdir().unwrap();
        let size = FrameSize::new(100, 50);
        let mut w = DatasetWriter::create(dir.path(), "t", size, false, Provenance::source("test"))
            .unwrap();
        let map = GrayImage::from_fn(100, 50, |x, _| image::Luma([x as u8]));
        let a = NavBox {
            x0: 0.0,
            y0: 0.0,
            x1: 20.0,
            y1: 10.0,
        };
        let b = NavBox {
            x0: 50.0,
            y0: 5.0,
            x1: 90.0,
            y1: 45.0,
        };
        w.add("a", "train", &map, None, &Label::labelled(vec![b, a]))
            .unwrap();
        w.add("u", "val", &map, None, &Label::default()).unwrap();
        let ds = w.finish().unwrap();
        let cfg = TargetConfig::default();
        let plain = ds.example("a", &cfg, &Augmentation::default()).unwrap();
        assert_eq!(
            plain.target,
            [0., 0., 20., 10., 50., 5., 90., 45., 0., 0., 0., 0.]
        );
        assert_eq!(plain.count, 2);
        let m = ds
            .example(
                "a",
                &cfg,
                &Augmentation {
                    mirror: true,
                    sigma: None,
                },
            )
            .unwrap();
        // Mirrored by hand in a 100 px map: b -> (10, 5, 50, 45), a -> (80, 0, 100, 10); b first.
        assert_eq!(
            m.target,
            [10., 5., 50., 45., 80., 0., 100., 10., 0., 0., 0., 0.]
        );
        assert_eq!(m.map.get_pixel(0, 0).0[0], 99);
        assert!(matches!(
            ds.example("u", &cfg, &Augmentation::default()),
            Err(DatasetError::Unlabelled(_))
        ));
        assert_eq!(ds.answered(None).len(), 1);
        assert_eq!(ds.answered(Some("val")).len(), 0);
        assert_eq!(ds.split_names(), vec!["train", "val"]);
    }

    #[test]
    fn ids_that_are_safe_file_names() {
        for ok in ["000001", "run3_frame-12.5", "A"] {
            assert!(valid_id(ok), "{ok}");
        }
        for bad in [
            "",
            "../x",
            "a/b",
            ".hidden",
            "-x",
            "a b",
            "é",
            &"x".repeat(129),
        ] {
            assert!(!valid_id(bad), "{bad}");
        }
    }

    #[test]
    fn label_file_form() {
        let l = Label::labelled(vec![NavBox {
            x0: 300.0,
            y0: 10.0,
            x1: 400.0,
            y1: 90.5,
        }]);
        let text = String::from_utf8(l.to_bytes()).unwrap();
        assert_eq!(
            text,
            "{\n  \"state\": \"labelled\",\n  \"boxes\": [\n    {\n      \"x0\": 300.0,\n      \"y0\": 10.0,\n      \"x1\": 400.0,\n      \"y1\": 90.5\n    }\n  ]\n}\n"
        );
        let back: Label = serde_json::from_str(&text).unwrap();
        assert_eq!(back, l);
    }

    #[test]
    fn label_problems() {
        let f = FrameSize::PAPER;
        let a = NavBox {
            x0: 0.0,
            y0: 0.0,
            x1: 10.0,
            y1: 10.0,
        };
        let far = NavBox {
            x0: 600.0,
            y0: 0.0,
            x1: 700.0,
            y1: 10.0,
        };
        let l = Label {
            state: LabelState::Unlabelled,
            boxes: vec![far, a, a, a],
            ..Label::default()
        };
        let p = l.problems(f);
        assert!(p.contains(&ProblemKind::TooManyBoxes(4)));
        assert!(p.iter().any(|k| matches!(
            k,
            ProblemKind::BadBox {
                index: 0,
                error: BoxError::OutsideFrame { .. }
            }
        )));
        assert!(p.contains(&ProblemKind::Unsorted { slot: 1 }));
        assert!(p.contains(&ProblemKind::UnlabelledWithBoxes(4)));
        assert!(Label::labelled(vec![]).problems(f).is_empty());
    }
}
