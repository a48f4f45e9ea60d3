//! Writes a picture of where a scene's disparity is wrong: `cargo run --release -p
//! deepfly-stereo --example errors SCENE_DIR OUT.png`. Grey = our disparity, red = off by more
//! than 2 px where ground truth is scored, blue = scored and within 2 px.
use deepfly_stereo::eval::Scene;
use deepfly_stereo::{Matcher, SgmConfig};
use std::path::PathBuf;

fn main() {
    let mut args = std::env::args().skip(1);
    let dir = PathBuf::from(args.next().expect("SCENE_DIR"));
    let out = PathBuf::from(args.next().expect("OUT.png"));
    let scene = Scene::load(&dir).unwrap();
    let cfg = SgmConfig {
        max_disparity: scene.disparities(),
        ..SgmConfig::default()
    };
    let o = Matcher::new(cfg)
        .unwrap()
        .run(&scene.left, &scene.right)
        .unwrap();
    let (w, h) = (scene.left.width(), scene.left.height());
    let img = image::RgbImage::from_fn(w, 2 * h, |x, y| {
        if y >= h {
            let g = scene.left.get_pixel(x, y - h).0[0];
            return image::Rgb([g, g, g]);
        }
        let p = (y * w + x) as usize;
        let d = o.disparity.data[p];
        let g = (255.0 * d / cfg.max_disparity as f32).clamp(0.0, 255.0) as u8;
        let gt = scene.gt.data[p];
        if scene.mask[p] && gt.is_finite() {
            if (d - gt).abs() > 2.0 {
                image::Rgb([255, 0, 0])
            } else {
                image::Rgb([g / 2, g / 2, 255])
            }
        } else {
            image::Rgb([g, g, g])
        }
    });
    img.save(&out).unwrap();
}
