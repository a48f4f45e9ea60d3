use deepfly_stereo::eval::Scene;
use deepfly_stereo::{Matcher, SgmConfig};
fn main() {
    let s = Scene::load(std::path::Path::new("../shared/stereo/motorcycle_640x368")).unwrap();
    let n: usize = std::env::args()
        .nth(1)
        .map(|v| v.parse().unwrap())
        .unwrap_or(30);
    let mut m = Matcher::new(SgmConfig::default()).unwrap();
    let mut v = Vec::new();
    for _ in 0..n {
        v.push(m.run(&s.left, &s.right).unwrap().timings.total_ms);
    }
    v.sort_by(f64::total_cmp);
    println!("median {:.1} ms", v[n / 2]);
}
