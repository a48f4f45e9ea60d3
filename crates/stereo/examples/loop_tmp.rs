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
        v.push(m.run(&s.left, &s.right).unwrap().timings);
    }
    let f = |g: &dyn Fn(&deepfly_stereo::Timings) -> f64| {
        let mut x: Vec<f64> = v.iter().map(g).collect();
        x.sort_by(f64::total_cmp);
        (x[0], x[n / 2])
    };
    let p = |name: &str, g: &dyn Fn(&deepfly_stereo::Timings) -> f64| {
        let (a, b) = f(g);
        print!("{name} {a:.1}/{b:.1}  ");
    };
    p("total", &|t| t.total_ms);
    p("coarse", &|t| t.coarse_ms);
    p("census", &|t| t.census_ms);
    p("cost", &|t| t.cost_ms);
    p("agg", &|t| t.aggregate_ms + t.wta_ms);
    p("lrs", &|t| t.lr_speckle_ms);
    p("fill", &|t| t.fill_ms);
    p("med", &|t| t.median_ms);
    println!();
}
