//! The tape: an episode of environment steps with one checkpoint per step, and the reverse pass that
//! recomputes each step's substeps from its checkpoint and runs the adjoint kernels backwards
//! through them. Memory grows with environment steps × particles (96 B per particle per step in
//! f32), plus one environment step's worth of substep scratch (states and material points, see
//! [`Simulator::tape_bytes`]).

use alloc::vec::Vec;

use super::contact::ColliderPose;
use super::grid::on_team;
use super::real::Real;
use super::sim::{Simulator, Tape, Watch};
use super::{MpmError, State};

/// An episode: initial state, collider poses at every environment-step boundary, and the checkpoints.
#[derive(Clone, Debug)]
pub struct Episode<T: Real = f32> {
    /// `checkpoints[k]`: the state after `k` environment steps (`[0]` is the initial state).
    checkpoints: Vec<State<T>>,
    /// `poses[k]`: collider poses at the boundary before step `k` (`poses[k + 1]` after it).
    poses: Vec<Vec<ColliderPose<T>>>,
}

/// Gradients of a scalar loss from [`Episode::backward`].
#[derive(Clone, Debug, PartialEq)]
pub struct EpisodeGrad<T = f32> {
    /// dL/d(initial state).
    pub initial: State<T>,
    /// `poses[k][c]`: dL/d(pose of collider `c` at step boundary `k`), position and raw quaternion.
    pub poses: Vec<Vec<ColliderPose<T>>>,
}

impl<T: Real> Episode<T> {
    /// An episode starting from `initial` with the colliders at `poses` (one per collider).
    pub fn new_with_poses(initial: State<T>, poses: Vec<ColliderPose<T>>) -> Self {
        Self { checkpoints: alloc::vec![initial], poses: alloc::vec![poses] }
    }

    /// An episode whose first step's start poses are taken from that step's call.
    pub fn new(initial: State<T>) -> Self {
        Self { checkpoints: alloc::vec![initial], poses: Vec::new() }
    }

    /// Number of environment steps taken.
    pub fn steps(&self) -> usize {
        self.checkpoints.len() - 1
    }

    /// State after `k` environment steps.
    pub fn state(&self, k: usize) -> &State<T> {
        &self.checkpoints[k]
    }

    /// The latest state.
    pub fn last(&self) -> &State<T> {
        self.checkpoints.last().expect("an episode always holds its initial state")
    }

    /// Collider poses at every step boundary.
    pub fn poses(&self) -> &[Vec<ColliderPose<T>>] {
        &self.poses
    }

    /// Bytes held by the checkpoints (particle states; poses are negligible).
    pub fn checkpoint_bytes(&self) -> usize {
        self.checkpoints.iter().map(State::bytes).sum()
    }

    /// Take one environment step while the colliders move from `start` to `end`. `start` must equal
    /// the previous step's `end` (it is checked), so every step boundary has one pose per collider.
    pub fn step<const N: usize>(
        &mut self,
        sim: &mut Simulator<N, T>,
        start: &[ColliderPose<T>],
        end: &[ColliderPose<T>],
    ) -> Result<&State<T>, MpmError> {
        match self.poses.last() {
            None => self.poses.push(start.to_vec()),
            Some(prev) if prev.as_slice() == start => {}
            Some(_) => return Err(MpmError::InvalidParams("a step must start where the previous one ended")),
        }
        self.advance(sim, end)
    }

    /// Take one environment step from the last boundary's poses to `end`.
    pub fn advance<const N: usize>(
        &mut self,
        sim: &mut Simulator<N, T>,
        end: &[ColliderPose<T>],
    ) -> Result<&State<T>, MpmError> {
        let k = self.steps();
        let start =
            self.poses.get(k).ok_or(MpmError::InvalidParams("no start poses: use Episode::step"))?.clone();
        let mut s = self.checkpoints[k].clone();
        sim.step(&mut s, &start, end, k * sim.params().substeps)?;
        self.checkpoints.push(s);
        self.poses.push(end.to_vec());
        Ok(self.last())
    }

    /// Reverse pass. `seeds` lists `(k, dL/d(state after k steps))`, any number, any order (a loss on
    /// several states sums). Returns dL/d(initial state) and dL/d(every boundary pose).
    pub fn backward<const N: usize>(
        &self,
        sim: &mut Simulator<N, T>,
        seeds: &[(usize, State<T>)],
    ) -> Result<EpisodeGrad<T>, MpmError> {
        let n = sim.n_particles();
        let steps = self.steps();
        for (k, s) in seeds {
            if *k > steps {
                return Err(MpmError::Length { what: "seed step (at most)", expected: steps, got: *k });
            }
            if !s.is_consistent() || s.len() != n {
                return Err(MpmError::Length { what: "seed state", expected: n, got: s.len() });
            }
        }
        let nc = sim.colliders().len();
        let mut g_poses = alloc::vec![alloc::vec![ColliderPose::<T>::default(); nc]; self.poses.len().max(1)];
        let mut g = State::zeros(n);
        // The recompute buffer lives in the simulator between calls: allocated anew, its pages were
        // faulted in on every call (a 40-substep step holds 41 states).
        let mut scratch = core::mem::take(&mut sim.recompute);
        let mut g_run = core::mem::take(&mut sim.run_state);
        let r = on_team(|| self.reverse(sim, seeds, &mut g, &mut g_poses, &mut scratch, &mut g_run));
        sim.recompute = scratch;
        sim.run_state = g_run;
        sim.leave_order();
        r?;
        if self.poses.is_empty() {
            g_poses.clear();
        }
        Ok(EpisodeGrad { initial: g, poses: g_poses })
    }

    /// The environment steps in reverse, each in the spatial order its forward ran in (recomputed
    /// from its checkpoint, as [`Simulator::step`] did): `g` enters and leaves every step in the
    /// caller's order, `g_run` is it in run order.
    fn reverse<const N: usize>(
        &self,
        sim: &mut Simulator<N, T>,
        seeds: &[(usize, State<T>)],
        g: &mut State<T>,
        g_poses: &mut [Vec<ColliderPose<T>>],
        scratch: &mut Vec<State<T>>,
        g_run: &mut State<T>,
    ) -> Result<(), MpmError> {
        let ns = sim.params().substeps;
        for k in (0..=self.steps()).rev() {
            for (sk, s) in seeds {
                if *sk == k {
                    g.add_assign(s);
                }
            }
            if k == 0 {
                break;
            }
            // Recompute step k − 1: the state at the start of every substep, and the material points
            // of every substep on the simulator's tape (the last substep's output is not needed).
            let (start, end) = (&self.poses[k - 1], &self.poses[k]);
            let x0 = &self.checkpoints[k - 1];
            let mut w = Watch::start();
            sim.enter_order(&x0.x);
            scratch.resize(ns + 1, State::default());
            sim.order.gather(x0, &mut scratch[0]);
            sim.times.order += w.lap();
            // The recompute replays substeps the forward checked, so G2P's checks are off (at 1
            // thread on Zen 3 they were about 0.05 ms of a 3.45 ms backward substep); instead the
            // replayed end of the step must equal the forward's checkpoint bit for bit, which
            // also catches an episode reversed with a simulator other than the one that ran it.
            sim.checks = false;
            let mut r = Ok(());
            for s in 0..ns {
                let (done, rest) = scratch.split_at_mut(s + 1);
                r = sim.substep_taped(
                    &mut rest[0],
                    Some(&done[s]),
                    start,
                    end,
                    s,
                    (k - 1) * ns + s,
                    Tape::Record(s),
                );
                if r.is_err() {
                    break;
                }
            }
            sim.checks = true;
            r?;
            if let Some(particle) = first_difference(&sim.order.perm, &scratch[ns], &self.checkpoints[k]) {
                return Err(MpmError::Replay { step: k - 1, particle });
            }
            let (lo, hi) = g_poses.split_at_mut(k);
            let (g_start, g_end) = (&mut lo[k - 1], &mut hi[0]);
            let mut w = Watch::start();
            sim.order.gather(g, g_run);
            sim.times.order += w.lap();
            for s in (0..ns).rev() {
                sim.substep_backward(&scratch[s], &scratch[s + 1], g_run, start, end, s, g_start, g_end);
            }
            let mut w = Watch::start();
            sim.order.scatter(g_run, g);
            sim.times.order += w.lap();
        }
        Ok(())
    }
}

/// The lowest particle (caller's index) whose state differs in any bit between `run` (in the run
/// order `perm`, the caller's when empty) and `stored` (in the caller's order), if one does.
fn first_difference<T: Real>(perm: &[u32], run: &State<T>, stored: &State<T>) -> Option<usize> {
    if run.len() != stored.len() {
        return Some(run.len().min(stored.len()));
    }
    fn same<T: Real, const K: usize>(a: &[T; K], b: &[T; K]) -> bool {
        a.iter().zip(b).all(|(a, b)| a.to_f64().to_bits() == b.to_f64().to_bits())
    }
    (0..run.len())
        .filter_map(|j| {
            let p = perm.get(j).map_or(j, |&p| p as usize);
            let equal = same(&run.x[j], &stored.x[p])
                && same(&run.v[j], &stored.v[p])
                && same(&run.f[j], &stored.f[p])
                && same(&run.c[j], &stored.c[p]);
            (!equal).then_some(p)
        })
        .min()
}
