"""Episode gradients (actions → loss → dloss/dactions) through the differentiable simulator:
`Env.episode_gradient` equals `dexdeform trajopt`'s first iteration (loss and gradient norm, exact),
matches central differences on a tiny scene, and leaves the episode alone."""

import json
import math
import subprocess

import numpy as np
import pytest

import dexdeform as dd

PARTICLES = 200  # per object: a tiny Folding scene
CLI_PARTICLES = 64  # per object, for the comparison with the CLI (a cheaper demonstration)
STEPS_CLI = 80  # of the demonstration (its fingers reach the dough after ~60), for the comparison with the CLI


def press(dim: int, steps: int, depth: float = -0.8, seed: int = 0) -> np.ndarray:
    """Small random finger actions with the hand's base pushed down (action 21: base −y)."""
    a = np.random.default_rng(seed).uniform(-0.3, 0.3, (steps, dim)).astype(np.float32)
    a[:, 21] = depth
    return a


def norm_as_core(g: np.ndarray) -> float:
    """The gradient's norm as the core sums it (f64, index order, then sqrt): bit for bit."""
    s = 0.0
    for v in g.ravel().tolist():
        s += v * v
    return math.sqrt(s)


def pressed_scene():
    """Folding at 200 particles after 8 steps of pressing (the fingers in the dough), and a goal: the
    dough squashed to 60 % of its height."""
    e = dd.Env("folding", particles_per_object=PARTICLES, seed=0)
    e.step_many(press(e.action_dim, 8, depth=-1.0))
    x = e.initial_particles()
    goal = np.column_stack([x[:, 0], x[:, 1] * 0.6, x[:, 2]]).astype(np.float32)
    return e, goal


def test_gradient_has_the_actions_shape_and_leaves_the_episode_alone():
    e, goal = pressed_scene()
    twin, _ = pressed_scene()
    acts = press(e.action_dim, 5, seed=1)
    loss, g = e.episode_gradient(acts, goal, points=3000, contact=0.0)
    assert g.shape == acts.shape and g.dtype == np.float32 and np.isfinite(g).all()
    assert loss > 0 and np.abs(g).max() > 0  # the fingers are in the dough: the shape loss has a gradient
    again = e.episode_gradient(acts, goal, points=3000, contact=0.0)
    assert again[0] == loss and np.array_equal(again[1], g)  # deterministic
    assert e.step_index == 8
    # The episode goes on exactly as one that never took a gradient.
    e.step_many(acts)
    twin.step_many(acts)
    assert np.array_equal(e.particles().view(np.uint32), twin.particles().view(np.uint32))
    # The goal set on the environment is the default.
    e2, _ = pressed_scene()
    e2.set_goal(goal)
    assert e2.episode_gradient(acts, points=3000, contact=0.0)[0] == loss


def test_gradient_errors_carry_messages():
    e = dd.Env("folding", particles_per_object=16)
    acts = np.zeros((2, e.action_dim), np.float32)
    with pytest.raises(ValueError, match="no goal"):
        e.episode_gradient(acts)
    goal = e.particles()
    with pytest.raises(ValueError, match=r"expected shape \(k, 26\)"):
        e.episode_gradient(np.zeros((2, 25)), goal)
    with pytest.raises(ValueError, match="loss"):
        e.episode_gradient(acts, goal, loss="l2")
    with pytest.raises(ValueError, match="contact"):
        e.episode_gradient(acts, goal, contact=-1.0)
    bad = acts.copy()
    bad[1, 3] = np.nan
    with pytest.raises(ValueError, match="actions"):
        e.episode_gradient(bad, goal)


def test_gradient_matches_central_differences():
    # Float32 simulation: the loss carries rounding noise, and the grid transfer's B-spline weights
    # and the contact switch make it only piecewise smooth, so the step cannot be tiny; and the
    # Sinkhorn term's gradient is the envelope gradient at the solver's finite convergence, not the
    # exact derivative. Measured on this scene (2026-12-25), for the six largest entries: central
    # quotients at h = 4e-3 … 5e-4 spread by 1–2 % of each other, and the adjoint is 1–4 % below them
    # (6.89e-4 against 7.03e-4 … 7.15e-4 for the largest). So two steps per entry (2e-3, 1e-3) must
    # agree with each other and with the adjoint within 5 % of the largest entry: a sign error, a
    # missing factor or a dropped term (the base's motion is most of the gradient) fails by far more.
    e, goal = pressed_scene()
    acts = press(e.action_dim, 5, seed=1)
    loss, g = e.episode_gradient(acts, goal, points=3000, contact=0.0)
    # The entries with the largest gradient (the base's motion and the fingers that press).
    flat = np.abs(g).ravel()
    picks = [int(i) for i in np.argsort(flat)[::-1][:3]]
    scale = float(flat[picks[0]])
    for i in picks:
        quot = []
        for h in (2e-3, 1e-3):
            ap, am = acts.copy().ravel(), acts.copy().ravel()
            ap[i] += h
            am[i] -= h
            lp = e.episode_gradient(ap.reshape(acts.shape), goal, points=3000, contact=0.0)[0]
            lm = e.episode_gradient(am.reshape(acts.shape), goal, points=3000, contact=0.0)[0]
            quot.append((lp - lm) / (np.float32(ap[i]) - np.float32(am[i])))
        an = float(g.ravel()[i])
        tol = 0.05 * scale
        assert abs(quot[0] - quot[1]) <= tol, (i, quot, an)
        assert abs(quot[1] - an) <= tol, (i, quot, an)


def test_gradient_equals_the_cli_s(cli, tmp_path):
    # `dexdeform trajopt --iterations 1 --init DEMO` writes the loss and the gradient norm of its first
    # iteration, at the demonstration's first `steps` actions (within [−1, 1], so not clamped), to
    # _loss.json; the same actions from the same seed through Python give the same bits.
    steps = STEPS_CLI
    subprocess.run(
        [cli, "demos", "--task", "folding", "--count", "1", "--particles", str(CLI_PARTICLES),
         "--score-points", "32", "-o", tmp_path / "demos"],
        check=True, capture_output=True,
    )
    demo = tmp_path / "demos" / "folding_front_00.npz"
    t = dd.load_trajectory(demo)
    acts = t["actions"][:steps]
    assert np.abs(acts).max() <= 1.0
    e = dd.Env("folding", particles_per_object=CLI_PARTICLES, seed=t["meta"]["seed"])
    x = e.initial_particles()
    goal = np.column_stack([x[:, 0], x[:, 1] * 0.6, x[:, 2]]).astype(np.float32)
    dd.write_ply(tmp_path / "goal.ply", goal)
    # The CLI's default objective: the Sinkhorn loss on 3,000-point subsamples + the contact term
    # (weight 1); by step 80 the fingers are in the dough, so the simulator's adjoint contributes
    # (Python alone, contact=0: a nonzero gradient).
    assert np.abs(e.episode_gradient(acts, goal, contact=0.0)[1]).max() > 0
    for contact in (1.0,):
        out = tmp_path / f"t{contact}.npz"
        subprocess.run(
            [cli, "trajopt", "--task", "folding", "--goal", tmp_path / "goal.ply", "--init", demo,
             "--particles", str(CLI_PARTICLES), "--steps", str(steps), "--iterations", "1",
             "--contact", str(contact), "-o", out],
            check=True, capture_output=True,
        )
        hist = json.loads((tmp_path / f"t{contact}_loss.json").read_text())
        loss, g = e.episode_gradient(acts, goal, points=3000, contact=contact)
        assert g.shape == acts.shape
        assert hist[0]["loss"] == loss, contact
        assert hist[0]["grad_norm"] == norm_as_core(g), contact
        assert hist[0]["grad_norm"] > 0
