//! Particle to grid: the material pass (trial F, SVD, plasticity, stress → APIC affine term) and the
//! atomics-free block scatter of mass and momentum, with their adjoints.
//!
//! Forward, per particle: `A = −dt·V·(4/dx²)·τ + m·C`; per stencil node `i`:
//! `mᵢ += wᵢ m`, `(mv)ᵢ += wᵢ (m v + A (xᵢ − x))`.

use super::constitutive::{material_point, material_point_backward};
use super::grid::{for_chunks, for_chunks2, for_chunks4, node_in_local, LOCAL_NODES};
use super::kernel::Stencil;
use super::real::{Real, M3, V3};
use super::sim::{Issue, MaterialOut, Simulator, PARTICLE_CHUNK};
use super::State;

impl<const N: usize, T: Real> Simulator<N, T> {
    /// Material points of every particle (in particle order; `cache` keeps them for the adjoint).
    pub(crate) fn material_pass(&mut self, state: &State<T>, cache: bool) {
        let n = state.len();
        let dt = self.k.dt.to_f64();
        let (mass, ss) = (self.k.mass, self.k.stress_scale);
        let (lame, objects) = (&self.lame, &self.objects);
        let run = |p: usize| {
            let f = M3::from_array(state.f[p]);
            let c = M3::from_array(state.c[p]);
            let mp = material_point(f, c, dt, &lame[objects[p] as usize]);
            let out = MaterialOut {
                f_new: mp.f_new.cast::<T>(),
                affine: mp.stress.cast::<T>().scale(ss) + c.scale(mass),
            };
            (out, mp)
        };
        self.mat.resize(n, MaterialOut::default());
        if cache {
            if self.mp.len() != n {
                let filler = material_point(M3::<f64>::identity(), M3::zero(), 0.0, &lame[0]);
                self.mp.resize(n, filler);
            }
            for_chunks2(&mut self.mat, PARTICLE_CHUNK, &mut self.mp, PARTICLE_CHUNK, |ci, mo, mps| {
                for (i, (o, m)) in mo.iter_mut().zip(mps.iter_mut()).enumerate() {
                    (*o, *m) = run(ci * PARTICLE_CHUNK + i);
                }
                None::<Issue>
            });
        } else {
            for_chunks(&mut self.mat, PARTICLE_CHUNK, |ci, mo| {
                for (i, o) in mo.iter_mut().enumerate() {
                    *o = run(ci * PARTICLE_CHUNK + i).0;
                }
                None::<Issue>
            });
        }
    }

    /// Scatter every particle block into its local buffer.
    pub(crate) fn p2g(&mut self, state: &State<T>) {
        let blocks = &self.blocks;
        let mat = &self.mat;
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
                let adx = mat[p].affine.scale(dx);
                for i in 0..3 {
                    for j in 0..3 {
                        for k in 0..3 {
                            let w = st.weight(i, j, k);
                            let val = (mv + adx.mulv(st.offset(i, j, k))).scale(w);
                            let d = &mut buf[node_in_local([off[0] + i, off[1] + j, off[2] + k])];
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
        let (mat, mps, gn, gp) = (&self.mat, &self.mp, &self.g_nodes, &self.g_particles);
        let (lame, objects) = (&self.lame, &self.objects);
        let (mass, dx, inv_dx, ss) = (self.k.mass, self.k.dx, self.k.inv_dx, self.k.stress_scale);
        let dt = self.k.dt.to_f64();
        let State { x: gx, v: gv, f: gf, c: gc } = g;
        for_chunks4(gx, gv, gf, gc, PARTICLE_CHUNK, |ci, gx, gv, gf, gc| {
            for i in 0..gx.len() {
                let p = ci * PARTICLE_CHUNK + i;
                let st = Stencil::new(V3(state.x[p]), inv_dx);
                let mv = V3(state.v[p]).scale(mass);
                let a = mat[p].affine;
                let mut g_x = gp[p].g_x;
                let mut g_v = V3::zero();
                let mut g_a = M3::zero();
                for ii in 0..3 {
                    for jj in 0..3 {
                        for kk in 0..3 {
                            let node = &gn[blocks.node_index([
                                st.base[0] + ii as i32,
                                st.base[1] + jj as i32,
                                st.base[2] + kk as i32,
                            ])];
                            let w = st.weight(ii, jj, kk);
                            let wg = st.weight_grad(ii, jj, kk, inv_dx);
                            let dpos = st.offset(ii, jj, kk).scale(dx);
                            let gmv = node.g_mv;
                            g_v += gmv.scale(w * mass);
                            g_a += gmv.scale(w).outer(dpos);
                            g_x += wg.scale(mass * node.g_m + gmv.dot(mv + a.mulv(dpos)));
                            g_x -= a.tmulv(gmv).scale(w);
                        }
                    }
                }
                let f = M3::from_array(state.f[p]);
                let c = M3::from_array(state.c[p]);
                let g_stress = g_a.scale(ss).cast::<f64>();
                let g_fnew = M3::from_array(gf[i]).cast::<f64>();
                let (g_f, g_c) =
                    material_point_backward(f, c, dt, &lame[objects[p] as usize], &mps[p], g_fnew, g_stress);
                gx[i] = g_x.0;
                gv[i] = g_v.scale(T::ONE).0;
                gf[i] = g_f.cast::<T>().to_array();
                gc[i] = (g_a.scale(mass) + g_c.cast::<T>()).to_array();
            }
            None::<Issue>
        });
    }
}
