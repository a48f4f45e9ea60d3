use deepfly_stereo::sgm::{Dims, Penalties, pass};
use std::time::Instant;
fn main() {
    let (w, h, d) = (640, 368, 64);
    let cost: Vec<u8> = (0..w * h * d).map(|i| ((i * 7919) % 63) as u8).collect();
    let guide = vec![0u8; w * h];
    let mut out = vec![0u16; cost.len()];
    for _ in 0..5 {
        let t = Instant::now();
        pass(
            &cost,
            &guide,
            Dims { w, h, d },
            Penalties {
                p1: 10,
                p2: 120,
                p2_gamma: 16,
            },
            true,
            &mut out,
        );
        println!(
            "one pass, one thread: {:.1} ms",
            t.elapsed().as_secs_f64() * 1e3
        );
    }
}
