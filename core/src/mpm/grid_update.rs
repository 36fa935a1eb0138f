//! Grid update: gather the particle blocks' scatter buffers, momentum to velocity, gravity, collider
//! contact (per node, per collider in sequence, only for colliders whose reach overlaps the node
//! block), then the original's boundary conditions; and the adjoint of all of it.
//!
//! Boundaries (the original's order and bounds): on nodes with index `< band` the component pointing
//! out of the domain (negative) is zeroed, on nodes with index `> N − band` the positive one; on the
//! floor band (`y < band`, moving down) the node sticks when ground friction ≥ 99, slides with Coulomb
//! friction when it is in (0, 99), and only loses its normal component when it is 0.

use alloc::vec::Vec;

use super::contact::{contact_backward, contact_forward, PoseGrads};
use super::grid::{for_chunks, for_chunks2, gather_block, node_position, BLOCK, BLOCK_NODES};
use super::real::{Real, V3};
use super::sim::{Issue, Node, NodeAdj, Simulator};

/// Sticky-floor threshold of the ground friction (the original's 99).
const STICKY: f64 = 99.0;
/// Added under the square root of the tangential speed in the Coulomb floor (the original's 1e-8).
const FLOOR_EPS: f64 = 1e-8;

/// Boundary conditions at node `g` of an `n`-node grid. Returns the six stage inputs too, for the
/// adjoint.
#[inline(always)]
fn boundary<T: Real>(mut v: V3<T>, g: [usize; 3], n: usize, band: usize, gf: T) -> (V3<T>, [V3<T>; 6]) {
    let z = T::ZERO;
    let mut stages = [V3::zero(); 6];
    stages[0] = v;
    if g[0] < band && v.0[0] < z {
        v.0[0] = z;
    }
    stages[1] = v;
    if g[0] + band > n && v.0[0] > z {
        v.0[0] = z;
    }
    stages[2] = v;
    if g[1] < band && v.0[1] < z {
        if gf > z {
            if gf < T::from_f64(STICKY) {
                let lin = v.0[1];
                let vit = V3([v.0[0], z, v.0[2]]);
                let lit = (vit.norm2() + T::from_f64(FLOOR_EPS)).sqrt();
                v = vit.scale((T::ONE + gf * lin / lit).max(z));
            } else {
                v = V3::zero();
            }
        }
        v.0[1] = z;
    }
    stages[3] = v;
    if g[1] + band > n && v.0[1] > z {
        v.0[1] = z;
    }
    stages[4] = v;
    if g[2] < band && v.0[2] < z {
        v.0[2] = z;
    }
    stages[5] = v;
    if g[2] + band > n && v.0[2] > z {
        v.0[2] = z;
    }
    (v, stages)
}

/// Adjoint of [`boundary`].
#[inline(always)]
fn boundary_backward<T: Real>(
    st: &[V3<T>; 6],
    mut g: V3<T>,
    gn: [usize; 3],
    n: usize,
    band: usize,
    gf: T,
) -> V3<T> {
    let z = T::ZERO;
    if gn[2] + band > n && st[5].0[2] > z {
        g.0[2] = z;
    }
    if gn[2] < band && st[4].0[2] < z {
        g.0[2] = z;
    }
    if gn[1] + band > n && st[3].0[1] > z {
        g.0[1] = z;
    }
    let v = st[2];
    if gn[1] < band && v.0[1] < z {
        g.0[1] = z;
        if gf > z {
            if gf < T::from_f64(STICKY) {
                let lin = v.0[1];
                let vit = V3([v.0[0], z, v.0[2]]);
                let lit = (vit.norm2() + T::from_f64(FLOOR_EPS)).sqrt();
                let f = T::ONE + gf * lin / lit;
                if f > z {
                    let gdot = g.dot(vit);
                    let g_lin = gdot * gf / lit;
                    let g_lit = -gdot * gf * lin / (lit * lit);
                    let g_vit = g.scale(f) + vit.scale(g_lit / lit);
                    g = V3([g_vit.0[0], g_lin, g_vit.0[2]]);
                } else {
                    g = V3::zero();
                }
            } else {
                g = V3::zero();
            }
        }
    }
    if gn[0] + band > n && st[1].0[0] > z {
        g.0[0] = z;
    }
    if gn[0] < band && st[0].0[0] < z {
        g.0[0] = z;
    }
    g
}

impl<const N: usize, T: Real> Simulator<N, T> {
    /// Colliders whose reach overlaps node block `bc` (block coordinates), as a bit mask.
    #[inline]
    fn candidates(&self, bc: [usize; 3]) -> u64 {
        let dx = self.k.dx;
        let mut mask = 0u64;
        for (c, pose) in self.cur.iter().enumerate() {
            let mut d2 = T::ZERO;
            for a in 0..3 {
                let lo = T::from_i32((bc[a] * BLOCK) as i32) * dx;
                let hi = T::from_i32((bc[a] * BLOCK + BLOCK - 1) as i32) * dx;
                let p = pose.p.0[a];
                let d = if p < lo {
                    lo - p
                } else if p > hi {
                    p - hi
                } else {
                    T::ZERO
                };
                d2 += d * d;
            }
            if d2 <= self.reach[c] * self.reach[c] {
                mask |= 1 << c;
            }
        }
        mask
    }

    /// Gather + update every live node block.
    pub(crate) fn grid_update(&mut self) {
        let nn = self.blocks.n_nodes();
        let mut nodes = core::mem::take(&mut self.nodes);
        nodes.resize(nn, Node::default());
        let this = &*self;
        let (k, band, n) = (&this.k, this.params.wall_band, N);
        for_chunks(&mut nodes, BLOCK_NODES, |slot, chunk| {
            let mut acc = [[T::ZERO; 4]; BLOCK_NODES];
            gather_block(&this.blocks, slot, &this.local, &mut acc);
            let bc = this.blocks.coords(this.blocks.nblocks[slot]);
            let mask = this.candidates(bc);
            for (l, out) in chunk.iter_mut().enumerate() {
                let [m, a, b, c] = acc[l];
                let mv = V3([a, b, c]);
                let g = [bc[0] * BLOCK + l / 16, bc[1] * BLOCK + (l / 4) % 4, bc[2] * BLOCK + l % 4];
                let v = if m > k.mass_eps {
                    let mut v = mv.scale(T::ONE / m) + k.gravity.scale(k.dt);
                    let xg = node_position(g, k.dx);
                    let mut bits = mask;
                    while bits != 0 {
                        let ci = bits.trailing_zeros() as usize;
                        bits &= bits - 1;
                        if (xg - this.cur[ci].p).norm2() <= this.reach[ci] * this.reach[ci] {
                            v = contact_forward(
                                &this.shapes[ci],
                                this.friction[ci],
                                &this.cur[ci],
                                &this.next[ci],
                                xg,
                                v,
                                &k.contact,
                            );
                        }
                    }
                    boundary(v, g, n, band, k.ground_friction).0
                } else {
                    V3::zero()
                };
                *out = Node { m, mv, v };
            }
            None::<Issue>
        });
        self.nodes = nodes;
    }

    /// Adjoint of the grid update. On entry the particle blocks' `g_local` buffers hold the G2P
    /// scatter of `dL/dvᵢ`; fills `g_nodes` with `dL/dmᵢ`, `dL/d(mv)ᵢ` and returns the pose gradients
    /// per collider (current and next substep pose), summed over blocks in a fixed order.
    pub(crate) fn grid_update_backward(&mut self) -> Vec<PoseGrads<T>> {
        let nn = self.blocks.n_nodes();
        let nc = self.colliders.len();
        let cs = nc.max(1);
        let mut g_nodes = core::mem::take(&mut self.g_nodes);
        let mut g_pose = core::mem::take(&mut self.g_pose_blocks);
        g_nodes.resize(nn, NodeAdj::default());
        g_pose.resize(self.blocks.nblocks.len() * cs, PoseGrads::default());
        let this = &*self;
        let (k, band, n) = (&this.k, this.params.wall_band, N);
        for_chunks2(&mut g_nodes, BLOCK_NODES, &mut g_pose, cs, |slot, chunk, gp| {
            gp.iter_mut().for_each(|g| *g = PoseGrads::default());
            let mut acc = [[T::ZERO; 3]; BLOCK_NODES];
            gather_block(&this.blocks, slot, &this.g_local, &mut acc);
            let bc = this.blocks.coords(this.blocks.nblocks[slot]);
            let mask = this.candidates(bc);
            let mut vin = [V3::<T>::zero(); 64];
            let mut ids = [0u8; 64];
            for (l, out) in chunk.iter_mut().enumerate() {
                let node = this.nodes[slot * BLOCK_NODES + l];
                let g_v = V3(acc[l]);
                let g = [bc[0] * BLOCK + l / 16, bc[1] * BLOCK + (l / 4) % 4, bc[2] * BLOCK + l % 4];
                let (g_m, g_mv) = if node.m > k.mass_eps {
                    let inv_m = T::ONE / node.m;
                    let mut v = node.mv.scale(inv_m) + k.gravity.scale(k.dt);
                    let xg = node_position(g, k.dx);
                    let mut cnt = 0;
                    let mut bits = mask;
                    while bits != 0 {
                        let ci = bits.trailing_zeros() as usize;
                        bits &= bits - 1;
                        if (xg - this.cur[ci].p).norm2() <= this.reach[ci] * this.reach[ci] {
                            vin[cnt] = v;
                            ids[cnt] = ci as u8;
                            cnt += 1;
                            v = contact_forward(
                                &this.shapes[ci],
                                this.friction[ci],
                                &this.cur[ci],
                                &this.next[ci],
                                xg,
                                v,
                                &k.contact,
                            );
                        }
                    }
                    let (_, stages) = boundary(v, g, n, band, k.ground_friction);
                    let mut gg = boundary_backward(&stages, g_v, g, n, band, k.ground_friction);
                    for j in (0..cnt).rev() {
                        let ci = ids[j] as usize;
                        if let Some(gi) = contact_backward(
                            &this.shapes[ci],
                            this.friction[ci],
                            &this.cur[ci],
                            &this.next[ci],
                            xg,
                            vin[j],
                            &k.contact,
                            gg,
                            &mut gp[ci],
                        ) {
                            gg = gi;
                        }
                    }
                    (-(node.mv.dot(gg)) * inv_m * inv_m, gg.scale(inv_m))
                } else {
                    (T::ZERO, V3::zero())
                };
                *out = NodeAdj { g_m, g_mv };
            }
            None::<Issue>
        });
        let mut per = alloc::vec![PoseGrads::default(); nc];
        for slot in 0..self.blocks.nblocks.len() {
            for (c, acc) in per.iter_mut().enumerate() {
                acc.add(&g_pose[slot * cs + c]);
            }
        }
        self.g_nodes = g_nodes;
        self.g_pose_blocks = g_pose;
        per
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Central differences of the boundary conditions' adjoint on the Coulomb floor and the walls.
    #[test]
    fn boundary_adjoint_matches_central_differences() {
        let n = 16;
        let cases: [([usize; 3], [f64; 3], f64); 5] = [
            ([5, 1, 5], [0.3, -0.2, 0.1], 2.0),
            ([5, 1, 5], [0.3, -0.02, -0.2], 0.5),
            ([1, 8, 15], [-0.3, 0.2, 0.1], 2.0),
            ([14, 14, 1], [0.3, 0.2, -0.1], 2.0),
            ([5, 1, 5], [0.3, -0.2, 0.1], 500.0),
        ];
        for (g, v, gf) in cases {
            let gout = V3([0.7, -0.3, 0.4]);
            let f = |v: V3<f64>| boundary(v, g, n, 3, gf).0.dot(gout);
            let (_, st) = boundary(V3(v), g, n, 3, gf);
            let an = boundary_backward(&st, gout, g, n, 3, gf);
            for a in 0..3 {
                let h = 1e-7;
                let mut vp = V3(v);
                vp.0[a] += h;
                let mut vm = V3(v);
                vm.0[a] -= h;
                let fd = (f(vp) - f(vm)) / (2.0 * h);
                assert!((fd - an.0[a]).abs() < 1e-6, "{g:?} {a}: {fd} vs {}", an.0[a]);
            }
        }
    }
}
