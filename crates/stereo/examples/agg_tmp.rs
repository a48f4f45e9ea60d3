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
    let (mut vol, mut wta, mut st) = (Vec::new(), Default::default(), None);
    let (mut f, mut b) = (vec![0u16; cost.len()], vec![0u16; cost.len()]);
    for _ in 0..3 {
        let mut a = Vec::new();
        let mut p = Vec::new();
        let mut one = Vec::new();
        let mut q = Vec::new();
        for _ in 0..10 {
            let t = Instant::now();
            band::aggregate_wta_with(&input, 0.05, &mut vol, &mut wta, &mut st);
            a.push(t.elapsed().as_secs_f64() * 1e3);
            let t = Instant::now();
            rayon::join(
                || band::pass(&input, true, &mut f),
                || band::pass(&input, false, &mut b),
            );
            p.push(t.elapsed().as_secs_f64() * 1e3);
            let t = Instant::now();
            band::winner_take_all_into(&f, &b, &off, dims, 0.05, &mut wta);
            q.push(t.elapsed().as_secs_f64() * 1e3);
            let t = Instant::now();
            band::pass(&input, true, &mut f);
            one.push(t.elapsed().as_secs_f64() * 1e3);
        }
        for v in [&mut a, &mut p, &mut q, &mut one] {
            v.sort_by(f64::total_cmp);
        }
        println!(
            "fused {:.2}  passes(2 thr) {:.2} + wta {:.2}   one pass 1 thread {:.2}",
            a[5], p[5], q[5], one[5]
        );
    }
}
