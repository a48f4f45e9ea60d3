use deepfly_stereo::eval::Scene;
use deepfly_stereo::{Matcher, SgmConfig, band, census, sgm};
use std::time::Instant;
fn main() {
    let s = Scene::load(std::path::Path::new("../shared/stereo/motorcycle_640x368")).unwrap();
    let (lc, rc) = (band::downsample2(&s.left), band::downsample2(&s.right));
    let c = Matcher::new(SgmConfig {
        max_disparity: 32,
        pyramid: false,
        ..Default::default()
    })
    .unwrap()
    .run(&lc, &rc)
    .unwrap();
    let off = band::offsets(&c.disparity.data, &lc, &s.left, 64);
    let (cl, cr) = (census::census(&s.left), census::census(&s.right));
    let mut cost = Vec::new();
    band::cost_volume_into(&cl, &cr, &off, 640, 62, &mut cost);
    let dims = sgm::Dims {
        w: 640,
        h: 368,
        d: 64,
    };
    let pen = sgm::Penalties {
        p1: 10,
        p2: 120,
        p2_gamma: 16,
    };
    let input = band::PassInput {
        cost: &cost,
        off: &off,
        guide: s.left.as_raw(),
        dims,
        pen,
    };
    let mut f = vec![0u16; cost.len()];
    let n: usize = std::env::args().nth(1).unwrap().parse().unwrap();
    let t = Instant::now();
    for _ in 0..n {
        band::pass(&input, true, &mut f);
    }
    eprintln!("{:.2} ms/pass", t.elapsed().as_secs_f64() * 1e3 / n as f64);
}
