//! Particle to grid: the material pass (trial F, SVD, plasticity, stress → APIC affine term) and the
//! atomics-free block scatter of mass and momentum, with their adjoints.
//!
//! Forward, per particle: `A = −dt·V·(4/dx²)·τ + m·C`; per stencil node `i`:
//! `mᵢ += wᵢ m`, `(mv)ᵢ += wᵢ (m v + A (xᵢ − x))`.

use super::constitutive::{
    material_point, material_point_backward_lanes, material_point_from_svd, trial, Lame, MaterialRecord,
};
use super::grid::{
    for_chunks, for_chunks2, for_chunks3, for_chunks4, for_windowed, node_in_local, LOCAL_NODES,
};
use super::kernel::Stencil;
use super::real::{Real, M3, V3};
use super::sim::{Issue, Simulator, Watch, PARTICLE_CHUNK};
use super::svd::{svd3_lanes, LANES};
use super::State;

/// The grid side of one particle's P2G adjoint (block order, see [`Simulator::p2g_backward`]).
#[derive(Clone, Copy, Debug, Default)]
pub(crate) struct ScatterAdj<T> {
    /// dL/dx, G2P's share plus P2G's grid side.
    pub g_x: V3<T>,
    /// dL/dv.
    pub g_v: V3<T>,
    /// dL/d(affine term).
    pub g_a: M3<T>,
}

/// Particles per group of the batched material adjoint (one AVX-512 register of `f32`).
const MATERIAL_LANES: usize = 16;

impl<const N: usize, T: Real> Simulator<N, T> {
    /// Material points of every particle (in particle order; `cache` keeps them for the adjoint).
    /// SVDs run [`LANES`] particles at a time in SIMD lanes ([`svd3_lanes`]).
    pub(crate) fn material_pass(&mut self, state: &State<T>, cache: bool) {
        let n = state.len();
        let dt = self.k.dt;
        let (mass, ss) = (self.k.mass, self.k.stress_scale);
        let (lame, objects) = (&self.lame, &self.objects);
        // Material points of particles `first..first + fo.len()`, in groups of LANES.
        let run =
            |first: usize, fo: &mut [M3<T>], ao: &mut [M3<T>], mut keep: Option<&mut [MaterialRecord<T>]>| {
                let mut g = 0;
                while g < fo.len() {
                    let w = (fo.len() - g).min(LANES);
                    let mut trials = [M3::<T>::identity(); LANES];
                    for l in 0..w {
                        let p = first + g + l;
                        trials[l] = trial(M3::from_array(state.f[p]), M3::from_array(state.c[p]), dt);
                    }
                    let svds = svd3_lanes(&trials);
                    for l in 0..w {
                        let p = first + g + l;
                        let mp = material_point_from_svd(trials[l], svds[l], &lame[objects[p] as usize]);
                        let c = M3::from_array(state.c[p]);
                        fo[g + l] = mp.f_new;
                        ao[g + l] = mp.stress.scale(ss) + c.scale(mass);
                        if let Some(k) = keep.as_deref_mut() {
                            k[g + l] = mp.record();
                        }
                    }
                    g += w;
                }
            };
        self.f_new.resize(n, M3::zero());
        self.affine.resize(n, M3::zero());
        if cache {
            if self.mp.len() != n {
                let filler = material_point(M3::<T>::identity(), M3::zero(), T::ZERO, &lame[0]).record();
                self.mp.resize(n, filler);
            }
            for_chunks3(
                &mut self.f_new,
                &mut self.affine,
                &mut self.mp,
                PARTICLE_CHUNK,
                |ci, fo, ao, mps| {
                    run(ci * PARTICLE_CHUNK, fo, ao, Some(mps));
                    None::<Issue>
                },
            );
        } else {
            for_chunks2(&mut self.f_new, PARTICLE_CHUNK, &mut self.affine, PARTICLE_CHUNK, |ci, fo, ao| {
                run(ci * PARTICLE_CHUNK, fo, ao, None);
                None::<Issue>
            });
        }
    }

    /// Scatter every particle block into its local buffer.
    pub(crate) fn p2g(&mut self, state: &State<T>) {
        let blocks = &self.blocks;
        let affine = &self.affine;
        let (mass, dx, inv_dx) = (self.k.mass, self.k.dx, self.k.inv_dx);
        self.local.resize(blocks.pblocks.len() * LOCAL_NODES, [T::ZERO; 4]);
        for_chunks(&mut self.local, LOCAL_NODES, |slot, buf| {
            buf.iter_mut().for_each(|b| *b = [T::ZERO; 4]);
            let bc = blocks.coords(blocks.pblocks[slot]);
            let (s, e) = (blocks.start[slot] as usize, blocks.start[slot + 1] as usize);
            for &p in &blocks.order[s..e] {
                let p = p as usize;
                let st = Stencil::new(V3(state.x[p]), inv_dx);
                let off = [0, 1, 2].map(|a| st.base[a] as usize - 4 * bc[a]);
                let mv = V3(state.v[p]).scale(mass);
                // mv + A (i − fx) dx = (mv − A dx fx) + A dx (i, j, k): adds only in the loop.
                let adx = affine[p].scale(dx);
                let cols = [adx.col(0), adx.col(1), adx.col(2)];
                let b0 = mv - adx.mulv(st.fx);
                for i in 0..3 {
                    let bi = b0 + cols[0].scale(T::from_i32(i as i32));
                    for j in 0..3 {
                        let bij = bi + cols[1].scale(T::from_i32(j as i32));
                        let wij = st.w[0][i] * st.w[1][j];
                        let row = node_in_local([off[0] + i, off[1] + j, off[2]]);
                        for k in 0..3 {
                            let w = wij * st.w[2][k];
                            let val = (bij + cols[2].scale(T::from_i32(k as i32))).scale(w);
                            let d = &mut buf[row + k];
                            d[0] += mass * w;
                            d[1] += val.0[0];
                            d[2] += val.0[1];
                            d[3] += val.0[2];
                        }
                    }
                }
            }
            None::<Issue>
        });
    }

    /// Adjoint of P2G and of the material pass: reads the grid adjoints `dL/dmᵢ`, `dL/d(mv)ᵢ` and the
    /// G2P share of `dL/dx`; `g.f` holds `dL/dF_new` on entry. Leaves `dL/d(state before)` in `g`.
    pub(crate) fn p2g_backward(&mut self, state: &State<T>, g: &mut State<T>) {
        let blocks = &self.blocks;
        let (affine, mps, gn, gp) = (&self.affine, &self.mp, &self.g_nodes, &self.g_particles);
        let (lame, objects) = (&self.lame, &self.objects);
        let (mass, dx, inv_dx, ss) = (self.k.mass, self.k.dx, self.k.inv_dx, self.k.stress_scale);
        let dt = self.k.dt;
        let mut watch = Watch::start();
        // Grid side, in block order, reading each particle block's window of node adjoints.
        self.scatter_adj.resize(state.len(), ScatterAdj::default());
        let get = |i: usize| {
            let n = &gn[i];
            [n.g_m, n.g_mv.0[0], n.g_mv.0[1], n.g_mv.0[2]]
        };
        let xs = &state.x;
        for_windowed(
            blocks,
            xs,
            inv_dx,
            PARTICLE_CHUNK,
            &mut self.scatter_adj,
            [T::ZERO; 4],
            get,
            |w, win, o| {
                let (j, p, st, off) = (w.j, w.p, &w.st, w.off);
                let mv = V3(state.v[p]).scale(mass);
                let a = affine[p];
                let mut g_x = gp[j];
                // With dposᵢ = (i − fx) dx: mv + A dposᵢ = b0 + A dx (i, j, k) (adds in the loop);
                // Σ wᵢ gᵢ ⊗ dposᵢ = dx [Σ wᵢ gᵢ (i, j, k)ᵀ − (Σ wᵢ gᵢ) fxᵀ]; Σ wᵢ Aᵀgᵢ = Aᵀ Σ wᵢ gᵢ.
                let adx = a.scale(dx);
                let cols = [adx.col(0), adx.col(1), adx.col(2)];
                let b0 = mv - adx.mulv(st.fx);
                // Separable sums (per row along k, per plane along j, then along i), with
                // sᵢ = m·gmᵢ + gmvᵢ·(mv + A dposᵢ): Σ wᵢ gmvᵢ (plain and (i, j, k)-weighted) and
                // Σ ∇wᵢ sᵢ = (1/dx)(Σ dw₀w₁w₂ s, Σ w₀dw₁w₂ s, Σ w₀w₁dw₂ s).
                let (w, dw) = (&st.w, &st.dw);
                let two = T::from_f64(2.0);
                let mut sum_wg = V3::zero();
                let mut s_cols = [V3::zero(); 3];
                // Σᵢ of (dw₀ w₁w₂ s, w₀ dw₁w₂ s, w₀ w₁dw₂ s).
                let mut gs = [T::ZERO; 3];
                for ii in 0..3 {
                    let bi = b0 + cols[0].scale(T::from_i32(ii as i32));
                    // Plane sums over j of the row sums.
                    let mut p = V3::zero();
                    let mut pj = V3::zero();
                    let mut pk = V3::zero();
                    let (mut p_ww, mut p_dw, mut p_wd) = (T::ZERO, T::ZERO, T::ZERO);
                    for jj in 0..3 {
                        let bij = bi + cols[1].scale(T::from_i32(jj as i32));
                        let row = node_in_local([off[0] + ii, off[1] + jj, off[2]]);
                        let (n0, n1, n2) = (win[row], win[row + 1], win[row + 2]);
                        let g0 = V3([n0[1], n0[2], n0[3]]);
                        let g1 = V3([n1[1], n1[2], n1[3]]);
                        let g2 = V3([n2[1], n2[2], n2[3]]);
                        let v1 = bij + cols[2];
                        let v2 = v1 + cols[2];
                        let s0 = mass * n0[0] + g0.dot(bij);
                        let s1 = mass * n1[0] + g1.dot(v1);
                        let s2 = mass * n2[0] + g2.dot(v2);
                        let r = g0.scale(w[2][0]) + g1.scale(w[2][1]) + g2.scale(w[2][2]);
                        let rk = g1.scale(w[2][1]) + g2.scale(two * w[2][2]);
                        let t_w = s0 * w[2][0] + s1 * w[2][1] + s2 * w[2][2];
                        let t_d = s0 * dw[2][0] + s1 * dw[2][1] + s2 * dw[2][2];
                        p += r.scale(w[1][jj]);
                        pj += r.scale(w[1][jj] * T::from_i32(jj as i32));
                        pk += rk.scale(w[1][jj]);
                        p_ww += t_w * w[1][jj];
                        p_dw += t_w * dw[1][jj];
                        p_wd += t_d * w[1][jj];
                    }
                    sum_wg += p.scale(w[0][ii]);
                    s_cols[0] += p.scale(w[0][ii] * T::from_i32(ii as i32));
                    s_cols[1] += pj.scale(w[0][ii]);
                    s_cols[2] += pk.scale(w[0][ii]);
                    gs[0] += p_ww * dw[0][ii];
                    gs[1] += p_dw * w[0][ii];
                    gs[2] += p_wd * w[0][ii];
                }
                g_x += V3(gs).scale(inv_dx);
                g_x -= a.tmulv(sum_wg);
                let g_v = sum_wg.scale(mass);
                let mut g_a = M3::zero();
                for r in 0..3 {
                    for col in 0..3 {
                        g_a.0[r][col] = (s_cols[col].0[r] - sum_wg.0[r] * st.fx.0[col]) * dx;
                    }
                }
                *o = ScatterAdj { g_x, g_v, g_a };
            },
        );
        self.times.p2g_backward += watch.lap();
        // Material side, in particle order.
        let (sa, rank) = (&self.scatter_adj, &blocks.rank);
        let State { x: gx, v: gv, f: gf, c: gc } = g;
        // In groups of MATERIAL_LANES particles, one per SIMD lane (a short group repeats its first
        // particle in the spare lanes and ignores them).
        for_chunks4(gx, gv, gf, gc, PARTICLE_CHUNK, |ci, gx, gv, gf, gc| {
            let mut i = 0;
            while i < gx.len() {
                let w = (gx.len() - i).min(MATERIAL_LANES);
                let at = |l: usize| i + if l < w { l } else { 0 };
                let adj: [ScatterAdj<T>; MATERIAL_LANES] =
                    core::array::from_fn(|l| sa[rank[ci * PARTICLE_CHUNK + at(l)] as usize]);
                let f: [M3<T>; MATERIAL_LANES] =
                    core::array::from_fn(|l| M3::from_array(state.f[ci * PARTICLE_CHUNK + at(l)]));
                let c: [M3<T>; MATERIAL_LANES] =
                    core::array::from_fn(|l| M3::from_array(state.c[ci * PARTICLE_CHUNK + at(l)]));
                let lm: [&Lame; MATERIAL_LANES] =
                    core::array::from_fn(|l| &lame[objects[ci * PARTICLE_CHUNK + at(l)] as usize]);
                let rec: [MaterialRecord<T>; MATERIAL_LANES] =
                    core::array::from_fn(|l| mps[ci * PARTICLE_CHUNK + at(l)]);
                let g_fnew: [M3<T>; MATERIAL_LANES] = core::array::from_fn(|l| M3::from_array(gf[at(l)]));
                let g_stress: [M3<T>; MATERIAL_LANES] = core::array::from_fn(|l| adj[l].g_a.scale(ss));
                let mut g_f = [M3::zero(); MATERIAL_LANES];
                let mut g_c = [M3::zero(); MATERIAL_LANES];
                material_point_backward_lanes(&f, &c, dt, &lm, &rec, &g_fnew, &g_stress, &mut g_f, &mut g_c);
                for l in 0..w {
                    let ScatterAdj { g_x, g_v, g_a } = adj[l];
                    gx[i + l] = g_x.0;
                    gv[i + l] = g_v.0;
                    gf[i + l] = g_f[l].to_array();
                    gc[i + l] = (g_a.scale(mass) + g_c[l]).to_array();
                }
                i += w;
            }
            None::<Issue>
        });
        self.times.material_backward += watch.lap();
    }
}
