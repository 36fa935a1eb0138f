"""Taichi anchor for `dexdeform bench mpm`: a PlasticineLab-style MLS-MPM substep (SVD, von Mises
return mapping in Hencky strain, fixed-corotated stress, APIC scatter with atomics, one sphere
collider, wall band and sticky floor) on a dense 64^3 grid with 10,000 particles in the Folding
cylinder, f32, Taichi's CPU backend. Forward only.

Not run by CI. Usage (a venv outside the repository):
    python -m venv /work/venv-taichi && /work/venv-taichi/bin/pip install taichi==1.7.4
    /work/venv-taichi/bin/python bench/anchors/taichi_mpm.py --threads 2
Prints one JSON object: {"anchor": "taichi", "threads", "particles", "grid",
"forward_ms_per_substep_best", "forward_ms_per_substep_median"}.
"""
import argparse
import json
import time

import numpy as np
import taichi as ti

ap = argparse.ArgumentParser()
ap.add_argument("--threads", type=int, default=2)
ap.add_argument("--substeps", type=int, default=400)
ap.add_argument("--particles", type=int, default=10_000)
args = ap.parse_args()

ti.init(arch=ti.cpu, cpu_max_num_threads=args.threads, default_fp=ti.f32, random_seed=0)

n_grid = 64
dx, inv_dx = 1.0 / n_grid, float(n_grid)
dt = 5e-5
p_vol = p_mass = (1.0 / 128.0) ** 2
E, nu, yield_stress = 4000.0, 0.2, 250.0
mu, lam = E / (2 * (1 + nu)), E * nu / ((1 + nu) * (1 - 2 * nu))
gravity = ti.Vector([0.0, -300.0, 0.0])
bound = 3
softness, friction = 666.0, 0.9
n = args.particles

x = ti.Vector.field(3, ti.f32, n)
v = ti.Vector.field(3, ti.f32, n)
C = ti.Matrix.field(3, 3, ti.f32, n)
F = ti.Matrix.field(3, 3, ti.f32, n)
grid_v = ti.Vector.field(3, ti.f32, (n_grid,) * 3)
grid_m = ti.field(ti.f32, (n_grid,) * 3)
sphere_c = ti.Vector.field(3, ti.f32, ())
sphere_v = ti.Vector.field(3, ti.f32, ())
sphere_r = 0.05


@ti.func
def von_mises(F_tmp):
    U, sig, V = ti.svd(F_tmp)
    eps = ti.Vector([ti.log(ti.max(sig[i, i], 0.05)) for i in ti.static(range(3))])
    eps_hat = eps - eps.sum() / 3
    eps_hat_norm = ti.sqrt(eps_hat.dot(eps_hat) + 1e-8)
    delta_gamma = eps_hat_norm - yield_stress / (2 * mu)
    new_F = F_tmp
    J = sig[0, 0] * sig[1, 1] * sig[2, 2]
    if delta_gamma > 0:
        eps -= (delta_gamma / eps_hat_norm) * eps_hat
        e = ti.exp(eps)
        new_F = U @ ti.Matrix([[e[0], 0, 0], [0, e[1], 0], [0, 0, e[2]]]) @ V.transpose()
        J = e[0] * e[1] * e[2]
    return new_F, U @ V.transpose(), J


@ti.kernel
def clear_grid():
    for I in ti.grouped(grid_m):
        grid_m[I] = 0.0
        grid_v[I] = ti.Vector.zero(ti.f32, 3)


@ti.kernel
def p2g():
    for p in range(n):
        base = (x[p] * inv_dx - 0.5).cast(int)
        fx = x[p] * inv_dx - base.cast(float)
        w = [0.5 * (1.5 - fx) ** 2, 0.75 - (fx - 1.0) ** 2, 0.5 * (fx - 0.5) ** 2]
        F_tmp = (ti.Matrix.identity(ti.f32, 3) + dt * C[p]) @ F[p]
        new_F, r, J = von_mises(F_tmp)
        F[p] = new_F
        stress = 2.0 * mu * (new_F - r) @ new_F.transpose() + ti.Matrix.identity(ti.f32, 3) * lam * J * (J - 1)
        stress = (-dt * p_vol * 4 * inv_dx * inv_dx) * stress
        affine = stress + p_mass * C[p]
        for offset in ti.static(ti.grouped(ti.ndrange(3, 3, 3))):
            dpos = (offset.cast(float) - fx) * dx
            weight = w[offset[0]][0] * w[offset[1]][1] * w[offset[2]][2]
            grid_v[base + offset] += weight * (p_mass * v[p] + affine @ dpos)
            grid_m[base + offset] += weight * p_mass


@ti.kernel
def grid_op():
    for I in ti.grouped(grid_m):
        if grid_m[I] > 1e-12:
            v_out = grid_v[I] / grid_m[I] + dt * gravity
            gx = I.cast(float) * dx
            d = (gx - sphere_c[None]).norm() - sphere_r
            influence = ti.min(ti.exp(-d * softness), 1.0)
            if influence > 0.1 or d <= 0:
                normal = (gx - sphere_c[None]).normalized(1e-12)
                rel = v_out - sphere_v[None]
                vn = rel.dot(normal)
                vt = rel - ti.min(vn, 0.0) * normal
                if vn < 0 and vt.dot(vt) > 1e-30:
                    l = vt.norm()
                    vt = vt * (ti.max(0.0, l + vn * friction) / l)
                v_out = sphere_v[None] + rel * (1 - influence) + vt * influence
            for d_ in ti.static(range(3)):
                if I[d_] < bound and v_out[d_] < 0:
                    v_out[d_] = 0.0
                if I[d_] > n_grid - bound and v_out[d_] > 0:
                    v_out[d_] = 0.0
            if I[1] < bound and v_out[1] <= 0:
                v_out = ti.Vector.zero(ti.f32, 3)
            grid_v[I] = v_out


@ti.kernel
def g2p():
    for p in range(n):
        base = (x[p] * inv_dx - 0.5).cast(int)
        fx = x[p] * inv_dx - base.cast(float)
        w = [0.5 * (1.5 - fx) ** 2, 0.75 - (fx - 1.0) ** 2, 0.5 * (fx - 0.5) ** 2]
        new_v = ti.Vector.zero(ti.f32, 3)
        new_C = ti.Matrix.zero(ti.f32, 3, 3)
        for offset in ti.static(ti.grouped(ti.ndrange(3, 3, 3))):
            dpos = offset.cast(float) - fx
            g_v = grid_v[base + offset]
            weight = w[offset[0]][0] * w[offset[1]][1] * w[offset[2]][2]
            new_v += weight * g_v
            new_C += 4 * inv_dx * weight * g_v.outer_product(dpos)
        v[p], C[p] = new_v, new_C
        x[p] = ti.max(ti.min(x[p] + dt * new_v, (n_grid - 3) * dx), 3 * dx)


def substep():
    clear_grid()
    p2g()
    grid_op()
    g2p()


# Folding cylinder r 0.16, half height 0.01 at (0.5, 0.061875, 0.6); a sphere pressing on it.
rng = np.random.default_rng(2023)
pts = []
while len(pts) < n:
    q = rng.uniform([0.34, 0.051875, 0.44], [0.66, 0.071875, 0.76], size=(n, 3))
    q = q[(q[:, 0] - 0.5) ** 2 + (q[:, 2] - 0.6) ** 2 <= 0.16 ** 2]
    pts.extend(q.tolist())
x.from_numpy(np.array(pts[:n], dtype=np.float32))
v.from_numpy(np.zeros((n, 3), np.float32))
C.from_numpy(np.zeros((n, 3, 3), np.float32))
F.from_numpy(np.tile(np.eye(3, dtype=np.float32), (n, 1, 1)))
sphere_c[None] = [0.5, 0.071875 + 0.05, 0.6]
sphere_v[None] = [0.0, -1.0, 0.0]

for _ in range(40):  # warm-up (JIT compilation, caches)
    substep()
ti.sync()
times = []
chunk = 20
for _ in range(args.substeps // chunk):
    t = time.perf_counter()
    for _ in range(chunk):
        substep()
    ti.sync()
    times.append((time.perf_counter() - t) / chunk)
assert np.isfinite(x.to_numpy()).all()
print(json.dumps({
    "anchor": "taichi",
    "taichi": ti.__version__,
    "threads": args.threads,
    "particles": n,
    "grid": n_grid,
    "forward_ms_per_substep_best": 1e3 * min(times),
    "forward_ms_per_substep_median": 1e3 * float(np.median(times)),
}))
