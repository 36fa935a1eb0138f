//! Training data for the scene model: trajectories (particles, hand points and actions per frame),
//! labelled occupancy samples made from their frames, and a synthetic trajectory generator used until
//! simulated demonstrations exist.
//!
//! The project's recorded trajectories (`io::trajectory`, what `dexdeform demos` writes) become
//! learning data with [`Trajectory::from_recording`]: hand surface points of every stored frame are
//! computed from the stored hand state by forward kinematics and `hand::observe::hand_points`, as the
//! environment observes them.
//!
//! The learning form on disk (synthetic data and the caches): `particles` `[F, N, 3]` f32 (unit cube),
//! `objects` `[N]` u8 (object id per particle), `hand_points` `[F, M, 3]` f32 (points on or inside the
//! hands), `actions` `[T, A]` f32 (one per environment step) and `frame_steps` `[F]` i64 (the step of
//! each frame: 0, …, T; optional, `0..F` with `T = F − 1` when absent). [`Trajectory::from_tensors`]
//! reads them from any name → tensor map (`.safetensors`; [`Trajectory::from_npz`] for `.npz`).

use alloc::string::{String, ToString};
use alloc::vec::Vec;
use std::collections::HashMap;

use candle_core::{DType, Device, Tensor};

use super::decoder::{FREE, HAND, OBJECT};
use crate::rng::Pcg32;
use crate::sampling::Solid;

/// What is wrong with a data file; the message names the field.
#[derive(Debug, thiserror::Error)]
pub enum DataError {
    /// A key is absent.
    #[error("{what}: missing array `{key}`")]
    Missing {
        /// The source.
        what: String,
        /// The key.
        key: &'static str,
    },
    /// An array has the wrong rank, shape or type, or out-of-range values.
    #[error("{what}: array `{key}` {problem}")]
    Invalid {
        /// The source.
        what: String,
        /// The key.
        key: &'static str,
        /// What is wrong.
        problem: String,
    },
    /// Candle failed reading or writing.
    #[error("{what}: {source}")]
    Candle {
        /// The source.
        what: String,
        /// The error.
        source: candle_core::Error,
    },
}

/// One demonstration: object particles and hand points per stored frame, actions per step.
#[derive(Clone, Debug, PartialEq)]
pub struct Trajectory {
    /// Object particles per frame, `[F][N]`.
    pub particles: Vec<Vec<[f32; 3]>>,
    /// Object id per particle, `[N]`.
    pub objects: Vec<u8>,
    /// Hand points per frame, `[F][M]`.
    pub hand_points: Vec<Vec<[f32; 3]>>,
    /// Environment step of each frame, `[F]`: strictly increasing, first 0, last `T`.
    pub frame_steps: Vec<usize>,
    /// Actions per environment step, `[T][A]`.
    pub actions: Vec<Vec<f32>>,
    /// The hands' proprioception ([`crate::skill::proprioception`]) before every step and after the
    /// last, `[T + 1][P]`; empty when the source does not record hand states.
    pub proprio: Vec<Vec<f32>>,
}

/// Refuse an array with an empty dimension before it is converted: a shape like (2^32, 0) holds no
/// values but would unpack into billions of empty rows (found by the fuzzer, `docs/fuzzing.md`).
fn nonempty<'t>(t: &'t Tensor, what: &str, key: &'static str) -> Result<&'t Tensor, DataError> {
    if t.dims().contains(&0) {
        return Err(DataError::Invalid {
            what: what.to_string(),
            key,
            problem: alloc::format!("has shape {:?}: every dimension must be at least 1", t.dims()),
        });
    }
    Ok(t)
}

fn points3(t: &Tensor, what: &str, key: &'static str) -> Result<Vec<Vec<[f32; 3]>>, DataError> {
    let bad = |problem: String| DataError::Invalid { what: what.to_string(), key, problem };
    let t = nonempty(t, what, key)?;
    let dims = t.dims().to_vec();
    if dims.len() != 3 || dims[2] != 3 {
        return Err(bad(alloc::format!("has shape {dims:?}, expected [frames, points, 3]")));
    }
    let v: Vec<Vec<Vec<f32>>> = t
        .to_dtype(DType::F32)
        .and_then(|t| t.to_vec3())
        .map_err(|source| DataError::Candle { what: what.to_string(), source })?;
    let mut out = Vec::with_capacity(dims[0]);
    for (f, frame) in v.into_iter().enumerate() {
        let mut pts = Vec::with_capacity(dims[1]);
        for (i, p) in frame.into_iter().enumerate() {
            if !p.iter().all(|x| x.is_finite()) {
                return Err(bad(alloc::format!("has a non-finite value at frame {f}, point {i}")));
            }
            pts.push([p[0], p[1], p[2]]);
        }
        out.push(pts);
    }
    Ok(out)
}

/// Every value of `rows` (array `key` of `what`) is finite.
fn all_finite(rows: &[Vec<f32>], key: &'static str, what: &str) -> Result<(), DataError> {
    if rows.iter().flatten().any(|a| !a.is_finite()) {
        return Err(DataError::Invalid {
            what: what.to_string(),
            key,
            problem: "has non-finite values".into(),
        });
    }
    Ok(())
}

fn check_frame_steps(steps: &[usize], frames: usize, t: usize, what: &str) -> Result<(), DataError> {
    let bad = |problem: String| DataError::Invalid { what: what.to_string(), key: "frame_steps", problem };
    if steps.len() != frames {
        return Err(bad(alloc::format!("has {} entries for {frames} frames", steps.len())));
    }
    if steps.first().is_some_and(|&s| s != 0) || steps.last().is_some_and(|&s| s != t) {
        return Err(bad(alloc::format!(
            "must run from 0 to the {t} actions, has {:?}…{:?}",
            steps.first(),
            steps.last()
        )));
    }
    if let Some(i) = (1..steps.len()).find(|&i| steps[i] <= steps[i - 1]) {
        return Err(bad(alloc::format!("is not increasing at entry {i}")));
    }
    Ok(())
}

impl Trajectory {
    /// Read and validate the arrays of a trajectory; `what` names the source in errors.
    pub fn from_tensors(map: &HashMap<String, Tensor>, what: &str) -> Result<Self, DataError> {
        let get = |key: &'static str| map.get(key).ok_or(DataError::Missing { what: what.to_string(), key });
        let particles = points3(get("particles")?, what, "particles")?;
        let hand_points = points3(get("hand_points")?, what, "hand_points")?;
        let cand = |source| DataError::Candle { what: what.to_string(), source };
        let objects: Vec<u8> = nonempty(get("objects")?, what, "objects")?
            .to_dtype(DType::U8)
            .and_then(|t| t.to_vec1())
            .map_err(cand)?;
        let actions: Vec<Vec<f32>> = nonempty(get("actions")?, what, "actions")?
            .to_dtype(DType::F32)
            .and_then(|t| t.to_vec2())
            .map_err(cand)?;
        let n = particles.first().map_or(0, Vec::len);
        if objects.len() != n {
            return Err(DataError::Invalid {
                what: what.to_string(),
                key: "objects",
                problem: alloc::format!("has {} entries for {n} particles", objects.len()),
            });
        }
        if hand_points.len() != particles.len() {
            return Err(DataError::Invalid {
                what: what.to_string(),
                key: "hand_points",
                problem: alloc::format!(
                    "has {} frames, `particles` has {}",
                    hand_points.len(),
                    particles.len()
                ),
            });
        }
        let frame_steps: Vec<usize> = match map.get("frame_steps") {
            Some(t) => t
                .to_dtype(DType::I64)
                .and_then(|t| t.to_vec1::<i64>())
                .map_err(cand)?
                .into_iter()
                .map(|s| usize::try_from(s).unwrap_or(usize::MAX))
                .collect(),
            None => {
                if actions.len() + 1 != particles.len() {
                    return Err(DataError::Invalid {
                        what: what.to_string(),
                        key: "actions",
                        problem: alloc::format!(
                            "has {} steps for {} frames (expected frames − 1 without `frame_steps`)",
                            actions.len(),
                            particles.len()
                        ),
                    });
                }
                (0..particles.len()).collect()
            }
        };
        check_frame_steps(&frame_steps, particles.len(), actions.len(), what)?;
        all_finite(&actions, "actions", what)?;
        let proprio: Vec<Vec<f32>> = match map.get("proprio") {
            Some(t) => {
                nonempty(t, what, "proprio")?.to_dtype(DType::F32).and_then(|t| t.to_vec2()).map_err(cand)?
            }
            None => Vec::new(),
        };
        if !proprio.is_empty() && proprio.len() != actions.len() + 1 {
            return Err(DataError::Invalid {
                what: what.to_string(),
                key: "proprio",
                problem: alloc::format!(
                    "has {} rows for {} actions (expected actions + 1)",
                    proprio.len(),
                    actions.len()
                ),
            });
        }
        all_finite(&proprio, "proprio", what)?;
        Ok(Self { particles, objects, hand_points, frame_steps, actions, proprio })
    }

    /// Learning data of a recorded trajectory (the project's format): the stored particle frames, and
    /// per frame `per_hand` surface points of each hand, computed from the stored joint angles and
    /// base pose by forward kinematics and sampled as [`crate::task::Env::observe`] does (seed
    /// `seed`, stream per frame). The recorded collider poses must agree with the kinematics
    /// (within 1e-4), which checks the file against this hand model; `what` names it in errors.
    pub fn from_recording(
        rec: &crate::io::trajectory::Trajectory,
        per_hand: usize,
        seed: u64,
        what: &str,
    ) -> Result<Self, DataError> {
        use crate::hand::{CapsuleConvention, HandTask, Rig};
        let bad =
            |key: &'static str, problem: String| DataError::Invalid { what: what.to_string(), key, problem };
        let task = HandTask::by_name(&rec.meta.task)
            .map_err(|e| bad("meta", alloc::format!("task {:?}: {e}", rec.meta.task)))?;
        // The environment's default convention; trajectories do not record it (EnvParams::default).
        let rig = Rig::for_task(task, CapsuleConvention::Original);
        let shapes = rig.shapes();
        let t = rec.steps();
        let labels: Vec<u8> = alloc::vec![1; task.hands.len()];
        let mut hand_points = Vec::with_capacity(rec.frames.len());
        for (f, &step) in rec.frame_steps.iter().enumerate() {
            let hands = rec.hands.get(step).ok_or_else(|| {
                bad("qpos", alloc::format!("has no hand state for step {step} (frame {f})"))
            })?;
            if hands.len() != task.hands.len() {
                return Err(bad(
                    "qpos",
                    alloc::format!(
                        "has {} hands, task {} has {}",
                        hands.len(),
                        rec.meta.task,
                        task.hands.len()
                    ),
                ));
            }
            let poses = rig.colliders(hands);
            if let Some(stored) = rec.collider_poses.get(step) {
                for (c, (p, q)) in poses.iter().zip(stored).enumerate() {
                    let d = (p.position - glam::Vec3::new(q[0], q[1], q[2])).abs().max_element();
                    if d > 1e-4 {
                        return Err(bad(
                            "collider_poses",
                            alloc::format!(
                                "collider {c} at step {step} is {d} from the kinematics of `qpos`/`base`"
                            ),
                        ));
                    }
                }
            }
            let stream = seed.wrapping_mul(0x9e37_79b9_7f4a_7c15).wrapping_add(f as u64);
            let (pts, _) = crate::hand::observe::hand_points(&shapes, &poses, per_hand, &labels, stream);
            hand_points.push(pts.into_iter().map(|p| p.to_array()).collect());
        }
        let a = rec.action_dim.max(1);
        let actions: Vec<Vec<f32>> = rec.actions.chunks_exact(a).map(<[f32]>::to_vec).collect();
        check_frame_steps(&rec.frame_steps, rec.frames.len(), t, what)?;
        let proprio = if rec.hands.len() == t + 1 {
            rec.hands.iter().map(|h| crate::skill::proprioception(h)).collect()
        } else {
            Vec::new()
        };
        Ok(Self {
            particles: rec.frames.clone(),
            objects: rec.objects.clone(),
            hand_points,
            frame_steps: rec.frame_steps.clone(),
            actions,
            proprio,
        })
    }

    /// For every environment step `0..=T`, the index of the latest frame at or before it (the
    /// scene state a step sees when frames are stored every few steps).
    pub fn frame_of_step(&self) -> Vec<usize> {
        let t = self.actions.len();
        let mut out = Vec::with_capacity(t + 1);
        let mut f = 0;
        for s in 0..=t {
            while f + 1 < self.frame_steps.len() && self.frame_steps[f + 1] <= s {
                f += 1;
            }
            out.push(f);
        }
        out
    }

    /// Start steps of the samples of `skills` skills of `k` steps each: a start is a frame step and
    /// every skill boundary after it (start + i·k, i = 1..=skills) is a stored frame, so the
    /// dynamics targets are real frames; steps within a skill see the latest frame.
    pub fn skill_starts(&self, k: usize, skills: usize) -> Vec<usize> {
        let window = k * skills;
        self.frame_steps
            .iter()
            .copied()
            .filter(|&s| {
                s + window <= self.actions.len()
                    && (1..=skills).all(|i| self.frame_steps.binary_search(&(s + i * k)).is_ok())
            })
            .collect()
    }

    /// Read a trajectory from a `.npz` archive (the project's trajectory files) with the same keys
    /// and checks as [`Trajectory::from_tensors`]; `what` names the file in errors.
    pub fn from_npz(bytes: &[u8], what: &str) -> Result<Self, DataError> {
        let npz = crate::io::npz::Npz::read(bytes).map_err(|e| DataError::Invalid {
            what: what.to_string(),
            key: "archive",
            problem: e.to_string(),
        })?;
        let dev = Device::Cpu;
        let mut map = HashMap::new();
        for (key, rank) in [("particles", 3usize), ("hand_points", 3), ("actions", 2), ("proprio", 2)] {
            if key == "proprio" && !npz.arrays.contains_key(key) {
                continue;
            }
            let (v, shape) = npz.f32(key, &alloc::vec![None; rank]).map_err(|e| DataError::Invalid {
                what: what.to_string(),
                key,
                problem: e.to_string(),
            })?;
            let t = Tensor::from_vec(v, shape, &dev)
                .map_err(|source| DataError::Candle { what: what.to_string(), source })?;
            map.insert(key.to_string(), t);
        }
        let (v, shape) = npz.u8("objects", &[None]).map_err(|e| DataError::Invalid {
            what: what.to_string(),
            key: "objects",
            problem: e.to_string(),
        })?;
        let t = Tensor::from_vec(v, shape, &dev)
            .map_err(|source| DataError::Candle { what: what.to_string(), source })?;
        map.insert("objects".to_string(), t);
        if npz.arrays.contains_key("frame_steps") {
            let steps = npz
                .get("frame_steps", crate::io::npy::Dtype::I64, &[None])
                .and_then(|a| a.to_i64())
                .map_err(|e| DataError::Invalid {
                    what: what.to_string(),
                    key: "frame_steps",
                    problem: e.to_string(),
                })?;
            let n = steps.len();
            let t = Tensor::from_vec(steps, n, &dev)
                .map_err(|source| DataError::Candle { what: what.to_string(), source })?;
            map.insert("frame_steps".to_string(), t);
        }
        Self::from_tensors(&map, what)
    }

    /// The trajectory as a `.npz` archive (keys as [`Trajectory::from_npz`] reads them).
    pub fn to_npz(&self) -> Vec<u8> {
        let f = self.particles.len();
        let n = self.particles.first().map_or(0, Vec::len);
        let m = self.hand_points.first().map_or(0, Vec::len);
        let a = self.actions.first().map_or(0, Vec::len);
        let flat = |v: &Vec<Vec<[f32; 3]>>| {
            v.iter().flat_map(|p| p.iter().flat_map(|q| q.iter().copied())).collect::<Vec<f32>>()
        };
        let acts: Vec<f32> = self.actions.iter().flatten().copied().collect();
        let mut w = crate::io::npz::NpzWriter::new();
        w.f32("particles", &[f, n, 3], &flat(&self.particles))
            .f32("hand_points", &[f, m, 3], &flat(&self.hand_points))
            .u8("objects", &[n], &self.objects)
            .f32("actions", &[self.actions.len(), a], &acts);
        let steps: Vec<i64> = self.frame_steps.iter().map(|&s| s as i64).collect();
        w.add("frame_steps", &crate::io::npy::Array::from_i64(&[steps.len()], &steps));
        if !self.proprio.is_empty() {
            let p = self.proprio[0].len();
            let v: Vec<f32> = self.proprio.iter().flatten().copied().collect();
            w.f32("proprio", &[self.proprio.len(), p], &v);
        }
        w.finish()
    }

    /// The arrays of this trajectory under the format's keys.
    pub fn to_tensors(&self) -> candle_core::Result<HashMap<String, Tensor>> {
        let dev = Device::Cpu;
        let f = self.particles.len();
        let n = self.particles.first().map_or(0, Vec::len);
        let m = self.hand_points.first().map_or(0, Vec::len);
        let a = self.actions.first().map_or(0, Vec::len);
        let flat = |v: &Vec<Vec<[f32; 3]>>| {
            v.iter().flat_map(|p| p.iter().flat_map(|q| q.iter().copied())).collect::<Vec<f32>>()
        };
        let mut out = HashMap::new();
        out.insert("particles".to_string(), Tensor::from_vec(flat(&self.particles), (f, n, 3), &dev)?);
        out.insert("hand_points".to_string(), Tensor::from_vec(flat(&self.hand_points), (f, m, 3), &dev)?);
        out.insert("objects".to_string(), Tensor::from_vec(self.objects.clone(), n, &dev)?);
        let acts: Vec<f32> = self.actions.iter().flatten().copied().collect();
        out.insert("actions".to_string(), Tensor::from_vec(acts, (self.actions.len(), a), &dev)?);
        let steps: Vec<i64> = self.frame_steps.iter().map(|&s| s as i64).collect();
        out.insert("frame_steps".to_string(), Tensor::from_vec(steps, f, &dev)?);
        if !self.proprio.is_empty() {
            let p = self.proprio[0].len();
            let v: Vec<f32> = self.proprio.iter().flatten().copied().collect();
            out.insert("proprio".to_string(), Tensor::from_vec(v, (self.proprio.len(), p), &dev)?);
        }
        Ok(out)
    }

    /// Number of frames.
    pub fn frames(&self) -> usize {
        self.particles.len()
    }
}

/// Parameters of the synthetic trajectories.
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct SyntheticConfig {
    /// Object particles (sampled uniformly in a random box, cylinder or ball). Default 2000.
    pub particles: usize,
    /// Hand points (uniform in a ball). Default 400.
    pub hand_points: usize,
    /// Radius of the ball-shaped "hand", sim units. Default 0.06.
    pub hand_radius: f32,
    /// Frames per trajectory (actions = frames − 1). Default 51 (50 steps = 5 skills of 10).
    pub frames: usize,
    /// Steps for which the commanded velocity stays constant (a "skill"). Default 10.
    pub segment: usize,
    /// Hand displacement per step for an action of norm 1, sim units. Default 0.01.
    pub step_length: f32,
}

impl Default for SyntheticConfig {
    fn default() -> Self {
        Self {
            particles: 2000,
            hand_points: 400,
            hand_radius: 0.06,
            frames: 51,
            segment: 10,
            step_length: 0.01,
        }
    }
}

/// A synthetic demonstration: a ball "hand" moves with velocity actions (3-D, each component in
/// [−1, 1], one random direction per segment aimed roughly at the object) and plastically pushes the
/// particles it overlaps onto its surface; particles stay above the floor y = 0.
pub fn synthetic_trajectory(cfg: &SyntheticConfig, rng: &mut Pcg32) -> Trajectory {
    let c = [rng.range_f32(0.35, 0.65), 0.0, rng.range_f32(0.35, 0.65)];
    let solid = match rng.below(3) {
        0 => {
            let s = [rng.range_f32(0.12, 0.3), rng.range_f32(0.04, 0.12), rng.range_f32(0.12, 0.3)];
            Solid::Box { center: [c[0], 0.5 * s[1], c[2]], size: s }
        }
        1 => {
            let hh = rng.range_f32(0.02, 0.06);
            Solid::Cylinder { center: [c[0], hh, c[2]], radius: rng.range_f32(0.06, 0.15), half_height: hh }
        }
        _ => {
            let r = rng.range_f32(0.05, 0.12);
            Solid::Sphere { center: [c[0], r, c[2]], radius: r }
        }
    };
    let mut parts: Vec<[f32; 3]> =
        solid.sample(cfg.particles, rng).into_iter().map(|p| p.to_array()).collect();
    let ball = Solid::Sphere { center: [0.0; 3], radius: cfg.hand_radius };
    let local: Vec<[f32; 3]> = ball.sample(cfg.hand_points, rng).into_iter().map(|p| p.to_array()).collect();
    let mut hand =
        [c[0] + rng.range_f32(-0.15, 0.15), rng.range_f32(0.2, 0.3), c[2] + rng.range_f32(-0.15, 0.15)];
    let (mut particles, mut hand_points, mut actions) = (Vec::new(), Vec::new(), Vec::new());
    let place =
        |h: [f32; 3]| local.iter().map(|q| [q[0] + h[0], q[1] + h[1], q[2] + h[2]]).collect::<Vec<_>>();
    let mut vel = [0f32; 3];
    for f in 0..cfg.frames {
        particles.push(parts.clone());
        hand_points.push(place(hand));
        if f + 1 == cfg.frames {
            break;
        }
        if f % cfg.segment.max(1) == 0 {
            // Aim at a random point on top of the object, with noise.
            let t =
                [c[0] + rng.range_f32(-0.1, 0.1), rng.range_f32(0.0, 0.1), c[2] + rng.range_f32(-0.1, 0.1)];
            for k in 0..3 {
                vel[k] = ((t[k] - hand[k]) / (cfg.step_length * cfg.segment as f32)
                    + rng.range_f32(-0.3, 0.3))
                .clamp(-1.0, 1.0);
            }
        }
        actions.push(vel.to_vec());
        for k in 0..3 {
            hand[k] = (hand[k] + cfg.step_length * vel[k]).clamp(0.05, 0.95);
        }
        hand[1] = hand[1].max(0.5 * cfg.hand_radius);
        for p in &mut parts {
            let d = [p[0] - hand[0], p[1] - hand[1], p[2] - hand[2]];
            let l = (d[0] * d[0] + d[1] * d[1] + d[2] * d[2]).sqrt();
            if l < cfg.hand_radius {
                let s = if l > 1e-6 { cfg.hand_radius / l } else { 1.0 };
                let dir = if l > 1e-6 { d } else { [0.0, 1.0, 0.0] };
                let s = if l > 1e-6 { s } else { cfg.hand_radius };
                for k in 0..3 {
                    p[k] = hand[k] + dir[k] * s;
                }
            }
            p[1] = p[1].max(0.0);
        }
    }
    let frame_steps = (0..particles.len()).collect();
    Trajectory {
        particles,
        objects: alloc::vec![0; cfg.particles],
        hand_points,
        frame_steps,
        actions,
        proprio: Vec::new(),
    }
}

/// How occupancy samples are drawn from a frame.
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct OccupancyConfig {
    /// Object points fed to the encoder (sampled from the particles). Default 512.
    pub object_points: usize,
    /// Hand points fed to the encoder. Default 128.
    pub hand_points: usize,
    /// Query points per sample (the original: 3000). Default 1024.
    pub queries: usize,
    /// A query is inside an object (or hand) when a particle (hand point) lies within this distance,
    /// sim units. Default 0.02.
    pub occupied_radius: f32,
    /// Standard deviation of the near-surface offsets (truncated at 2σ), sim units. Default 0.03.
    pub sigma: f32,
}

impl Default for OccupancyConfig {
    fn default() -> Self {
        Self { object_points: 512, hand_points: 128, queries: 1024, occupied_radius: 0.02, sigma: 0.03 }
    }
}

/// One labelled frame: the encoder's input points and the decoder's queries.
#[derive(Clone, Debug, PartialEq)]
pub struct OccupancySample {
    /// Input points (objects first, then hands).
    pub points: Vec<[f32; 3]>,
    /// Per input point: 0 object, 1 hand.
    pub labels: Vec<u8>,
    /// Query points.
    pub queries: Vec<[f32; 3]>,
    /// Class of each query: [`FREE`], [`OBJECT`] or [`HAND`].
    pub query_labels: Vec<u32>,
}

/// A uniform hash grid for "is any point within r" queries.
struct PointGrid {
    cell: f32,
    map: HashMap<(i32, i32, i32), Vec<[f32; 3]>>,
}

impl PointGrid {
    fn new(points: &[[f32; 3]], cell: f32) -> Self {
        let mut map: HashMap<(i32, i32, i32), Vec<[f32; 3]>> = HashMap::new();
        for p in points {
            map.entry(Self::key(p, cell)).or_default().push(*p);
        }
        Self { cell, map }
    }
    fn key(p: &[f32; 3], cell: f32) -> (i32, i32, i32) {
        ((p[0] / cell).floor() as i32, (p[1] / cell).floor() as i32, (p[2] / cell).floor() as i32)
    }
    fn any_within(&self, q: &[f32; 3], r: f32) -> bool {
        let (i, j, k) = Self::key(q, self.cell);
        for di in -1..=1 {
            for dj in -1..=1 {
                for dk in -1..=1 {
                    if let Some(v) = self.map.get(&(i + di, j + dj, k + dk)) {
                        if v.iter().any(|p| {
                            let d = [p[0] - q[0], p[1] - q[1], p[2] - q[2]];
                            d[0] * d[0] + d[1] * d[1] + d[2] * d[2] <= r * r
                        }) {
                            return true;
                        }
                    }
                }
            }
        }
        false
    }
}

fn pick(points: &[[f32; 3]], n: usize, rng: &mut Pcg32) -> Vec<[f32; 3]> {
    (0..n).map(|_| points[rng.below(points.len() as u32) as usize]).collect()
}

fn truncated_normal(sigma: f32, rng: &mut Pcg32) -> f32 {
    loop {
        let x = rng.normal_f32();
        if x.abs() <= 2.0 {
            return sigma * x;
        }
    }
}

/// Labelled occupancy sample of one frame: queries are ½ object particles + truncated-normal offsets,
/// ¼ hand points + offsets, ¼ uniform in the unit cube; labels from the nearest-point rule (hand wins
/// over object where both are near).
pub fn occupancy_sample(
    particles: &[[f32; 3]],
    hand: &[[f32; 3]],
    cfg: &OccupancyConfig,
    rng: &mut Pcg32,
) -> OccupancySample {
    let mut points = pick(particles, cfg.object_points, rng);
    points.extend(pick(hand, cfg.hand_points, rng));
    let mut labels = alloc::vec![0u8; cfg.object_points];
    labels.extend(core::iter::repeat_n(1u8, cfg.hand_points));
    let obj = PointGrid::new(particles, cfg.occupied_radius);
    let hnd = PointGrid::new(hand, cfg.occupied_radius);
    let mut queries = Vec::with_capacity(cfg.queries);
    let mut query_labels = Vec::with_capacity(cfg.queries);
    for i in 0..cfg.queries {
        let q = match i % 4 {
            0 | 1 => {
                let p = particles[rng.below(particles.len() as u32) as usize];
                [
                    p[0] + truncated_normal(cfg.sigma, rng),
                    p[1] + truncated_normal(cfg.sigma, rng),
                    p[2] + truncated_normal(cfg.sigma, rng),
                ]
            }
            2 => {
                let p = hand[rng.below(hand.len() as u32) as usize];
                [
                    p[0] + truncated_normal(cfg.sigma, rng),
                    p[1] + truncated_normal(cfg.sigma, rng),
                    p[2] + truncated_normal(cfg.sigma, rng),
                ]
            }
            _ => [rng.uniform_f32(), rng.uniform_f32(), rng.uniform_f32()],
        };
        let q = [q[0].clamp(0.0, 1.0), q[1].clamp(0.0, 1.0), q[2].clamp(0.0, 1.0)];
        let label = if hnd.any_within(&q, cfg.occupied_radius) {
            HAND
        } else if obj.any_within(&q, cfg.occupied_radius) {
            OBJECT
        } else {
            FREE
        };
        queries.push(q);
        query_labels.push(label);
    }
    OccupancySample { points, labels, queries, query_labels }
}

/// A set of occupancy samples of equal sizes, storable as one `.safetensors` file (the cache).
#[derive(Clone, Debug, Default, PartialEq)]
pub struct OccupancySet {
    /// The samples.
    pub samples: Vec<OccupancySample>,
}

impl OccupancySet {
    /// As tensors: `points` `[S, P, 3]`, `labels` `[S, P]` u8, `queries` `[S, Q, 3]`, `query_labels`
    /// `[S, Q]` u8.
    pub fn to_tensors(&self) -> candle_core::Result<HashMap<String, Tensor>> {
        let dev = Device::Cpu;
        let s = self.samples.len();
        let p = self.samples.first().map_or(0, |x| x.points.len());
        let q = self.samples.first().map_or(0, |x| x.queries.len());
        let mut m = HashMap::new();
        let pts: Vec<f32> = self.samples.iter().flat_map(|x| x.points.iter().flatten().copied()).collect();
        let lbs: Vec<u8> = self.samples.iter().flat_map(|x| x.labels.iter().copied()).collect();
        let qs: Vec<f32> = self.samples.iter().flat_map(|x| x.queries.iter().flatten().copied()).collect();
        let ql: Vec<u8> = self.samples.iter().flat_map(|x| x.query_labels.iter().map(|&l| l as u8)).collect();
        m.insert("points".to_string(), Tensor::from_vec(pts, (s, p, 3), &dev)?);
        m.insert("labels".to_string(), Tensor::from_vec(lbs, (s, p), &dev)?);
        m.insert("queries".to_string(), Tensor::from_vec(qs, (s, q, 3), &dev)?);
        m.insert("query_labels".to_string(), Tensor::from_vec(ql, (s, q), &dev)?);
        Ok(m)
    }

    /// Read back what [`OccupancySet::to_tensors`] wrote, validating shapes and label ranges.
    pub fn from_tensors(m: &HashMap<String, Tensor>, what: &str) -> Result<Self, DataError> {
        let get = |key: &'static str| m.get(key).ok_or(DataError::Missing { what: what.to_string(), key });
        let cand = |source| DataError::Candle { what: what.to_string(), source };
        let get = |key: &'static str| get(key).and_then(|t| nonempty(t, what, key));
        let points = get("points")?.to_dtype(DType::F32).and_then(|t| t.to_vec3::<f32>()).map_err(cand)?;
        let labels = get("labels")?.to_vec2::<u8>().map_err(cand)?;
        let queries = get("queries")?.to_dtype(DType::F32).and_then(|t| t.to_vec3::<f32>()).map_err(cand)?;
        let query_labels = get("query_labels")?.to_vec2::<u8>().map_err(cand)?;
        if labels.len() != points.len() || queries.len() != points.len() || query_labels.len() != points.len()
        {
            return Err(DataError::Invalid {
                what: what.to_string(),
                key: "labels",
                problem: "sample counts differ".into(),
            });
        }
        if query_labels.iter().flatten().any(|&l| u32::from(l) > HAND) {
            return Err(DataError::Invalid {
                what: what.to_string(),
                key: "query_labels",
                problem: "has a class above 2".into(),
            });
        }
        let v3 = |v: Vec<Vec<f32>>| v.into_iter().map(|p| [p[0], p[1], p[2]]).collect::<Vec<_>>();
        let samples = points
            .into_iter()
            .zip(labels)
            .zip(queries.into_iter().zip(query_labels))
            .map(|((p, l), (q, ql))| OccupancySample {
                points: v3(p),
                labels: l,
                queries: v3(q),
                query_labels: ql.into_iter().map(u32::from).collect(),
            })
            .collect();
        Ok(Self { samples })
    }

    /// Occupancy samples of every frame of `trajs` (one per frame), drawn with `rng`.
    pub fn from_trajectories(trajs: &[Trajectory], cfg: &OccupancyConfig, rng: &mut Pcg32) -> Self {
        let mut samples = Vec::new();
        for t in trajs {
            for (parts, hand) in t.particles.iter().zip(&t.hand_points) {
                samples.push(occupancy_sample(parts, hand, cfg, rng));
            }
        }
        Self { samples }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn an_empty_dimension_is_refused_before_it_is_unpacked() {
        // (2^32, 0) holds no values; unpacked it would be 4 billion empty rows (a fuzzer finding).
        let npy = |shape: &str| {
            let h = alloc::format!("{{'descr': '<f4', 'fortran_order': False, 'shape': {shape}, }}");
            let mut b = b"\x93NUMPY\x01\x00".to_vec();
            b.extend_from_slice(&(h.len() as u16).to_le_bytes());
            b.extend_from_slice(h.as_bytes());
            b
        };
        let mut t = Trajectory {
            particles: alloc::vec![alloc::vec![[0.0; 3]; 2]; 3],
            objects: alloc::vec![0; 2],
            hand_points: alloc::vec![alloc::vec![[0.0; 3]; 1]; 3],
            frame_steps: alloc::vec![0, 1, 2],
            actions: alloc::vec![alloc::vec![0.0; 2]; 2],
            proprio: Vec::new(),
        };
        assert!(Trajectory::from_npz(&t.to_npz(), "ok.npz").is_ok());
        t.proprio = alloc::vec![alloc::vec![0.0; 1]; 3];
        let good = crate::io::npz::Npz::read(&t.to_npz()).unwrap();
        for key in ["actions", "proprio"] {
            let mut w = crate::io::npz::NpzWriter::new();
            for (name, a) in &good.arrays {
                if name == key {
                    w.add_raw(name, npy("(4294967296, 0)"));
                } else {
                    w.add(name, a);
                }
            }
            let e = Trajectory::from_npz(&w.finish(), "empty.npz").unwrap_err().to_string();
            assert!(e.contains(key) && e.contains("at least 1"), "{e}");
        }
    }

    #[test]
    fn synthetic_trajectories_are_valid_and_round_trip_through_tensors() {
        let cfg = SyntheticConfig { particles: 300, hand_points: 50, ..Default::default() };
        let t = synthetic_trajectory(&cfg, &mut Pcg32::new(5, 0));
        assert_eq!(t.frames(), 51);
        assert_eq!(t.actions.len(), 50);
        let back = Trajectory::from_tensors(&t.to_tensors().unwrap(), "test").unwrap();
        assert_eq!(back, t);
        assert_eq!(Trajectory::from_npz(&t.to_npz(), "test.npz").unwrap(), t);
        // The hand moved and pushed particles: the last frame differs from the first.
        assert_ne!(t.particles[0], t.particles[50]);
        assert_ne!(t.hand_points[0], t.hand_points[50]);
        let mut m = t.to_tensors().unwrap();
        m.insert("actions".into(), Tensor::zeros((3, 3), DType::F32, &Device::Cpu).unwrap());
        let e = Trajectory::from_tensors(&m, "x.safetensors").unwrap_err().to_string();
        assert!(e.contains("frame_steps") && e.contains("0 to the 3 actions"), "{e}");
        m.remove("frame_steps");
        let e = Trajectory::from_tensors(&m, "x.safetensors").unwrap_err().to_string();
        assert!(e.contains("actions") && e.contains("3 steps for 51 frames"), "{e}");
    }

    #[test]
    fn occupancy_labels_follow_the_nearest_point_rule() {
        let cfg = SyntheticConfig { particles: 800, hand_points: 200, frames: 2, ..Default::default() };
        let t = synthetic_trajectory(&cfg, &mut Pcg32::new(6, 0));
        let oc = OccupancyConfig { queries: 400, ..Default::default() };
        let s = occupancy_sample(&t.particles[0], &t.hand_points[0], &oc, &mut Pcg32::new(7, 0));
        let r2 = oc.occupied_radius * oc.occupied_radius;
        let near = |q: &[f32; 3], pts: &[[f32; 3]]| {
            pts.iter().any(|p| (0..3).map(|k| (p[k] - q[k]).powi(2)).sum::<f32>() <= r2)
        };
        for (q, &l) in s.queries.iter().zip(&s.query_labels) {
            let want = if near(q, &t.hand_points[0]) {
                HAND
            } else if near(q, &t.particles[0]) {
                OBJECT
            } else {
                FREE
            };
            assert_eq!(l, want, "query {q:?}");
        }
        for class in [FREE, OBJECT, HAND] {
            assert!(s.query_labels.contains(&class), "class {class} absent");
        }
        let set = OccupancySet { samples: alloc::vec![s] };
        assert_eq!(OccupancySet::from_tensors(&set.to_tensors().unwrap(), "t").unwrap(), set);
    }

    #[test]
    fn recorded_trajectories_get_hand_points_on_the_kinematic_hand_of_each_frame() {
        use crate::io::trajectory::{Recorder, Source};
        use crate::task::{Env, EnvParams, TaskKind};
        let params = EnvParams { particles_per_object: Some(200), ..Default::default() };
        let mut env = Env::<64>::new(TaskKind::Folding, params).unwrap();
        let mut rec = Recorder::new(&env, "front", 0, Source::Scripted, serde_json::json!({}), 5);
        for i in 0..12 {
            let a: Vec<f32> = (0..env.action_dim()).map(|j| (((i + j) % 3) as f32 - 1.0) * 0.5).collect();
            env.step(&a).unwrap();
            rec.record(&env, &a);
        }
        let rec = rec.finish(&env);
        let t = Trajectory::from_recording(&rec, 100, 3, "rec").unwrap();
        assert_eq!(t.frame_steps, [0, 5, 10, 12]);
        assert_eq!(t.actions.len(), 12);
        assert_eq!(t.frame_of_step(), [0, 0, 0, 0, 0, 1, 1, 1, 1, 1, 2, 2, 3]);
        assert_eq!(t.skill_starts(5, 2), [0]);
        assert_eq!(t.skill_starts(5, 1), [0, 5]);
        // The last frame's points lie on the surface of the hand as the environment holds it.
        let shapes = env.collider_shapes();
        let poses = env.colliders_world();
        for p in &t.hand_points[3] {
            let d = shapes
                .iter()
                .zip(&poses)
                .map(|(s, q)| s.sdf(q.inverse_transform_point(glam::Vec3::from_array(*p))))
                .fold(f32::INFINITY, f32::min);
            assert!(d.abs() < 1e-4, "hand point {p:?} is {d} off the hand");
        }
        assert_ne!(t.hand_points[0], t.hand_points[3]);
        // Proprioception before every step and after the last: the final row is the env's hands.
        assert_eq!(t.proprio.len(), 13);
        assert_eq!(t.proprio[12], crate::skill::proprioception(env.hands()));
        assert_eq!(t.proprio[0].len(), crate::skill::PROPRIO_PER_HAND);
        assert_ne!(t.proprio[0], t.proprio[12]);
        assert_eq!(Trajectory::from_npz(&t.to_npz(), "t.npz").unwrap(), t);
        assert_eq!(Trajectory::from_tensors(&t.to_tensors().unwrap(), "t").unwrap(), t);
        let mut short = t.clone();
        short.proprio.pop();
        let e = Trajectory::from_npz(&short.to_npz(), "short.npz").unwrap_err().to_string();
        assert!(e.contains("proprio") && e.contains("short.npz"), "{e}");
        let mut nan = t.clone();
        nan.proprio[4][2] = f32::NAN;
        let e = Trajectory::from_npz(&nan.to_npz(), "nan.npz").unwrap_err().to_string();
        assert!(e.contains("proprio") && e.contains("non-finite"), "{e}");
        let mut nan = t.clone();
        nan.actions[3][0] = f32::INFINITY;
        let e = Trajectory::from_npz(&nan.to_npz(), "nan.npz").unwrap_err().to_string();
        assert!(e.contains("actions") && e.contains("non-finite"), "{e}");
        // A file whose collider poses disagree with its joint angles is refused, naming the array.
        let mut bad = rec.clone();
        bad.collider_poses[5][0][0] += 0.01;
        let e = Trajectory::from_recording(&bad, 100, 3, "bad.npz").unwrap_err().to_string();
        assert!(e.contains("bad.npz") && e.contains("collider_poses") && e.contains("step 5"), "{e}");
    }
}
