//! `dexdeform-web`: thin wasm-bindgen types over `dexdeform-core` for the page in `www/`. Particle
//! and collider buffers are exposed to JavaScript without copying (typed-array views into wasm
//! memory: use them before the next call into the module, which may grow memory). Errors cross the
//! boundary as JavaScript `Error`s carrying the same message as natively.

use dexdeform_core::geom::Shape;
use dexdeform_core::hand::teleop::{
    self, GamepadState, KeyboardState, MouseState, Synergies, TeleopInput, TeleopParams,
};
use dexdeform_core::hand::{CapsuleConvention, HandTask, Rig};
use dexdeform_core::io::trajectory::{Recorder, Source, Trajectory};
use dexdeform_core::task::{Env, EnvParams, TaskKind};
use wasm_bindgen::prelude::*;

/// The version of the core this module was built from.
#[wasm_bindgen]
pub fn version() -> String {
    dexdeform_core::VERSION.to_string()
}

/// Names of the tasks, as the CLI spells them.
#[wasm_bindgen]
pub fn task_names() -> Vec<String> {
    TaskKind::ALL.iter().map(|t| t.name().to_string()).collect()
}

/// A core error as a JavaScript `Error` with the same message.
pub(crate) fn js_err(e: impl core::fmt::Display) -> JsValue {
    js_sys::Error::new(&e.to_string()).into()
}

/// Collider buffer layout for the renderer: 11 floats per collider — kind (0 sphere, 1 capsule,
/// 2 box), size (radius | radius, half-length | half-extents), position (3), quaternion (x, y, z, w).
pub const COLLIDER_FLOATS: usize = 11;

/// Fill `out` with the renderer's collider layout.
pub fn pack_colliders(shapes: &[Shape], poses: &[dexdeform_core::geom::Pose], out: &mut Vec<f32>) {
    out.clear();
    for (s, p) in shapes.iter().zip(poses) {
        let (kind, size) = match *s {
            Shape::Sphere { radius } => (0.0, [radius, 0.0, 0.0]),
            Shape::Capsule { radius, half_length } => (1.0, [radius, half_length, 0.0]),
            Shape::Box { half_extents } => (2.0, half_extents.to_array()),
        };
        out.push(kind);
        out.extend_from_slice(&size);
        out.extend_from_slice(&p.position.to_array());
        out.extend_from_slice(&p.rotation.to_array());
    }
}

fn flat(x: &[[f32; 3]]) -> &[f32] {
    // SAFETY: `[f32; 3]` has the layout of three consecutive f32 values, with no padding.
    unsafe { core::slice::from_raw_parts(x.as_ptr().cast::<f32>(), x.len() * 3) }
}

/// A live task scene: step it with actions or teleoperate its (right) hand.
#[wasm_bindgen]
pub struct LiveScene {
    env: Env<64>,
    colliders: Vec<f32>,
    synergies: Synergies,
    teleop: TeleopParams,
    recorder: Option<Recorder>,
    recording: bool,
    seed: u64,
}

#[wasm_bindgen]
impl LiveScene {
    /// A scene of `task` sampled with `seed`; `particles_per_object` reduces the scene (0 keeps the
    /// task's counts).
    #[wasm_bindgen(constructor)]
    pub fn new(task: &str, seed: u32, particles_per_object: Option<u32>) -> Result<LiveScene, JsValue> {
        let kind = TaskKind::from_name(task).ok_or_else(|| js_err(format!("unknown task {task:?}")))?;
        let params = EnvParams {
            particles_per_object: particles_per_object.filter(|&n| n > 0).map(|n| n as usize),
            ..EnvParams::default()
        };
        let mut env = Env::<64>::new(kind, params).map_err(js_err)?;
        env.reset(u64::from(seed)).map_err(js_err)?;
        let mut s = Self {
            env,
            colliders: Vec::new(),
            synergies: Synergies::default(),
            teleop: TeleopParams::default(),
            recorder: None,
            recording: false,
            seed: u64::from(seed),
        };
        s.refresh();
        Ok(s)
    }

    fn refresh(&mut self) {
        pack_colliders(&self.env.collider_shapes(), &self.env.colliders_world(), &mut self.colliders);
    }

    /// Take one environment step; returns the reward.
    pub fn step(&mut self, action: &[f32]) -> Result<f64, JsValue> {
        let r = self.env.step(action).map_err(js_err)?;
        if let (true, Some(rec)) = (self.recording, self.recorder.as_mut()) {
            rec.record(&self.env, action);
        }
        self.refresh();
        Ok(r.reward)
    }

    /// Particle positions, 3 floats each (a view into wasm memory).
    pub fn positions(&self) -> js_sys::Float32Array {
        // SAFETY: the view is read by the caller before the next call into the module.
        unsafe { js_sys::Float32Array::view(flat(self.env.particles())) }
    }

    /// Object id per particle (a view into wasm memory).
    pub fn objects(&self) -> js_sys::Uint8Array {
        // SAFETY: as for `positions`.
        unsafe { js_sys::Uint8Array::view(self.env.objects()) }
    }

    /// Colliders in the renderer's layout ([`COLLIDER_FLOATS`] per collider; a view).
    pub fn colliders(&self) -> js_sys::Float32Array {
        // SAFETY: as for `positions`.
        unsafe { js_sys::Float32Array::view(&self.colliders) }
    }

    /// Environment steps taken.
    pub fn step_index(&self) -> usize {
        self.env.step_index()
    }

    /// Episode length.
    pub fn horizon(&self) -> usize {
        self.env.horizon()
    }

    /// Values per action.
    pub fn action_dim(&self) -> usize {
        self.env.action_dim()
    }

    /// Number of particles.
    pub fn particle_count(&self) -> usize {
        self.env.particles().len()
    }

    /// Seed of the scene's particles.
    pub fn seed(&self) -> u64 {
        self.seed
    }

    /// Set the goal shape (3 floats per point) for the score and the reward.
    pub fn set_goal(&mut self, points: &[f32]) -> Result<(), JsValue> {
        if !points.len().is_multiple_of(3) {
            return Err(js_err(format!("goal has {} floats, not a multiple of 3", points.len())));
        }
        let goal = points.chunks_exact(3).map(|c| [c[0], c[1], c[2]]).collect();
        self.env.set_goal(Some(goal)).map_err(js_err)
    }

    /// Sinkhorn score against the goal (0 without one).
    pub fn score(&self) -> Result<f64, JsValue> {
        self.env.score().map_err(js_err)
    }

    /// The action for this frame from the held keys (`KeyboardEvent.code` names), the mouse
    /// (`[dx, dy, wheel, left, right]`) and a standard gamepad (`[lx, ly, rx, ry, lt, rt, lb, rb, a,
    /// b, x, y, dpad_up]`, empty if none), through the core's teleoperation mapping; `dt` seconds
    /// since the last frame. The teleoperated hand is the last (right) one; others get zeros.
    pub fn teleop_action(&mut self, keys: Vec<String>, mouse: &[f32], pad: &[f32], dt: f32) -> Vec<f32> {
        let kb = keyboard(&keys);
        let m = |i: usize| mouse.get(i).copied().unwrap_or(0.0);
        let ms =
            MouseState { dx: m(0), dy: m(1), wheel: m(2), left_button: m(3) > 0.5, right_button: m(4) > 0.5 };
        let g = |i: usize| pad.get(i).copied().unwrap_or(0.0);
        let gp = GamepadState {
            left_stick: [g(0), g(1)],
            right_stick: [g(2), g(3)],
            left_trigger: g(4),
            right_trigger: g(5),
            left_bumper: g(6) > 0.5,
            right_bumper: g(7) > 0.5,
            a: g(8) > 0.5,
            b: g(9) > 0.5,
            x: g(10) > 0.5,
            y: g(11) > 0.5,
            dpad_up: g(12) > 0.5,
        };
        let input = TeleopInput::from_devices(&kb, &ms, &gp, &self.teleop);
        self.synergies = self.synergies.update(&input, dt, &self.teleop);
        let rig = self.env.rig();
        let h = rig.hands.len() - 1;
        let hand = &rig.hands[h];
        let open = self.env.hand_task().hands[h].init_qpos;
        let target = teleop::synergy_posture(&hand.model, &open, &self.synergies);
        let a = teleop::action(&target, &self.env.hands()[h].qpos, &input, &self.teleop, &rig.params);
        let dim = self.env.action_dim();
        let mut out = vec![0.0f32; dim];
        let own = hand.action_dim();
        out[dim - own..].copy_from_slice(&a[..own]);
        out
    }

    /// Start recording a demonstration (the scene restarts from its seed, so the recording replays
    /// exactly), or stop recording (`false`; what was recorded is kept for [`Self::recording_npz`]).
    pub fn set_recording(&mut self, on: bool) -> Result<(), JsValue> {
        if on {
            self.env.reset(self.seed).map_err(js_err)?;
            self.synergies = Synergies::default();
            let params = serde_json::json!({ "device": "browser" });
            self.recorder = Some(Recorder::new(&self.env, "default", self.seed, Source::Teleop, params, 5));
            self.refresh();
        }
        self.recording = on;
        Ok(())
    }

    /// The recording so far as a trajectory `.npz` (marked as teleoperated); empty if nothing was
    /// recorded.
    pub fn recording_npz(&self) -> Vec<u8> {
        match &self.recorder {
            Some(r) if r.steps() > 0 => r.clone().finish(&self.env).to_npz(),
            _ => Vec::new(),
        }
    }
}

/// A trajectory file loaded for replay.
#[wasm_bindgen]
pub struct Replay {
    traj: Trajectory,
    shapes: Vec<Shape>,
    frame: usize,
    colliders: Vec<f32>,
}

#[wasm_bindgen]
impl Replay {
    /// Parse and validate a trajectory `.npz`.
    pub fn from_npz(bytes: &[u8]) -> Result<Replay, JsValue> {
        let traj = Trajectory::from_npz(bytes).map_err(js_err)?;
        let task = HandTask::by_name(&traj.meta.task).map_err(js_err)?;
        let shapes = Rig::for_task(task, CapsuleConvention::Original).shapes();
        let mut r = Replay { traj, shapes, frame: 0, colliders: Vec::new() };
        r.set_frame(0);
        Ok(r)
    }

    /// Number of particle frames.
    pub fn frame_count(&self) -> usize {
        self.traj.frames.len()
    }

    /// Environment step of frame `i`.
    pub fn frame_step(&self, i: usize) -> usize {
        self.traj.frame_steps.get(i).copied().unwrap_or(0)
    }

    /// Task name.
    pub fn task(&self) -> String {
        self.traj.meta.task.clone()
    }

    /// Where the trajectory came from (`scripted`, `teleop`, …).
    pub fn source(&self) -> String {
        serde_json::to_value(self.traj.meta.source)
            .ok()
            .and_then(|v| v.as_str().map(String::from))
            .unwrap_or_default()
    }

    /// Show frame `i` (clamped to the last).
    pub fn set_frame(&mut self, i: usize) {
        self.frame = i.min(self.traj.frames.len().saturating_sub(1));
        let step = self.frame_step(self.frame);
        let poses: Vec<dexdeform_core::geom::Pose> = self.traj.collider_poses[step]
            .iter()
            .map(|p| {
                dexdeform_core::geom::Pose::new(
                    glam::Vec3::new(p[0], p[1], p[2]),
                    glam::Quat::from_xyzw(p[3], p[4], p[5], p[6]),
                )
            })
            .collect();
        pack_colliders(&self.shapes, &poses, &mut self.colliders);
    }

    /// Particle positions of the current frame (a view into wasm memory).
    pub fn positions(&self) -> js_sys::Float32Array {
        // SAFETY: read by the caller before the next call into the module.
        unsafe { js_sys::Float32Array::view(flat(&self.traj.frames[self.frame])) }
    }

    /// Object id per particle (a view).
    pub fn objects(&self) -> js_sys::Uint8Array {
        // SAFETY: as for `positions`.
        unsafe { js_sys::Uint8Array::view(&self.traj.objects) }
    }

    /// Colliders of the current frame in the renderer's layout (a view).
    pub fn colliders(&self) -> js_sys::Float32Array {
        // SAFETY: as for `positions`.
        unsafe { js_sys::Float32Array::view(&self.colliders) }
    }

    /// Final particle positions (3 floats each): a goal for a live scene.
    pub fn final_positions(&self) -> Vec<f32> {
        flat(&self.traj.final_state.x).to_vec()
    }
}

fn keyboard(keys: &[String]) -> KeyboardState {
    let mut k = KeyboardState::default();
    for code in keys {
        match code.as_str() {
            "KeyW" => k.w = true,
            "KeyS" => k.s = true,
            "KeyA" => k.a = true,
            "KeyD" => k.d = true,
            "KeyE" => k.e = true,
            "KeyQ" => k.q = true,
            "ArrowUp" => k.up = true,
            "ArrowDown" => k.down = true,
            "ArrowLeft" => k.left = true,
            "ArrowRight" => k.right = true,
            "KeyZ" => k.z = true,
            "KeyC" => k.c = true,
            "KeyF" => k.f = true,
            "KeyR" => k.r = true,
            "Space" => k.space = true,
            "KeyG" => k.g = true,
            "KeyT" => k.t = true,
            _ => {}
        }
    }
    k
}
