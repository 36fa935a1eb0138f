//! The project's trajectory file: one `.npz` per episode that `numpy.load` reads directly, with
//! JSON metadata inside (array `meta`, UTF-8 bytes) and, natively, beside it (`.json`).
//!
//! | array | dtype | shape | what |
//! |---|---|---|---|
//! | `actions` | f32 | `[T, A]` | action per environment step |
//! | `qpos` | f32 | `[T+1, H, 24]` | joint angles per hand, before each step and at the end |
//! | `base` | f32 | `[T+1, H, 7]` | wrist pose per hand: position, quaternion `(x, y, z, w)` |
//! | `collider_poses` | f32 | `[T+1, K, 7]` | world pose of every hand collider (19 per hand) |
//! | `frame_steps` | i64 | `[F]` | environment step of each particle frame (every `frame_stride`, and `T`) |
//! | `particles` | f32 | `[F, N, 3]` | object particle positions at those steps |
//! | `objects` | u8 | `[N]` | object id per particle |
//! | `final_x`, `final_v` | f32 | `[N, 3]` | full final particle state … |
//! | `final_F`, `final_C` | f32 | `[N, 3, 3]` | … deformation gradient and APIC matrix (row-major) |
//! | `meta` | u8 | `[bytes]` | [`TrajectoryMeta`] as JSON |

use alloc::string::{String, ToString};
use alloc::vec::Vec;

use super::npy::{Array, Dtype};
use super::npz::{Npz, NpzWriter};
use super::FormatError;
use crate::hand::{HandState, NUM_JOINTS};
use crate::mpm::State;

const FMT: &str = "trajectory";
/// The `format` field of every trajectory's metadata.
pub const FORMAT_NAME: &str = "dexdeform-trajectory";
/// The current format version.
pub const FORMAT_VERSION: u32 = 1;

fn malformed(what: impl Into<String>) -> FormatError {
    FormatError::Malformed { format: FMT, what: what.into() }
}

/// Where a trajectory came from.
#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Source {
    /// A scripted demonstrator.
    Scripted,
    /// Teleoperation (keypoint retargeting or the browser).
    Teleop,
    /// Refined by gradient descent through the simulator.
    Refined,
    /// Planned in skill space.
    Planned,
    /// Optimised from scratch (TrajOpt baseline).
    Trajopt,
    /// Found by DexDeform's exploration (Algorithm 2): planned toward an augmented goal, refined
    /// through the simulator and accepted; its goal, round and score are in `parameters`.
    Explored,
    /// Rolled out by a behaviour-cloning policy.
    Cloned,
}

/// Metadata of a trajectory.
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct TrajectoryMeta {
    /// Always [`FORMAT_NAME`].
    pub format: String,
    /// Format version ([`FORMAT_VERSION`]).
    pub version: u32,
    /// Task name (`folding`, …).
    pub task: String,
    /// Task variant (`front`, …, or `default`).
    pub variant: String,
    /// Seed of the initial particles.
    pub seed: u64,
    /// Where it came from.
    pub source: Source,
    /// Free-form parameters of the producer (demonstrator parameters, optimiser settings), as JSON.
    pub parameters: serde_json::Value,
    /// Software that wrote it (`dexdeform-rs X.Y.Z`).
    pub software: String,
    /// Environment steps between stored particle frames.
    pub frame_stride: usize,
}

/// A recorded episode.
#[derive(Clone, Debug, PartialEq)]
pub struct Trajectory {
    /// Metadata.
    pub meta: TrajectoryMeta,
    /// Values per action.
    pub action_dim: usize,
    /// `T × action_dim` actions.
    pub actions: Vec<f32>,
    /// `T + 1` hand states per hand.
    pub hands: Vec<Vec<HandState>>,
    /// `T + 1` sets of collider poses (position, quaternion).
    pub collider_poses: Vec<Vec<[f32; 7]>>,
    /// Environment step of each particle frame.
    pub frame_steps: Vec<usize>,
    /// Particle positions per frame.
    pub frames: Vec<Vec<[f32; 3]>>,
    /// Object id per particle.
    pub objects: Vec<u8>,
    /// Full final particle state.
    pub final_state: State,
}

fn flat3(v: &[[f32; 3]]) -> impl Iterator<Item = f32> + '_ {
    v.iter().flat_map(|p| p.iter().copied())
}

impl Trajectory {
    /// Environment steps.
    pub fn steps(&self) -> usize {
        self.actions.len() / self.action_dim.max(1)
    }

    /// Encode as `.npz` bytes.
    pub fn to_npz(&self) -> Vec<u8> {
        let t = self.steps();
        let h = self.hands.first().map_or(0, Vec::len);
        let k = self.collider_poses.first().map_or(0, Vec::len);
        let n = self.objects.len();
        let mut w = NpzWriter::new();
        w.f32("actions", &[t, self.action_dim], &self.actions);
        let qpos: Vec<f32> = self.hands.iter().flat_map(|s| s.iter().flat_map(|h| h.qpos)).collect();
        w.f32("qpos", &[t + 1, h, NUM_JOINTS], &qpos);
        let base: Vec<f32> = self
            .hands
            .iter()
            .flat_map(|s| {
                s.iter().flat_map(|h| {
                    let p = h.base.position.to_array();
                    let q = h.base.rotation.to_array();
                    [p[0], p[1], p[2], q[0], q[1], q[2], q[3]]
                })
            })
            .collect();
        w.f32("base", &[t + 1, h, 7], &base);
        let cp: Vec<f32> = self.collider_poses.iter().flat_map(|s| s.iter().flatten().copied()).collect();
        w.f32("collider_poses", &[t + 1, k, 7], &cp);
        let fs: Vec<i64> = self.frame_steps.iter().map(|&s| s as i64).collect();
        w.add("frame_steps", &Array::from_i64(&[fs.len()], &fs));
        let frames: Vec<f32> = self.frames.iter().flat_map(|f| flat3(f)).collect();
        w.f32("particles", &[self.frames.len(), n, 3], &frames);
        w.u8("objects", &[n], &self.objects);
        let s = &self.final_state;
        w.f32("final_x", &[n, 3], &flat3(&s.x).collect::<Vec<_>>());
        w.f32("final_v", &[n, 3], &flat3(&s.v).collect::<Vec<_>>());
        w.f32("final_F", &[n, 3, 3], &s.f.iter().flatten().copied().collect::<Vec<_>>());
        w.f32("final_C", &[n, 3, 3], &s.c.iter().flatten().copied().collect::<Vec<_>>());
        let meta = serde_json::to_vec(&self.meta).expect("metadata serialises");
        w.u8("meta", &[meta.len()], &meta);
        w.finish()
    }

    /// Decode and validate `.npz` bytes: every array's presence, dtype and shape, the metadata's
    /// format and version, and finite values; errors name the array or field.
    pub fn from_npz(bytes: &[u8]) -> Result<Trajectory, FormatError> {
        let z = Npz::read(bytes)?;
        let (meta_bytes, _) = z.u8("meta", &[None])?;
        let meta: TrajectoryMeta = serde_json::from_slice(&meta_bytes)
            .map_err(|e| malformed(alloc::format!("array 'meta' is not valid trajectory metadata: {e}")))?;
        if meta.format != FORMAT_NAME {
            return Err(malformed(alloc::format!(
                "meta.format is {:?}, expected {FORMAT_NAME:?}",
                meta.format
            )));
        }
        if meta.version != FORMAT_VERSION {
            return Err(malformed(alloc::format!(
                "meta.version is {}, this reader knows version {FORMAT_VERSION}",
                meta.version
            )));
        }
        let (actions, ashape) = z.f32("actions", &[None, None])?;
        let (t, action_dim) = (ashape[0], ashape[1]);
        let (qpos, qshape) = z.f32("qpos", &[Some(t + 1), None, Some(NUM_JOINTS)])?;
        let h = qshape[1];
        let (base, _) = z.f32("base", &[Some(t + 1), Some(h), Some(7)])?;
        let (cp, cshape) = z.f32("collider_poses", &[Some(t + 1), None, Some(7)])?;
        let k = cshape[1];
        let fs = z.get("frame_steps", Dtype::I64, &[None])?.to_i64()?;
        let f = fs.len();
        let (objects, oshape) = z.u8("objects", &[None])?;
        let n = oshape[0];
        let (frames, _) = z.f32("particles", &[Some(f), Some(n), Some(3)])?;
        let (fx, _) = z.f32("final_x", &[Some(n), Some(3)])?;
        let (fv, _) = z.f32("final_v", &[Some(n), Some(3)])?;
        let (ff, _) = z.f32("final_F", &[Some(n), Some(3), Some(3)])?;
        let (fc, _) = z.f32("final_C", &[Some(n), Some(3), Some(3)])?;
        for (name, v) in [
            ("actions", &actions),
            ("qpos", &qpos),
            ("base", &base),
            ("collider_poses", &cp),
            ("particles", &frames),
            ("final_x", &fx),
            ("final_v", &fv),
            ("final_F", &ff),
            ("final_C", &fc),
        ] {
            if let Some(i) = v.iter().position(|x| !x.is_finite()) {
                return Err(FormatError::InvalidValue {
                    format: FMT,
                    what: alloc::format!("array '{name}' has a non-finite value at flat index {i}"),
                });
            }
        }
        let mut frame_steps = Vec::with_capacity(f);
        for (i, &s) in fs.iter().enumerate() {
            if s < 0 || s as usize > t || (i > 0 && s as usize <= frame_steps[i - 1]) {
                return Err(malformed(alloc::format!(
                    "frame_steps[{i}] = {s} is not increasing within 0..={t}"
                )));
            }
            frame_steps.push(s as usize);
        }
        let hands = (0..=t)
            .map(|s| {
                (0..h)
                    .map(|j| {
                        let q = &qpos[(s * h + j) * NUM_JOINTS..][..NUM_JOINTS];
                        let b = &base[(s * h + j) * 7..][..7];
                        HandState {
                            base: crate::geom::Pose::new(
                                glam::Vec3::new(b[0], b[1], b[2]),
                                glam::Quat::from_xyzw(b[3], b[4], b[5], b[6]),
                            ),
                            qpos: core::array::from_fn(|i| q[i]),
                        }
                    })
                    .collect()
            })
            .collect();
        let collider_poses = (0..=t)
            .map(|s| (0..k).map(|j| core::array::from_fn(|i| cp[(s * k + j) * 7 + i])).collect())
            .collect();
        let to3 = |v: &[f32]| v.chunks_exact(3).map(|c| [c[0], c[1], c[2]]).collect::<Vec<_>>();
        let to9 =
            |v: &[f32]| v.chunks_exact(9).map(|c| core::array::from_fn(|i| c[i])).collect::<Vec<[f32; 9]>>();
        Ok(Trajectory {
            meta,
            action_dim,
            actions,
            hands,
            collider_poses,
            frame_steps,
            frames: frames.chunks_exact(3 * n.max(1)).map(to3).collect(),
            objects,
            final_state: State { x: to3(&fx), v: to3(&fv), f: to9(&ff), c: to9(&fc) },
        })
    }
}

/// Records an episode step by step into a [`Trajectory`].
#[derive(Clone, Debug)]
pub struct Recorder {
    traj: Trajectory,
}

impl Recorder {
    /// Start recording an episode of `task`/`variant` from its initial state.
    pub fn new<const N: usize>(
        env: &crate::task::Env<N>,
        variant: &str,
        seed: u64,
        source: Source,
        parameters: serde_json::Value,
        frame_stride: usize,
    ) -> Self {
        let meta = TrajectoryMeta {
            format: FORMAT_NAME.to_string(),
            version: FORMAT_VERSION,
            task: env.spec().kind.name().to_string(),
            variant: variant.to_string(),
            seed,
            source,
            parameters,
            software: alloc::format!("dexdeform-rs {}", crate::VERSION),
            frame_stride: frame_stride.max(1),
        };
        let mut r = Self {
            traj: Trajectory {
                meta,
                action_dim: env.action_dim(),
                actions: Vec::new(),
                hands: Vec::new(),
                collider_poses: Vec::new(),
                frame_steps: Vec::new(),
                frames: Vec::new(),
                objects: env.objects().to_vec(),
                final_state: State::default(),
            },
        };
        r.snapshot(env, true);
        r
    }

    fn snapshot<const N: usize>(&mut self, env: &crate::task::Env<N>, frame: bool) {
        self.traj.hands.push(env.hands().to_vec());
        self.traj.collider_poses.push(
            env.colliders_world()
                .iter()
                .map(|p| {
                    let (a, q) = (p.position, p.rotation);
                    [a.x, a.y, a.z, q.x, q.y, q.z, q.w]
                })
                .collect(),
        );
        if frame {
            self.traj.frame_steps.push(env.step_index());
            self.traj.frames.push(env.particles().to_vec());
        }
    }

    /// Environment steps recorded.
    pub fn steps(&self) -> usize {
        self.traj.steps()
    }

    /// Record `action`, which `env` has just taken.
    pub fn record<const N: usize>(&mut self, env: &crate::task::Env<N>, action: &[f32]) {
        self.traj.actions.extend_from_slice(action);
        let k = env.step_index();
        self.snapshot(env, k.is_multiple_of(self.traj.meta.frame_stride));
    }

    /// Finish: store the final frame (if the stride skipped it) and the full final state.
    pub fn finish<const N: usize>(mut self, env: &crate::task::Env<N>) -> Trajectory {
        if self.traj.frame_steps.last() != Some(&env.step_index()) {
            self.traj.frame_steps.push(env.step_index());
            self.traj.frames.push(env.particles().to_vec());
        }
        self.traj.final_state = env.particle_state().clone();
        self.traj
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::task::{Env, EnvParams, TaskKind};

    fn record(steps: usize) -> Trajectory {
        let mut env = Env::<64>::new(
            TaskKind::Folding,
            EnvParams { particles_per_object: Some(200), ..Default::default() },
        )
        .unwrap();
        let mut rec = Recorder::new(&env, "front", 0, Source::Scripted, serde_json::json!({"speed": 0.5}), 2);
        for i in 0..steps {
            let a: Vec<f32> = (0..env.action_dim()).map(|j| ((i + j) % 3) as f32 - 1.0).collect();
            env.step(&a).unwrap();
            rec.record(&env, &a);
        }
        rec.finish(&env)
    }

    #[test]
    fn round_trips_and_replays_exactly() {
        let t = record(3);
        assert_eq!(t.frame_steps, [0, 2, 3]);
        let back = Trajectory::from_npz(&t.to_npz()).unwrap();
        assert_eq!(back, t);
        // Replaying the actions from the same seed gives the stored final state bit for bit.
        let mut env = Env::<64>::new(
            TaskKind::Folding,
            EnvParams { particles_per_object: Some(200), ..Default::default() },
        )
        .unwrap();
        env.reset(back.meta.seed).unwrap();
        for a in back.actions.chunks(back.action_dim) {
            env.step(a).unwrap();
        }
        assert_eq!(env.particle_state(), &back.final_state);
    }

    #[test]
    fn bad_files_name_the_field() {
        let t = record(1);
        let mut bad = t.clone();
        bad.meta.version = 99;
        let e = Trajectory::from_npz(&bad.to_npz()).unwrap_err().to_string();
        assert!(e.contains("meta.version is 99"), "{e}");
        let mut bad = t.clone();
        bad.actions[0] = f32::NAN;
        let e = Trajectory::from_npz(&bad.to_npz()).unwrap_err().to_string();
        assert!(e.contains("'actions'") && e.contains("non-finite"), "{e}");
        // A qpos array with one step too few.
        let mut z = Npz::read(&t.to_npz()).unwrap();
        z.arrays.insert("qpos".into(), Array::from_f32(&[1, 1, NUM_JOINTS], &[0.0; NUM_JOINTS]));
        let mut w = NpzWriter::new();
        for (name, a) in &z.arrays {
            w.add(name, a);
        }
        let e = Trajectory::from_npz(&w.finish()).unwrap_err().to_string();
        assert!(e.contains("'qpos'") && e.contains("dimension 0 is 1, expected 2"), "{e}");
    }
}
