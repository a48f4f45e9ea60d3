//! COCO detection JSON: one file, images + annotations + categories.

use super::{CATEGORY, ConvertError, ImportProblem, Imported, corners, io_err, make_box, stem};
use crate::atomic::write_atomic;
use crate::boxes::FrameSize;
use crate::dataset::{Dataset, Label, LabelState};
use serde::{Deserialize, Serialize};
use std::collections::HashMap;
use std::path::{Path, PathBuf};

/// File name of the export.
pub const FILE: &str = "annotations.json";

#[derive(Serialize, Deserialize)]
struct Coco {
    #[serde(default, skip_serializing_if = "Option::is_none")]
    info: Option<serde_json::Value>,
    images: Vec<Image>,
    #[serde(default)]
    annotations: Vec<Annotation>,
    #[serde(default)]
    categories: Vec<Category>,
}

#[derive(Serialize, Deserialize)]
struct Image {
    id: u64,
    file_name: String,
    width: u32,
    height: u32,
    /// deepfly's extra field; other tools ignore it.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    deepfly_state: Option<LabelState>,
}

#[derive(Serialize, Deserialize)]
struct Annotation {
    id: u64,
    image_id: u64,
    category_id: u64,
    bbox: Vec<f64>,
    #[serde(default)]
    area: f64,
    #[serde(default)]
    iscrowd: u8,
}

#[derive(Serialize, Deserialize)]
struct Category {
    id: u64,
    name: String,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    supercategory: Option<String>,
}

pub(super) fn export(
    ds: &Dataset,
    items: &[(&str, &Label)],
    out: &Path,
) -> Result<Vec<PathBuf>, ConvertError> {
    let size = ds.size();
    let mut images = Vec::new();
    let mut annotations = Vec::new();
    for (i, (id, label)) in items.iter().enumerate() {
        let image_id = i as u64 + 1;
        images.push(Image {
            id: image_id,
            file_name: format!("{id}.png"),
            width: size.width,
            height: size.height,
            deepfly_state: Some(label.state),
        });
        for b in &label.boxes {
            let [x0, y0, x1, y1] = corners(b);
            let (w, h) = (x1 - x0, y1 - y0);
            annotations.push(Annotation {
                id: annotations.len() as u64 + 1,
                image_id,
                category_id: 1,
                bbox: vec![x0, y0, w, h],
                area: w * h,
                iscrowd: 0,
            });
        }
    }
    let coco = Coco {
        info: Some(serde_json::json!({
            "description": format!("deepfly dataset {}", ds.manifest.name),
            "version": "1",
        })),
        images,
        annotations,
        categories: vec![Category {
            id: 1,
            name: CATEGORY.into(),
            supercategory: Some("space".into()),
        }],
    };
    let path = out.join(FILE);
    let mut bytes = serde_json::to_vec_pretty(&coco).expect("serialisable");
    bytes.push(b'\n');
    write_atomic(&path, &bytes).map_err(io_err(&path))?;
    Ok(vec![path])
}

pub(super) fn read(
    input: &Path,
    size: FrameSize,
    problems: &mut Vec<ImportProblem>,
) -> Result<Vec<Imported>, ConvertError> {
    let path = if input.is_dir() {
        input.join(FILE)
    } else {
        input.to_path_buf()
    };
    let text = std::fs::read(&path).map_err(io_err(&path))?;
    let mut problem = |message: String| {
        problems.push(ImportProblem {
            path: path.clone(),
            message,
        })
    };
    let coco: Coco = match serde_json::from_slice(&text) {
        Ok(c) => c,
        Err(e) => {
            problem(format!("not COCO JSON: {e}"));
            return Ok(vec![]);
        }
    };
    // The navigable category: by name, or the only category there is.
    let category = coco
        .categories
        .iter()
        .find(|c| c.name == CATEGORY)
        .or(if coco.categories.len() == 1 {
            coco.categories.first()
        } else {
            None
        })
        .map(|c| c.id);
    if category.is_none() && !coco.annotations.is_empty() {
        problem(format!(
            "no category named `{CATEGORY}` (and not exactly one category)"
        ));
    }
    let mut by_image: HashMap<u64, usize> = HashMap::new();
    let mut items = Vec::new();
    for img in &coco.images {
        let found = FrameSize::new(img.width, img.height);
        if found != size {
            problem(format!(
                "image {} `{}` is {found}, the dataset's maps are {size}",
                img.id, img.file_name
            ));
        }
        if by_image.insert(img.id, items.len()).is_some() {
            problem(format!("image id {} appears twice", img.id));
        }
        items.push(Imported {
            id: stem(&img.file_name),
            boxes: vec![],
            state: img
                .deepfly_state
                .filter(|s| s.has_answer())
                .unwrap_or(LabelState::Labelled),
        });
    }
    for a in &coco.annotations {
        if Some(a.category_id) != category {
            problem(format!(
                "annotation {}: category {} is not `{CATEGORY}`",
                a.id, a.category_id
            ));
            continue;
        }
        let Some(&i) = by_image.get(&a.image_id) else {
            problem(format!(
                "annotation {}: no image with id {}",
                a.id, a.image_id
            ));
            continue;
        };
        let [x, y, w, h] = a.bbox[..] else {
            problem(format!(
                "annotation {}: bbox must have 4 numbers, has {}",
                a.id,
                a.bbox.len()
            ));
            continue;
        };
        match make_box([x, y, x + w, y + h], size) {
            Ok(b) => items[i].boxes.push(b),
            Err(e) => problem(format!("annotation {} of `{}`: {e}", a.id, items[i].id)),
        }
    }
    Ok(items)
}
