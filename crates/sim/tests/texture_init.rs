//! The texture tiles are made on first use, and renders ask for them from rayon's pool. A
//! first use from another thread while a render runs must not deadlock: with the tiles made
//! by rayon inside the one-time init, this scenario hung in 18 of 20 runs (pool threads
//! blocked on the init could not run the init's jobs). Its own test binary, so the tiles are
//! not made yet when it starts.
use deepfly_sim::{Camera, Env, Lighting, Pose, World, render};
use std::sync::mpsc;
use std::time::Duration;

#[test]
fn first_use_of_the_tiles_beside_a_render_finishes() {
    let (done, finished) = mpsc::channel();
    std::thread::spawn(move || {
        let world = World::generate(Env::Forest, 1);
        let (p, yaw) = world.start;
        let cam = Camera {
            intrinsics: deepfly_core::waypoint::Intrinsics::BEBOP1,
            pose: Pose::new(p, yaw),
        };
        let other = std::thread::spawn(|| deepfly_sim::texture::tiles().len());
        let frame = render(&world, &cam, Lighting::Normal, 1);
        let kinds = other.join().expect("the other thread");
        done.send((frame.image.len(), kinds))
            .expect("the test waits");
    });
    // Both take a fraction of a second (debug builds optimise this crate): two minutes
    // means a deadlock.
    let (pixels, kinds) = finished
        .recv_timeout(Duration::from_secs(120))
        .expect("a render beside the tiles' first use must finish (deadlock?)");
    assert_eq!(pixels, 640 * 368);
    assert_eq!(kinds, 9);
}
