//! `dexdeform.Env`: the core's task environment ([`dexdeform_core::task::Env`] on the 64³ grid) as a
//! Python class. Every call forwards to the core; stepping, resetting, scoring and rendering release
//! the GIL, so other Python threads run meanwhile.

use dexdeform_core::geom::{Pose, Shape};
use dexdeform_core::hand::HandError;
use dexdeform_core::render::{self, Camera, Scene};
use dexdeform_core::task::trajopt::{self, Objective, TrajOptParams};
use dexdeform_core::task::{demo, Env as CoreEnv, EnvParams, EnvState as CoreEnvState, TaskKind};
use glam::Vec3;
use numpy::{PyArray1, PyArray2, PyArray3};
use pyo3::exceptions::PyValueError;
use pyo3::prelude::*;

use crate::convert::{matrix_out, points_arg, points_out, tensor3_out, value_error, vector_arg, vector_out};

/// The grid resolution of every task (the paper's 64³).
pub const GRID: usize = 64;

/// The task called `name`, or the core's error for an unknown one.
pub fn task_kind(name: &str) -> PyResult<TaskKind> {
    TaskKind::from_name(name).ok_or_else(|| value_error(HandError::UnknownTask(name.to_string())))
}

/// `variant` as one of `kind`'s variants (`None`: the task's first), or an error naming the valid ones.
pub fn task_variant(kind: TaskKind, variant: Option<&str>) -> PyResult<&'static str> {
    let Some(v) = variant else { return Ok(kind.variants()[0]) };
    kind.variants().iter().copied().find(|x| *x == v).ok_or_else(|| {
        PyValueError::new_err(format!(
            "task {} has no variant {v:?} (variants: {})",
            kind.name(),
            kind.variants().join(", ")
        ))
    })
}

/// The camera of a task's renders (the CLI's: `native/src/cmd/traj.rs`, `camera_for`): beside the
/// table from +x and above; raised for Flip, from beyond the rope for Wrap, from above for Bun.
fn camera_for(kind: TaskKind) -> Camera {
    match kind {
        TaskKind::Bun => {
            Camera { eye: Vec3::new(0.5, 0.85, 0.25), target: Vec3::new(0.5, 0.08, 0.6), fov_y: 0.5 }
        }
        TaskKind::Flip => {
            Camera { eye: Vec3::new(1.25, 0.8, 0.25), target: Vec3::new(0.5, 0.38, 0.55), fov_y: 0.75 }
        }
        TaskKind::Wrap => {
            Camera { eye: Vec3::new(0.85, 0.6, 1.25), target: Vec3::new(0.5, 0.1, 0.5), fov_y: 0.75 }
        }
        _ => Camera { eye: Vec3::new(1.2, 0.55, 0.2), target: Vec3::new(0.5, 0.08, 0.58), fov_y: 0.75 },
    }
}

/// A saved episode state (particles, hands, step index) of an :class:`Env`, for branching:
/// ``s = env.get_state(); ...; env.set_state(s)`` continues bit for bit from where ``s`` was taken.
#[pyclass(module = "dexdeform._core", name = "EnvState", frozen)]
pub struct PyEnvState {
    inner: CoreEnvState,
}

#[pymethods]
impl PyEnvState {
    /// Environment steps taken when the state was saved.
    #[getter]
    fn step_index(&self) -> usize {
        self.inner.step
    }

    /// Particle positions of the saved state, ``(n, 3)`` float32 (metres).
    fn particles<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray2<f32>> {
        points_out(py, &self.inner.particles.x)
    }

    fn __repr__(&self) -> String {
        format!("EnvState(step_index={}, particles={})", self.inner.step, self.inner.particles.x.len())
    }
}

/// A DexDeform task on the 64³ MLS-MPM grid with its Shadow hand(s): the core's environment.
///
/// ``Env(task, variant=None, particles_per_object=None, seed=0, score_points=1000)``: ``task`` one of
/// ``folding, rope, bun, dumpling, wrap, flip``; ``variant`` one of the task's (Folding: ``front,
/// back, left, right``; the others ``default``; ``None``: the first); ``particles_per_object``
/// ``None`` keeps the task's counts (10,000 per object; Flip 5,000; Wrap's ball 3,333);
/// ``score_points`` the points per cloud of the reward's Sinkhorn score (seeded subsample; 0 = all).
/// The scene is reset with ``seed``. Errors (an unknown task, a NaN action, a simulation failure)
/// raise ``ValueError`` with the core's message.
#[pyclass(module = "dexdeform._core", name = "Env")]
pub struct PyEnv {
    inner: CoreEnv<GRID>,
    kind: TaskKind,
    variant: &'static str,
    seed: u64,
}

#[pymethods]
impl PyEnv {
    #[new]
    #[pyo3(signature = (task, variant=None, particles_per_object=None, seed=0, score_points=1000))]
    fn new(
        py: Python<'_>,
        task: &str,
        variant: Option<&str>,
        particles_per_object: Option<usize>,
        seed: u64,
        score_points: usize,
    ) -> PyResult<Self> {
        let kind = task_kind(task)?;
        let variant = task_variant(kind, variant)?;
        let params = EnvParams { particles_per_object, score_points, ..EnvParams::default() };
        let inner = py
            .detach(|| {
                let mut env = CoreEnv::<GRID>::new(kind, params)?;
                env.reset(seed)?;
                Ok::<_, dexdeform_core::task::EnvError>(env)
            })
            .map_err(value_error)?;
        Ok(Self { inner, kind, variant, seed })
    }

    /// Start a new episode: particles sampled with ``seed`` (``None``: the last seed used), hands at
    /// their initial pose, step 0. The goal, if any, is kept.
    #[pyo3(signature = (seed=None))]
    fn reset(&mut self, py: Python<'_>, seed: Option<u64>) -> PyResult<()> {
        let seed = seed.unwrap_or(self.seed);
        let inner = &mut self.inner;
        py.detach(|| inner.reset(seed)).map_err(value_error)?;
        self.seed = seed;
        Ok(())
    }

    /// Take one environment step (``action_dim`` values; the controller clamps them to [−1, 1]).
    /// Returns ``(reward, done)``: the decrease of the Sinkhorn score to the goal since the previous
    /// step (0.0 without a goal) and whether the horizon is reached.
    fn step(&mut self, py: Python<'_>, action: &Bound<'_, PyAny>) -> PyResult<(f64, bool)> {
        let a = vector_arg(action, "action")?;
        let inner = &mut self.inner;
        let s = py.detach(|| inner.step(&a)).map_err(value_error)?;
        Ok((s.reward, s.done))
    }

    /// Take several steps: ``actions`` is ``(k, action_dim)``; returns the ``k`` rewards. Stops with
    /// ``ValueError`` at the first failing step (the steps before it stay taken).
    fn step_many<'py>(
        &mut self,
        py: Python<'py>,
        actions: &Bound<'py, PyAny>,
    ) -> PyResult<Bound<'py, PyArray1<f64>>> {
        let np = py.import("numpy")?;
        let a = np.call_method1("ascontiguousarray", (actions, "float32"))?;
        let shape: Vec<usize> = a.getattr("shape")?.extract()?;
        let dim = self.inner.action_dim();
        if shape.len() != 2 || shape[1] != dim {
            return Err(PyValueError::new_err(format!("actions: expected shape (k, {dim}), got {shape:?}")));
        }
        let flat = vector_arg(&a.call_method0("ravel")?, "actions")?;
        let inner = &mut self.inner;
        let rewards = py
            .detach(|| {
                flat.chunks(dim).map(|x| inner.step(x).map(|s| s.reward)).collect::<Result<Vec<_>, _>>()
            })
            .map_err(value_error)?;
        Ok(vector_out(py, rewards))
    }

    /// Particle positions now, ``(n, 3)`` float32, metres (a copy).
    fn particles<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray2<f32>> {
        points_out(py, self.inner.particles())
    }

    /// Particle velocities now, ``(n, 3)`` float32, metres per second (a copy).
    fn velocities<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray2<f32>> {
        points_out(py, &self.inner.particle_state().v)
    }

    /// Particle positions at the last reset, ``(n, 3)`` float32.
    fn initial_particles<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray2<f32>> {
        points_out(py, self.inner.initial_particles())
    }

    /// Object id of every particle, ``(n,)`` uint8.
    fn objects<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray1<u8>> {
        vector_out(py, self.inner.objects().to_vec())
    }

    /// The point-cloud observation: every particle (label = object id) and ``hand_points`` points on
    /// each hand's collider surfaces (label = 200 + hand index), sampled with ``seed`` (the same seed
    /// gives the same points on the hand's surface every step). Returns ``(points (m, 3) float32,
    /// labels (m,) uint8)``.
    #[pyo3(signature = (hand_points=0, seed=0))]
    fn observe<'py>(
        &self,
        py: Python<'py>,
        hand_points: usize,
        seed: u64,
    ) -> (Bound<'py, PyArray2<f32>>, Bound<'py, PyArray1<u8>>) {
        let inner = &self.inner;
        let obs = py.detach(|| inner.observe(hand_points, seed));
        (points_out(py, &obs.points), vector_out(py, obs.labels))
    }

    /// The partial observation of four virtual depth cameras around the table at ``resolution²``
    /// pixels each (the paper's appendix): ``(points, labels)`` as :meth:`observe`.
    #[pyo3(signature = (resolution=64))]
    fn observe_partial<'py>(
        &self,
        py: Python<'py>,
        resolution: usize,
    ) -> (Bound<'py, PyArray2<f32>>, Bound<'py, PyArray1<u8>>) {
        let inner = &self.inner;
        let obs = py.detach(|| inner.observe_partial(resolution));
        (points_out(py, &obs.points), vector_out(py, obs.labels))
    }

    /// Set the goal shape (``(m, 3)`` points, metres) the reward and :meth:`score` compare against;
    /// ``None`` clears it.
    fn set_goal(&mut self, py: Python<'_>, goal: Option<&Bound<'_, PyAny>>) -> PyResult<()> {
        let g = goal.map(|g| points_arg(g, "goal")).transpose()?;
        if let Some(g) = &g {
            if g.is_empty() {
                return Err(PyValueError::new_err("goal: the cloud has no points"));
            }
        }
        let inner = &mut self.inner;
        py.detach(|| inner.set_goal(g)).map_err(value_error)
    }

    /// The goal, ``(m, 3)`` float32, or ``None``.
    fn goal<'py>(&self, py: Python<'py>) -> Option<Bound<'py, PyArray2<f32>>> {
        self.inner.goal().map(|g| points_out(py, g))
    }

    /// The shape the task's scripted demonstrator intends, computed from the particles of the last
    /// reset (``(n, 3)`` float32): the task's own goal.
    fn intended_goal<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyArray2<f32>>> {
        let g = demo::goal(self.kind, self.variant, self.inner.initial_particles()).ok_or_else(|| {
            PyValueError::new_err(format!("no intended shape for {} / {}", self.kind.name(), self.variant))
        })?;
        Ok(points_out(py, &g))
    }

    /// The Sinkhorn score between the particles and the goal (seeded subsamples of ``score_points``
    /// points per cloud, all when 0); 0.0 without a goal.
    fn score(&self, py: Python<'_>) -> PyResult<f64> {
        let inner = &self.inner;
        py.detach(|| inner.score()).map_err(value_error)
    }

    /// The loss of an episode and its gradient with respect to the actions, through the
    /// differentiable simulator (the core's ``trajopt::loss_and_gradient``: what each iteration of
    /// ``dexdeform trajopt`` computes before its Adam step, bit for bit).
    ///
    /// ``actions``: ``(k, action_dim)``, run from the environment's current state (used as given; the
    /// controller clamps each to [−1, 1], and the gradient of an entry outside is 0). ``goal``: ``(m, 3)``
    /// points (``None``: the goal set with :meth:`set_goal`). ``loss``: ``"sinkhorn"`` — the score
    /// on the final particles, seeded subsamples of ``points`` particles and goal points (the
    /// CLI's 3,000), envelope gradient — or ``"shape"`` (PlasticineLab's grid density + SDF loss).
    /// ``contact``: weight of the fingertip contact term (loss per metre of mean fingertip-to-dough
    /// gap over the episode; 0 = off; the CLI's default 1). Returns ``(loss, grad)``: the loss
    /// (objective + contact term, float) and ``dloss/dactions``, float32 of the actions' shape. The
    /// environment's episode (particles, hands, step index) is left as it was. Releases the GIL.
    #[pyo3(signature = (actions, goal=None, loss="sinkhorn", points=3000, contact=1.0))]
    fn episode_gradient<'py>(
        &mut self,
        py: Python<'py>,
        actions: &Bound<'py, PyAny>,
        goal: Option<&Bound<'py, PyAny>>,
        loss: &str,
        points: usize,
        contact: f64,
    ) -> PyResult<(f64, Bound<'py, PyArray2<f32>>)> {
        let np = py.import("numpy")?;
        let a = np.call_method1("ascontiguousarray", (actions, "float32"))?;
        let shape: Vec<usize> = a.getattr("shape")?.extract()?;
        let dim = self.inner.action_dim();
        if shape.len() != 2 || shape[1] != dim || shape[0] == 0 {
            return Err(PyValueError::new_err(format!(
                "actions: expected shape (k, {dim}) with k ≥ 1, got {shape:?}"
            )));
        }
        let flat = vector_arg(&a.call_method0("ravel")?, "actions")?;
        let goal = match goal {
            Some(g) => points_arg(g, "goal")?,
            None => self.inner.goal().map(<[_]>::to_vec).ok_or_else(|| {
                PyValueError::new_err("episode_gradient: no goal given and none set (set_goal)")
            })?,
        };
        if goal.is_empty() {
            return Err(PyValueError::new_err("goal: the cloud has no points"));
        }
        let objective = match loss {
            "sinkhorn" => Objective::Sinkhorn { points },
            "shape" => Objective::Shape,
            other => {
                return Err(PyValueError::new_err(format!(
                    "loss: expected \"sinkhorn\" or \"shape\", got {other:?}"
                )))
            }
        };
        let params = TrajOptParams { objective, contact, ..TrajOptParams::default() };
        let inner = &mut self.inner;
        let g =
            py.detach(|| trajopt::loss_and_gradient(inner, &goal, &flat, &params)).map_err(value_error)?;
        Ok((g.loss, matrix_out(py, shape[0], dim, g.actions)))
    }

    /// Save the episode's state (see :class:`EnvState`).
    fn get_state(&self) -> PyEnvState {
        PyEnvState { inner: self.inner.get_state() }
    }

    /// Restore a state saved from an environment of this task and particle count.
    fn set_state(&mut self, py: Python<'_>, state: &PyEnvState) -> PyResult<()> {
        let inner = &mut self.inner;
        py.detach(|| inner.set_state(&state.inner)).map_err(value_error)
    }

    /// World pose of every hand collider now, ``(19 · hands, 7)`` float32: position and quaternion
    /// ``xyzw``.
    fn collider_poses<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray2<f32>> {
        let poses = self.inner.colliders_world();
        let flat: Vec<f32> = poses
            .iter()
            .flat_map(|p| {
                let (t, q) = (p.position, p.rotation);
                [t.x, t.y, t.z, q.x, q.y, q.z, q.w]
            })
            .collect();
        matrix_out(py, poses.len(), 7, flat)
    }

    /// A software render of the scene (particles and hands) as an ``(height, width, 3)`` uint8 RGB
    /// image, from the CLI's camera for the task.
    #[pyo3(signature = (width=320, height=240))]
    fn render<'py>(
        &self,
        py: Python<'py>,
        width: usize,
        height: usize,
    ) -> PyResult<Bound<'py, PyArray3<u8>>> {
        if !(1..=4096).contains(&width) || !(1..=4096).contains(&height) {
            return Err(PyValueError::new_err(format!(
                "render: width {width} × height {height}: expected 1 to 4096 pixels each"
            )));
        }
        let inner = &self.inner;
        let camera = camera_for(self.kind);
        let img = py.detach(|| {
            let points: Vec<Vec3> = inner.particles().iter().map(|p| Vec3::from(*p)).collect();
            let colliders: Vec<(Shape, Pose)> =
                inner.collider_shapes().into_iter().zip(inner.colliders_world()).collect();
            let scene = Scene {
                points: &points,
                objects: inner.objects(),
                point_radius: 0.0045,
                colliders: &colliders,
            };
            render::render(&scene, &camera, width, height)
        });
        Ok(tensor3_out(py, (img.height, img.width, 3), img.rgb))
    }

    /// Task name (``folding``, …).
    #[getter]
    fn task(&self) -> &'static str {
        self.kind.name()
    }

    /// Task variant (``front``, …, or ``default``).
    #[getter]
    fn variant(&self) -> &'static str {
        self.variant
    }

    /// Seed of the last reset.
    #[getter]
    fn seed(&self) -> u64 {
        self.seed
    }

    /// Values per action: 26 per free hand, 20 for Flip's fixed-base hand.
    #[getter]
    fn action_dim(&self) -> usize {
        self.inner.action_dim()
    }

    /// Episode length in environment steps (250; Wrap and Flip 500).
    #[getter]
    fn horizon(&self) -> usize {
        self.inner.horizon()
    }

    /// Environment steps taken since the last reset.
    #[getter]
    fn step_index(&self) -> usize {
        self.inner.step_index()
    }

    /// Particles in the scene (all objects).
    #[getter]
    fn particle_count(&self) -> usize {
        self.inner.objects().len()
    }

    /// Objects in the scene.
    #[getter]
    fn object_count(&self) -> usize {
        self.inner.spec().objects.len()
    }

    /// Hands in the scene (1 or 2).
    #[getter]
    fn hand_count(&self) -> usize {
        self.inner.hands().len()
    }

    fn __repr__(&self) -> String {
        format!(
            "Env(task={:?}, variant={:?}, particles={}, step_index={}/{})",
            self.kind.name(),
            self.variant,
            self.inner.objects().len(),
            self.inner.step_index(),
            self.inner.horizon()
        )
    }
}
