//! Pascal VOC XML, one `ID.xml` per map, as LabelImg reads and writes it. Coordinates are the
//! VOC devkit's 1-based inclusive pixel indices: a box over columns 0..=9 (deepfly x0 = 0,
//! x1 = 10) is `xmin = 1, xmax = 10`.

use super::{
    CATEGORY, ConvertError, ImportProblem, Imported, corners, io_err, list_files, make_box, num,
    stem,
};
use crate::atomic::write_atomic;
use crate::boxes::FrameSize;
use crate::dataset::{Dataset, Label, LabelState};
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};

#[derive(Serialize, Deserialize)]
#[serde(rename = "annotation")]
struct Annotation {
    #[serde(default)]
    folder: String,
    #[serde(default)]
    filename: String,
    size: Size,
    #[serde(default)]
    segmented: u8,
    #[serde(default)]
    object: Vec<Object>,
}

#[derive(Serialize, Deserialize)]
struct Size {
    width: u32,
    height: u32,
    #[serde(default)]
    depth: u32,
}

#[derive(Serialize, Deserialize)]
struct Object {
    name: String,
    #[serde(default)]
    pose: String,
    #[serde(default)]
    truncated: u8,
    #[serde(default)]
    difficult: u8,
    bndbox: BndBox,
}

/// Numbers as text, so integers print as "13" and fractions as "12.5".
#[derive(Serialize, Deserialize)]
struct BndBox {
    xmin: String,
    ymin: String,
    xmax: String,
    ymax: String,
}

pub(super) fn export(
    ds: &Dataset,
    items: &[(&str, &Label)],
    out: &Path,
) -> Result<Vec<PathBuf>, ConvertError> {
    let size = ds.size();
    let mut files = Vec::new();
    for (id, label) in items {
        let ann = Annotation {
            folder: "maps".into(),
            filename: format!("{id}.png"),
            size: Size {
                width: size.width,
                height: size.height,
                depth: 1,
            },
            segmented: 0,
            object: label
                .boxes
                .iter()
                .map(|b| {
                    let [x0, y0, x1, y1] = corners(b);
                    Object {
                        name: CATEGORY.into(),
                        pose: "Unspecified".into(),
                        truncated: 0,
                        difficult: 0,
                        bndbox: BndBox {
                            xmin: num(x0 + 1.0),
                            ymin: num(y0 + 1.0),
                            xmax: num(x1),
                            ymax: num(y1),
                        },
                    }
                })
                .collect(),
        };
        let mut xml = String::new();
        let mut ser = quick_xml::se::Serializer::new(&mut xml);
        ser.indent(' ', 2);
        ann.serialize(ser).expect("VOC annotations serialise");
        xml.push('\n');
        let path = out.join(format!("{id}.xml"));
        write_atomic(&path, xml.as_bytes()).map_err(io_err(&path))?;
        files.push(path);
    }
    Ok(files)
}

pub(super) fn read(
    input: &Path,
    size: FrameSize,
    problems: &mut Vec<ImportProblem>,
) -> Result<Vec<Imported>, ConvertError> {
    let paths = list_files(input, "xml", "")?;
    let mut items = Vec::new();
    for path in paths {
        let text = std::fs::read_to_string(&path).map_err(io_err(&path))?;
        let mut problem = |message: String| {
            problems.push(ImportProblem {
                path: path.clone(),
                message,
            })
        };
        let ann: Annotation = match quick_xml::de::from_str(&text) {
            Ok(a) => a,
            Err(e) => {
                problem(format!("not Pascal VOC XML: {e}"));
                continue;
            }
        };
        let id = stem(&path.to_string_lossy());
        // A file that names another image is the classic lost-work bug: refuse it.
        if !ann.filename.is_empty() && stem(&ann.filename) != id {
            problem(format!(
                "<filename> is `{}` but the file is for `{id}`",
                ann.filename
            ));
            continue;
        }
        let found = FrameSize::new(ann.size.width, ann.size.height);
        if found != size {
            problem(format!("<size> is {found}, the dataset's maps are {size}"));
            continue;
        }
        let mut boxes = Vec::new();
        for (i, o) in ann.object.iter().enumerate() {
            if o.name != CATEGORY {
                problem(format!(
                    "object {}: name `{}` is not `{CATEGORY}`",
                    i + 1,
                    o.name
                ));
                continue;
            }
            let b = &o.bndbox;
            let v: Result<Vec<f64>, _> = [&b.xmin, &b.ymin, &b.xmax, &b.ymax]
                .iter()
                .map(|s| s.trim().parse::<f64>())
                .collect();
            let Ok(v) = v else {
                problem(format!(
                    "object {}: <bndbox> has a value that is not a number",
                    i + 1
                ));
                continue;
            };
            match make_box([v[0] - 1.0, v[1] - 1.0, v[2], v[3]], size) {
                Ok(b) => boxes.push(b),
                Err(e) => problem(format!("object {}: {e}", i + 1)),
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
