//! Guards that the simulator gives identical bits on 1 and 2 rayon threads, forward and backward
//! (the block scatter has no atomics and every reduction runs in a fixed order), both under rayon's
//! fork-join (called inside a pool) and on the step's thread team (called from outside one).
#![cfg(not(target_family = "wasm"))]

use dexdeform_core::digest::Fnv64;
use dexdeform_core::mpm::{scenes, Episode, Simulator, State};

fn digest_of_run() -> u64 {
    let scene = scenes::small_press(3000, 5);
    let mut sim = Simulator::<32>::new(
        scene.params,
        scene.materials.clone(),
        scene.colliders.clone(),
        scene.objects.clone(),
    )
    .unwrap();
    let mut ep = Episode::new_with_poses(State::at_rest(scene.x.clone()), scene.poses(0));
    for k in 1..=3 {
        ep.advance(&mut sim, &scene.poses(k)).unwrap();
    }
    let n = scene.x.len();
    let mut seed = State::zeros(n);
    seed.x.iter_mut().for_each(|g| g[1] = 1.0);
    let g = ep.backward(&mut sim, &[(3, seed)]).unwrap();
    let mut h = Fnv64::default();
    let s = ep.last();
    for st in [s, &g.initial] {
        h.f32s(st.x.as_flattened())
            .f32s(st.v.as_flattened())
            .f32s(st.f.as_flattened())
            .f32s(st.c.as_flattened());
    }
    for p in g.poses.iter().flatten() {
        h.f32s(&p.position).f32s(&p.rotation);
    }
    h.finish()
}

#[test]
fn one_and_two_threads_give_identical_bits_forward_and_backward() {
    let run = |threads: usize| {
        rayon::ThreadPoolBuilder::new().num_threads(threads).build().unwrap().install(digest_of_run)
    };
    let one = run(1);
    let two = run(2);
    let three = run(3);
    assert_eq!(one, two, "1 vs 2 threads");
    assert_eq!(one, three, "1 vs 3 threads");
}

/// Called from outside any pool, every environment step (forward, and the backward's reverse pass)
/// runs on a team of the global pool's threads that claim chunks from a counter: which thread
/// runs a chunk changes from run to run, the bits must not.
#[test]
fn the_step_team_gives_the_bits_of_one_thread() {
    rayon::ThreadPoolBuilder::new().num_threads(2).build_global().unwrap();
    let one = rayon::ThreadPoolBuilder::new().num_threads(1).build().unwrap().install(digest_of_run);
    for run in 0..3 {
        assert_eq!(digest_of_run(), one, "team run {run} vs 1 thread");
    }
}
