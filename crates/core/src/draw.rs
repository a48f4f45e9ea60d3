//! Pictures of maps with their boxes: slot colours and numbers, the waypoint, contact sheets.
//! One look for every tool (dftrain previews, dfinfer's recorded overlays, dfannotate's
//! thumbnails), so slot 0 is the same red everywhere.

use crate::boxes::{FrameSize, NavBox};
use crate::dataset::{Label, LabelState};
use crate::waypoint::{Waypoint, choose_waypoint};
use font8x8::UnicodeFonts;
use image::{GrayImage, Rgb, RgbImage, imageops};
use imageproc::drawing::{draw_filled_rect_mut, draw_hollow_circle_mut, draw_hollow_rect_mut};
use imageproc::rect::Rect;

/// Slot colours, left to right: 0 red, 1 green, 2 blue.
pub const SLOT_COLOURS: [Rgb<u8>; 3] =
    [Rgb([230, 40, 40]), Rgb([40, 200, 60]), Rgb([60, 120, 255])];

/// Draws `text` with the 8x8 public-domain font, each font pixel `scale` pixels wide.
pub fn draw_text(img: &mut RgbImage, x: i32, y: i32, scale: u32, colour: Rgb<u8>, text: &str) {
    let mut cx = x;
    for ch in text.chars() {
        let glyph = font8x8::BASIC_FONTS
            .get(ch)
            .or_else(|| font8x8::BASIC_FONTS.get('?'))
            .unwrap_or([0; 8]);
        for (row, bits) in glyph.iter().enumerate() {
            for col in 0..8 {
                if bits >> col & 1 == 1 {
                    let (px, py) = (cx + (col * scale) as i32, y + (row as u32 * scale) as i32);
                    draw_filled_rect_mut(img, Rect::at(px, py).of_size(scale, scale), colour);
                }
            }
        }
        cx += (8 * scale) as i32;
    }
}

/// Width in pixels of `text` drawn at `scale`.
pub fn text_width(text: &str, scale: u32) -> u32 {
    text.chars().count() as u32 * 8 * scale
}

/// One map as RGB with its boxes (slot colours, 2 px), slot numbers and the waypoint circle,
/// scaled by `scale`.
pub fn overlay(map: &GrayImage, boxes: &[NavBox], frame: FrameSize, scale: f32) -> RgbImage {
    let mut rgb = overlay_boxes(map, boxes, scale);
    if let Waypoint::Target { pixel, .. } = choose_waypoint(boxes, frame) {
        waypoint_marker(&mut rgb, pixel, scale);
    }
    rgb
}

/// A strip along the bottom edge with one line of text: what a vehicle did with the map.
pub fn caption(img: &mut RgbImage, text: &str, colour: Rgb<u8>) {
    let h = 20.min(img.height());
    let y = (img.height() - h) as i32;
    draw_filled_rect_mut(img, Rect::at(0, y).of_size(img.width(), h), Rgb([0, 0, 0]));
    draw_text(img, 4, y + 2, 2, colour, text);
}

/// [`overlay`] without the waypoint (for a map whose boxes are not flown to).
pub fn overlay_boxes(map: &GrayImage, boxes: &[NavBox], scale: f32) -> RgbImage {
    let (w, h) = (
        ((map.width() as f32) * scale).round() as u32,
        ((map.height() as f32) * scale).round() as u32,
    );
    let small = crate::model::resize_triangle(map, w.max(1), h.max(1));
    let mut rgb = RgbImage::from_fn(small.width(), small.height(), |x, y| {
        let g = small.get_pixel(x, y).0[0];
        Rgb([g, g, g])
    });
    for (slot, b) in boxes.iter().enumerate() {
        let c = SLOT_COLOURS[slot % SLOT_COLOURS.len()];
        let (x0, y0) = ((b.x0 * scale).round() as i32, (b.y0 * scale).round() as i32);
        let (bw, bh) = (
            ((b.width() * scale).round() as u32).max(1),
            ((b.height() * scale).round() as u32).max(1),
        );
        draw_hollow_rect_mut(&mut rgb, Rect::at(x0, y0).of_size(bw, bh), c);
        if bw > 2 && bh > 2 {
            draw_hollow_rect_mut(
                &mut rgb,
                Rect::at(x0 + 1, y0 + 1).of_size(bw - 2, bh - 2),
                c,
            );
        }
        let label = format!("{slot}");
        draw_filled_rect_mut(
            &mut rgb,
            Rect::at(x0, y0).of_size(text_width(&label, 2) + 4, 20),
            c,
        );
        draw_text(&mut rgb, x0 + 2, y0 + 2, 2, Rgb([255, 255, 255]), &label);
    }
    rgb
}

/// The waypoint circle (amber, 3 px) at map point `pixel`, for an image scaled by `scale`.
pub fn waypoint_marker(rgb: &mut RgbImage, pixel: (f32, f32), scale: f32) {
    let (px, py) = (
        (pixel.0 * scale).round() as i32,
        (pixel.1 * scale).round() as i32,
    );
    for r in [6, 7, 8] {
        draw_hollow_circle_mut(rgb, (px, py), r, Rgb([255, 200, 0]));
    }
}

/// A contact sheet of `(id, map, label)` tiles, `cols` per row, each map scaled by `scale`
/// with a caption strip: id, state, box count.
pub fn contact_sheet(
    items: &[(String, GrayImage, Label)],
    frame: FrameSize,
    cols: u32,
    scale: f32,
) -> RgbImage {
    let tw = ((frame.width as f32) * scale).round() as u32;
    let th = ((frame.height as f32) * scale).round() as u32;
    let caption = 14;
    let pad = 4;
    let cols = cols.max(1);
    let rows = (items.len() as u32).div_ceil(cols).max(1);
    let mut sheet = RgbImage::from_pixel(
        cols * (tw + pad) + pad,
        rows * (th + caption + pad) + pad,
        Rgb([32, 32, 40]),
    );
    for (i, (id, map, label)) in items.iter().enumerate() {
        let (c, r) = (i as u32 % cols, i as u32 / cols);
        let (x, y) = (pad + c * (tw + pad), pad + r * (th + caption + pad));
        let tile = overlay(map, &label.boxes, frame, scale);
        imageops::overlay(&mut sheet, &tile, x as i64, y as i64);
        let state = match label.state {
            LabelState::Unlabelled => "unlabelled".to_string(),
            LabelState::Labelled | LabelState::Verified if label.boxes.is_empty() => {
                format!("{}: no space", label.state.as_str())
            }
            s => format!("{}: {}", s.as_str(), label.boxes.len()),
        };
        let colour = if label.state == LabelState::Unlabelled {
            Rgb([150, 150, 150])
        } else {
            Rgb([235, 235, 235])
        };
        draw_text(
            &mut sheet,
            x as i32,
            (y + th + 3) as i32,
            1,
            colour,
            &format!("{id} {state}"),
        );
    }
    sheet
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn overlay_draws_boxes_in_slot_colours_and_the_waypoint() {
        let frame = FrameSize::new(200, 100);
        let map = GrayImage::new(200, 100);
        let small = NavBox {
            x0: 10.0,
            y0: 10.0,
            x1: 40.0,
            y1: 40.0,
        };
        let big = NavBox {
            x0: 100.0,
            y0: 20.0,
            x1: 180.0,
            y1: 80.0,
        };
        let img = overlay(&map, &[small, big], frame, 1.0);
        // Left edges of the two boxes, below their number tags (20 px tall).
        assert_eq!(*img.get_pixel(10, 30), SLOT_COLOURS[0]);
        assert_eq!(*img.get_pixel(101, 60), SLOT_COLOURS[1]);
        // Waypoint: centre of the bigger box (140, 50), a ring of radius 6-8.
        assert_eq!(*img.get_pixel(147, 50), Rgb([255, 200, 0]));
        assert_eq!(*img.get_pixel(140, 50), Rgb([0, 0, 0]));
        // Inside a box, away from edges, the map shows through.
        assert_eq!(*img.get_pixel(25, 32), Rgb([0, 0, 0]));
    }

    #[test]
    fn text_uses_the_font_bitmap() {
        // font8x8's '1' row 0 is 0x0C: columns 2 and 3 lit.
        let mut img = RgbImage::new(8, 8);
        draw_text(&mut img, 0, 0, 1, Rgb([255, 255, 255]), "1");
        let row0: Vec<bool> = (0..8).map(|x| img.get_pixel(x, 0).0[0] == 255).collect();
        assert_eq!(
            row0,
            vec![false, false, true, true, false, false, false, false]
        );
    }
}
