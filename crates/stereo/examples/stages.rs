//! Times each stage alone on one thread at 640x368x64 (for optimisation work).
use deepfly_stereo::sgm::{Dims, Penalties, pass};
use std::time::Instant;
fn main() {
    let (w, h, d) = (640, 368, 64);
    let cost: Vec<u8> = (0..w * h * d).map(|i| ((i * 7919) % 63) as u8).collect();
    let mut out = vec![0u16; cost.len()];
    for _ in 0..3 {
        let t = Instant::now();
        pass(
            &cost,
            Dims { w, h, d },
            Penalties { p1: 10, p2: 120 },
            true,
            &mut out,
        );
        println!(
            "one pass, one thread: {:.1} ms",
            t.elapsed().as_secs_f64() * 1e3
        );
    }
}
