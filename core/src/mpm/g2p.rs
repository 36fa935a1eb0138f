//! Grid to particle: gather velocity and the APIC affine field, advect and clamp, adopt the plastic
//! F; with the CFL and finiteness checks, and the adjoint (whose grid-side half is a block scatter
//! like P2G's).
//!
//! `v = Σ wᵢ vᵢ`, `C = (4/dx) Σ wᵢ vᵢ (i − fx)ᵀ`, `x ← clamp(x + dt·v, [lo, hi])`, `F ← F_new`.

use super::grid::{
    for_blocks, for_cell_groups, for_chunks4, gather_window, node_in_local, CellGroup, CellKernel,
    LOCAL_NODES,
};
use super::kernel::{LaneStencil, Stencil};
use super::real::{Real, M3, V3};
use super::sim::{Issue, Simulator, PARTICLE_CHUNK};
use super::{MpmError, State};

/// Velocity and affine field a particle gathers from the grid.
#[derive(Clone, Copy, Debug, Default)]
pub(crate) struct Gathered<T> {
    /// `Σ wᵢ vᵢ`.
    pub v: V3<T>,
    /// `(4/dx) Σ wᵢ vᵢ (i − fx)ᵀ`.
    pub c: M3<T>,
}

/// Velocity and `C` of the particle with stencil `st` from a node window (`off`: its base node in
/// the window). Separable sums: along `k` per row (plain and `k`-weighted), along `j` per plane,
/// then along `i`; `C = (4/dx)[Σ wᵢ vᵢ (i, j, k)ᵀ − v fxᵀ]`. The per-particle recipe (it ran
/// the forward gather before the cell groups) that [`gather_stencil_lanes`] must match bit for bit.
#[cfg(test)]
pub(crate) fn gather_stencil<T: Real>(
    st: &Stencil<T>,
    win: &[[T; 3]; LOCAL_NODES],
    off: [usize; 3],
    four_inv_dx: T,
) -> Gathered<T> {
    let two = T::from_f64(2.0);
    let kw = [st.w[2][1], two * st.w[2][2]];
    let jw = [st.w[1][1], two * st.w[1][2]];
    let iw = [st.w[0][1], two * st.w[0][2]];
    let mut v = V3::zero();
    let mut ci = V3::zero();
    let mut cj = V3::zero();
    let mut ck = V3::zero();
    for ii in 0..3 {
        let mut s = V3::zero();
        let mut sj = V3::zero();
        let mut sk = V3::zero();
        for jj in 0..3 {
            let row = node_in_local([off[0] + ii, off[1] + jj, off[2]]);
            let (a, b, c) = (V3(win[row]), V3(win[row + 1]), V3(win[row + 2]));
            let r = a.scale(st.w[2][0]) + b.scale(st.w[2][1]) + c.scale(st.w[2][2]);
            let rk = b.scale(kw[0]) + c.scale(kw[1]);
            s += r.scale(st.w[1][jj]);
            sk += rk.scale(st.w[1][jj]);
            if jj > 0 {
                sj += r.scale(jw[jj - 1]);
            }
        }
        v += s.scale(st.w[0][ii]);
        cj += sj.scale(st.w[0][ii]);
        ck += sk.scale(st.w[0][ii]);
        if ii > 0 {
            ci += s.scale(iw[ii - 1]);
        }
    }
    let cols = [ci, cj, ck];
    let mut c = M3::zero();
    for r in 0..3 {
        for col in 0..3 {
            c.0[r][col] = (cols[col].0[r] - v.0[r] * st.fx.0[col]) * four_inv_dx;
        }
    }
    Gathered { v, c }
}

/// [`gather_stencil`] for `L` particles that share a base node (`off` in the window), one per
/// lane: each lane runs exactly the scalar recipe (same operations, same order), with every node
/// value read once for all lanes.
#[inline(always)]
pub(crate) fn gather_stencil_lanes<T: Real, const L: usize>(
    st: &LaneStencil<T, L>,
    win: &[[T; 3]; LOCAL_NODES],
    off: [usize; 3],
    four_inv_dx: T,
) -> [Gathered<T>; L] {
    type Ln<T, const L: usize> = [T; L];
    // Plain loops, not `core::array::from_fn` (whose inlining has varied between builds).
    #[inline(always)]
    fn lanes<T: Real, const L: usize>(f: impl Fn(usize) -> T) -> Ln<T, L> {
        let mut o = [T::ZERO; L];
        for (l, e) in o.iter_mut().enumerate() {
            *e = f(l);
        }
        o
    }
    let two = T::from_f64(2.0);
    let w = &st.w;
    let kw: [Ln<T, L>; 2] = [w[2][1], lanes(|l| two * w[2][2][l])];
    let jw: [Ln<T, L>; 2] = [w[1][1], lanes(|l| two * w[1][2][l])];
    let iw: [Ln<T, L>; 2] = [w[0][1], lanes(|l| two * w[0][2][l])];
    let z = [[T::ZERO; L]; 3];
    let (mut v, mut ci, mut cj, mut ck) = (z, z, z, z);
    // One velocity component at a time (fewer live registers); per component exactly the scalar
    // order of operations.
    for e in 0..3 {
        let (mut ve, mut cie, mut cje, mut cke) = ([T::ZERO; L], [T::ZERO; L], [T::ZERO; L], [T::ZERO; L]);
        for ii in 0..3 {
            let (mut s, mut sj, mut sk) = ([T::ZERO; L], [T::ZERO; L], [T::ZERO; L]);
            for jj in 0..3 {
                let row = node_in_local([off[0] + ii, off[1] + jj, off[2]]);
                let (a, b, c) = (win[row][e], win[row + 1][e], win[row + 2][e]);
                for l in 0..L {
                    let r = a * w[2][0][l] + b * w[2][1][l] + c * w[2][2][l];
                    let rk = b * kw[0][l] + c * kw[1][l];
                    s[l] += r * w[1][jj][l];
                    sk[l] += rk * w[1][jj][l];
                    if jj > 0 {
                        sj[l] += r * jw[jj - 1][l];
                    }
                }
            }
            for l in 0..L {
                ve[l] += s[l] * w[0][ii][l];
                cje[l] += sj[l] * w[0][ii][l];
                cke[l] += sk[l] * w[0][ii][l];
                if ii > 0 {
                    cie[l] += s[l] * iw[ii - 1][l];
                }
            }
        }
        (v[e], ci[e], cj[e], ck[e]) = (ve, cie, cje, cke);
    }
    let cols = [ci, cj, ck];
    let mut out = [Gathered::default(); L];
    for (l, o) in out.iter_mut().enumerate() {
        for r in 0..3 {
            o.v.0[r] = v[r][l];
            for col in 0..3 {
                o.c.0[r][col] = (cols[col][r][l] - v[r][l] * st.fx[col][l]) * four_inv_dx;
            }
        }
    }
    out
}

/// Whether every entry is finite (all tested, no early exit).
#[inline(always)]
fn all_finite<T: Real>(a: &[T]) -> bool {
    a.iter().fold(true, |acc, e| acc & e.is_finite())
}

/// Particles whose adjoint inputs [`Simulator::g2p_backward`] copies at once.
const GATHER: usize = 32;

/// G2P's gather as a [`for_cell_groups`] kernel.
struct GatherKernel<T> {
    four_inv_dx: T,
}

impl<T: Real> CellKernel<T, [T; 3], Gathered<T>> for GatherKernel<T> {
    #[inline(always)]
    fn run<const L: usize>(&self, g: &CellGroup<T, L>, win: &[[T; 3]; LOCAL_NODES]) -> [Gathered<T>; L] {
        gather_stencil_lanes(&g.st, win, g.off, self.four_inv_dx)
    }
}

impl<const N: usize, T: Real> Simulator<N, T> {
    /// Gather and advect every particle in place: first, in block order, velocity and `C` from
    /// each particle block's node window ([`gather_window`]), for the particles of one cell at a
    /// time in SIMD lanes ([`for_cell_groups`]); then, in particle order, advection, clamping and the
    /// checks (the material pass left the plastic F in place).
    pub(crate) fn g2p(&mut self, state: &mut State<T>, substep: usize) -> Result<(), MpmError> {
        let (blocks, nodes) = (&self.blocks, &self.nodes);
        let k = self.k;
        let four_inv_dx = T::from_f64(4.0) * k.inv_dx;
        let limit = T::from_f64(f64::from(self.params.cfl));
        let n = state.len();
        self.gathered.resize(n, Gathered::default());
        let xs = &state.x;
        let get = |i: usize| nodes[i].v.0;
        for_cell_groups(
            blocks,
            xs,
            k.inv_dx,
            4 * PARTICLE_CHUNK,
            &mut self.gathered,
            [T::ZERO; 3],
            get,
            &GatherKernel { four_inv_dx },
        );
        let (gathered, rank) = (&self.gathered, &blocks.rank);
        // Issues name the caller's particle index (the run order is the caller's when `perm` is
        // empty), the lowest one of the substep.
        let perm = &self.order.perm[..];
        let State { x: xs, v: vs, f: fs, c: cs } = state;
        let issue = for_chunks4(xs, vs, fs, cs, PARTICLE_CHUNK, |ci, xs, vs, fs, cs| {
            let mut first: Option<Issue> = None;
            for i in 0..xs.len() {
                let p = ci * PARTICLE_CHUNK + i;
                let Gathered { v, c } = gathered[rank[p] as usize];
                let x = V3(xs[i]);
                let moved = x + v.scale(k.dt);
                let xn = V3(moved.0.map(|e| e.min(k.hi).max(k.lo)));
                // The material pass left the new F in place.
                let f = M3::from_array(fs[i]);
                let cells = v.0.iter().fold(T::ZERO, |a, e| a.max(e.abs())) * k.dt * k.inv_dx;
                // Every entry tested, without branches (so it vectorises): the same verdict as
                // the short-circuit chain.
                let finite = all_finite(&xn.0)
                    & all_finite(&v.0)
                    & all_finite(c.0.as_flattened())
                    & all_finite(f.0.as_flattened())
                    & all_finite(&moved.0);
                if !finite || cells > limit {
                    let q = perm.get(p).map_or(p, |&q| q as usize);
                    let is = if finite {
                        Issue { particle: q, cfl_bits: Some((cells.to_f64() as f32).to_bits()) }
                    } else {
                        Issue { particle: q, cfl_bits: None }
                    };
                    if first.is_none_or(|f| is < f) {
                        first = Some(is);
                    }
                }
                xs[i] = xn.0;
                vs[i] = v.0;
                cs[i] = c.to_array();
            }
            first
        });
        match issue {
            Some(is) => Err(is.into_error(substep, self.params.cfl)),
            None => Ok(()),
        }
    }

    /// Adjoint of G2P: from `dL/d(state after)` in `g`, computes G2P's share of `dL/dx` per particle
    /// (in block order) and scatters `dL/dvᵢ` into the particle blocks' local buffers, one pass per
    /// particle block. `v_out` is the velocity G2P gathered (the particles' velocity after the
    /// substep).
    pub(crate) fn g2p_backward(&mut self, state: &State<T>, v_out: &[[T; 3]], g: &State<T>) {
        let n = state.len();
        let k = self.k;
        let four_inv_dx = T::from_f64(4.0) * k.inv_dx;
        let (blocks, nodes) = (&self.blocks, &self.nodes);
        self.g_particles.resize(n, V3::zero());
        self.g_local.resize(blocks.pblocks.len() * LOCAL_NODES, [T::ZERO; 3]);
        let get = |i: usize| nodes[i].v.0;
        for_blocks(blocks, &mut self.g_local, &mut self.g_particles, &|slot, buf, gxs| {
            let mut win = [[T::ZERO; 3]; LOCAL_NODES];
            gather_window(blocks, slot, get, [T::ZERO; 3], &mut win);
            buf.iter_mut().for_each(|b| *b = [T::ZERO; 3]);
            let bc = blocks.coords(blocks.pblocks[slot]);
            let first = blocks.start[slot] as usize;
            // The particles' inputs are first copied in groups (independent loads that overlap),
            // as in P2G: the loop below would stall on each, the arrays having been written in
            // particle order, partly by the other core.
            let z3 = [T::ZERO; 3];
            let (mut xs, mut vs, mut gxo, mut gvs) = ([z3; GATHER], [z3; GATHER], [z3; GATHER], [z3; GATHER]);
            let mut gcs = [[T::ZERO; 9]; GATHER];
            for (gi, outs) in gxs.chunks_mut(GATHER).enumerate() {
                let j0 = first + gi * GATHER;
                for (q, &p) in blocks.order[j0..j0 + outs.len()].iter().enumerate() {
                    let p = p as usize;
                    (xs[q], vs[q], gxo[q], gvs[q], gcs[q]) = (state.x[p], v_out[p], g.x[p], g.v[p], g.c[p]);
                }
                for (q, out) in outs.iter_mut().enumerate() {
                    let x = V3(xs[q]);
                    let st = Stencil::new(x, k.inv_dx);
                    let off = [0, 1, 2].map(|a| st.base[a] as usize - 4 * bc[a]);
                    let (w, dw) = (&st.w, &st.dw);
                    let v = V3(vs[q]);
                    let moved = x + v.scale(k.dt);
                    let gx_out = V3(gxo[q]);
                    let mut gxm = V3::zero();
                    for a in 0..3 {
                        if moved.0[a] > k.lo && moved.0[a] < k.hi {
                            gxm.0[a] = gx_out.0[a];
                        }
                    }
                    let g_v = V3(gvs[q]) + gxm.scale(k.dt);
                    let g_c = M3::from_array(gcs[q]);
                    // qᵢ = dL/dv + (4/dx) dL/dC (i − fx) = q0 + gc4 (i, j, k), built by adds; it is both
                    // what node i's velocity adjoint receives (times wᵢ) and what dL/dx sees through ∇wᵢ
                    // (Σ ∇wᵢ (vᵢ·qᵢ), summed separably: per row along k, per plane along j, then along
                    // i); Σ wᵢ dL/dCᵀvᵢ = dL/dCᵀ v.
                    let gc4 = g_c.scale(four_inv_dx);
                    let gcols = [gc4.col(0), gc4.col(1), gc4.col(2)];
                    let q0 = g_v - gc4.mulv(st.fx);
                    let g_x0 = gxm - g_c.tmulv(v).scale(four_inv_dx * k.inv_dx);
                    let mut gs = [T::ZERO; 3];
                    for ii in 0..3 {
                        let qi = q0 + gcols[0].scale(T::from_i32(ii as i32));
                        let (mut p_ww, mut p_dw, mut p_wd) = (T::ZERO, T::ZERO, T::ZERO);
                        for jj in 0..3 {
                            let q0j = qi + gcols[1].scale(T::from_i32(jj as i32));
                            let q1j = q0j + gcols[2];
                            let q2j = q1j + gcols[2];
                            let row = node_in_local([off[0] + ii, off[1] + jj, off[2]]);
                            let s0 = V3(win[row]).dot(q0j);
                            let s1 = V3(win[row + 1]).dot(q1j);
                            let s2 = V3(win[row + 2]).dot(q2j);
                            let t_w = s0 * w[2][0] + s1 * w[2][1] + s2 * w[2][2];
                            let t_d = s0 * dw[2][0] + s1 * dw[2][1] + s2 * dw[2][2];
                            p_ww += t_w * w[1][jj];
                            p_dw += t_w * dw[1][jj];
                            p_wd += t_d * w[1][jj];
                            let wij = w[0][ii] * w[1][jj];
                            for kk in 0..3 {
                                // (Rounds like the separate scatter pass this replaced: golden bits.)
                                let q = q0j + gcols[2].scale(T::from_i32(kk as i32));
                                let val = q.scale(wij * w[2][kk]);
                                let d = &mut buf[row + kk];
                                d[0] += val.0[0];
                                d[1] += val.0[1];
                                d[2] += val.0[2];
                            }
                        }
                        gs[0] += p_ww * dw[0][ii];
                        gs[1] += p_dw * w[0][ii];
                        gs[2] += p_wd * w[0][ii];
                    }
                    *out = g_x0 + V3(gs).scale(k.inv_dx);
                }
            }
        });
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::mpm::grid::CELL_LANES;
    use crate::rng::Pcg32;

    /// The lane gather gives every particle the bits of the scalar recipe, spare lanes included.
    #[test]
    fn lane_gather_matches_scalar_bits() {
        let mut rng = Pcg32::new(7, 1);
        let mut win = [[0f32; 3]; LOCAL_NODES];
        for n in win.iter_mut() {
            *n = [0, 1, 2].map(|_| rng.range_f32(-2.0, 2.0));
        }
        let inv_dx = 64.0f32;
        let four_inv_dx = 4.0 * inv_dx;
        for (off, used) in [([0usize, 0, 0], CELL_LANES), ([3, 1, 2], 5), ([2, 3, 3], 1)] {
            // Particles of one cell: base node (4 + off) on every axis.
            let base = off.map(|o| (4 + o) as i32);
            let mut x = [[0f32; CELL_LANES]; 3];
            for l in 0..CELL_LANES {
                let src = if l < used { l } else { 0 };
                for a in 0..3 {
                    let mut r = Pcg32::new(11 + src as u64, a as u64);
                    x[a][l] = (base[a] as f32 + 0.5 + r.uniform_f32() * 0.999) / inv_dx;
                }
            }
            let lanes = gather_stencil_lanes(&LaneStencil::new(&x, base, inv_dx), &win, off, four_inv_dx);
            for (l, got) in lanes.iter().enumerate() {
                let st = Stencil::new(V3([x[0][l], x[1][l], x[2][l]]), inv_dx);
                assert_eq!(st.base, base, "lane {l} left its cell");
                let want = gather_stencil(&st, &win, off, four_inv_dx);
                assert_eq!(got.v.0.map(f32::to_bits), want.v.0.map(f32::to_bits), "v, lane {l}, off {off:?}");
                assert_eq!(
                    got.c.to_array().map(f32::to_bits),
                    want.c.to_array().map(f32::to_bits),
                    "C, lane {l}, off {off:?}"
                );
            }
        }
    }
}
