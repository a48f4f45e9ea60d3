//! YOLO txt: `labels/ID.txt` with one `class cx cy w h` line per box (fractions of the map),
//! and `classes.txt` naming the classes.

use super::{
    CATEGORY, ConvertError, ImportProblem, Imported, corners, io_err, list_files, make_box, num,
    stem,
};
use crate::atomic::write_atomic;
use crate::boxes::FrameSize;
use crate::dataset::{Label, LabelState};
use std::path::{Path, PathBuf};

pub(super) fn export(
    size: FrameSize,
    items: &[(&str, &Label)],
    out: &Path,
) -> Result<Vec<PathBuf>, ConvertError> {
    let dir = out.join("labels");
    std::fs::create_dir_all(&dir).map_err(io_err(&dir))?;
    let (w, h) = (size.width as f64, size.height as f64);
    let mut files = Vec::new();
    for (id, label) in items {
        let mut text = String::new();
        for b in &label.boxes {
            let [x0, y0, x1, y1] = corners(b);
            text.push_str(&format!(
                "0 {} {} {} {}\n",
                num((x0 + x1) / 2.0 / w),
                num((y0 + y1) / 2.0 / h),
                num((x1 - x0) / w),
                num((y1 - y0) / h)
            ));
        }
        let path = dir.join(format!("{id}.txt"));
        write_atomic(&path, text.as_bytes()).map_err(io_err(&path))?;
        files.push(path);
    }
    let classes = out.join("classes.txt");
    write_atomic(&classes, format!("{CATEGORY}\n").as_bytes()).map_err(io_err(&classes))?;
    files.push(classes);
    Ok(files)
}

pub(super) fn read(
    input: &Path,
    size: FrameSize,
    problems: &mut Vec<ImportProblem>,
) -> Result<Vec<Imported>, ConvertError> {
    let dir = if input.join("labels").is_dir() {
        input.join("labels")
    } else {
        input.to_path_buf()
    };
    // Which class index is ours: the line "navigable" of classes.txt, else class 0.
    let classes = [input.join("classes.txt"), dir.join("classes.txt")];
    let ours = classes
        .iter()
        .find_map(|p| std::fs::read_to_string(p).ok())
        .and_then(|t| t.lines().position(|l| l.trim() == CATEGORY))
        .unwrap_or(0);
    let paths = list_files(&dir, "txt", "classes.txt")?;
    let (w, h) = (size.width as f64, size.height as f64);
    let mut items = Vec::new();
    for path in paths {
        let text = std::fs::read_to_string(&path).map_err(io_err(&path))?;
        let id = stem(&path.to_string_lossy());
        let mut boxes = Vec::new();
        for (n, line) in text.lines().enumerate() {
            let line = line.trim();
            if line.is_empty() {
                continue;
            }
            let mut problem = |m: String| {
                problems.push(ImportProblem {
                    path: path.clone(),
                    message: format!("line {}: {m}", n + 1),
                })
            };
            let fields: Vec<&str> = line.split_whitespace().collect();
            if fields.len() != 5 {
                problem(format!(
                    "expected `class cx cy w h`, got {} fields",
                    fields.len()
                ));
                continue;
            }
            let Ok(class) = fields[0].parse::<usize>() else {
                problem(format!("class `{}` is not a number", fields[0]));
                continue;
            };
            if class != ours {
                problem(format!("class {class} is not `{CATEGORY}` (class {ours})"));
                continue;
            }
            let v: Result<Vec<f64>, _> = fields[1..].iter().map(|f| f.parse::<f64>()).collect();
            let Ok(v) = v else {
                problem(format!("`{line}` has a field that is not a number"));
                continue;
            };
            let (cx, cy, bw, bh) = (v[0], v[1], v[2], v[3]);
            let c = [
                (cx - bw / 2.0) * w,
                (cy - bh / 2.0) * h,
                (cx + bw / 2.0) * w,
                (cy + bh / 2.0) * h,
            ];
            match make_box(c, size) {
                Ok(b) => boxes.push(b),
                Err(e) => problem(e),
            }
        }
        items.push(Imported {
            id,
            boxes,
            state: LabelState::Labelled,
        });
    }
    Ok(items)
}
