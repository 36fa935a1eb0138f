//! The web crate in headless Chromium: a live scene steps and teleoperates, errors cross the
//! boundary with the core's message, and a browser recording round-trips through the trajectory
//! format into a replay that shows the same particles.
#![cfg(target_arch = "wasm32")]

use dexdeform_web::{LiveScene, Replay, COLLIDER_FLOATS};
use wasm_bindgen::JsCast;
use wasm_bindgen_test::*;

wasm_bindgen_test_configure!(run_in_browser);

fn message(e: wasm_bindgen::JsValue) -> String {
    e.dyn_into::<js_sys::Error>().map(|e| String::from(e.message())).unwrap_or_default()
}

#[wasm_bindgen_test]
fn a_live_scene_steps_and_the_teleoperated_hand_moves() {
    let mut s = LiveScene::new("folding", 3, Some(300)).unwrap();
    assert_eq!(s.positions().length() as usize, 3 * 300);
    assert_eq!(s.colliders().length() as usize, 19 * COLLIDER_FLOATS);
    let x0 = s.colliders().to_vec();
    // Hold D (+x) and E (+y) for three frames.
    for _ in 0..3 {
        let a = s.teleop_action(vec!["KeyD".into(), "KeyE".into()], &[], &[], 1.0 / 30.0);
        assert_eq!(a.len(), 26);
        s.step(&a).unwrap();
    }
    assert_eq!(s.step_index(), 3);
    let x1 = s.colliders().to_vec();
    // Collider 0's position (floats 4..7) moved by 3 steps × 0.01 in +x and +y.
    assert!((x1[4] - x0[4] - 0.03).abs() < 1e-4, "{} → {}", x0[4], x1[4]);
    assert!((x1[5] - x0[5] - 0.03).abs() < 1e-4, "{} → {}", x0[5], x1[5]);
}

#[wasm_bindgen_test]
fn errors_carry_the_core_message() {
    assert_eq!(message(LiveScene::new("origami", 0, None).err().unwrap()), "unknown task \"origami\"");
    let mut s = LiveScene::new("flip", 0, Some(200)).unwrap();
    let mut a = vec![0.0f32; s.action_dim()];
    a[3] = f32::NAN;
    assert_eq!(message(s.step(&a).unwrap_err()), "environment step 0: action[3] is NaN");
    let e = message(Replay::from_npz(b"not an npz").err().unwrap());
    assert!(e.contains("end-of-central-directory"), "{e}");
}

#[wasm_bindgen_test]
fn a_recording_round_trips_into_a_replay() {
    let mut s = LiveScene::new("rope", 1, Some(200)).unwrap();
    s.set_recording(true).unwrap();
    for _ in 0..6 {
        let a = s.teleop_action(vec!["KeyW".into()], &[], &[], 1.0 / 30.0);
        s.step(&a).unwrap();
    }
    let bytes = s.recording_npz();
    let mut r = Replay::from_npz(&bytes).unwrap();
    assert_eq!(r.task(), "rope");
    assert_eq!(r.source(), "teleop");
    assert_eq!(r.frame_count(), 3, "frames at steps 0 and 5, and the final step 6");
    r.set_frame(2);
    assert_eq!(r.frame_step(2), 6);
    assert_eq!(r.positions().to_vec(), s.positions().to_vec());
    assert_eq!(r.colliders().to_vec(), s.colliders().to_vec());
}
