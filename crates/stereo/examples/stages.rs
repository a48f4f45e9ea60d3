//! Times dense matching on one scene (default motorcycle_640x368) with a kept Matcher, for
//! optimisation work: `cargo run --release -p deepfly-stereo --example stages [SCENE_DIR]`.
use deepfly_stereo::eval::Scene;
use deepfly_stereo::{Matcher, SgmConfig};
use std::path::PathBuf;

fn main() {
    let dir = std::env::args()
        .nth(1)
        .map(PathBuf::from)
        .unwrap_or_else(|| {
            PathBuf::from(env!("CARGO_MANIFEST_DIR"))
                .join("../../../shared/stereo/motorcycle_640x368")
        });
    let scene = Scene::load(&dir).unwrap();
    let mut m = Matcher::new(SgmConfig::default()).unwrap();
    for i in 0..6 {
        let o = m.run(&scene.left, &scene.right).unwrap();
        println!("run {i}: {:?}", o.timings);
    }
}
