//! The sparse block grid and the deterministic parallel loops.
//!
//! The `N³` grid is cut into blocks of `4³` nodes. Each substep the particles are binned by the block
//! of their base node (a stable counting sort: inside a block they keep increasing particle index).
//! A particle's 3×3×3 stencil spans its block and the next one along each axis, so P2G scatters each
//! particle block into its own `6³` local buffer — no atomics, no shared writes — and every node block
//! then gathers the (at most 8) local buffers that overlap it, always in the same order. The sum a
//! node receives therefore depends only on the particle positions, never on the thread count.
//!
//! Only node blocks next to a particle block exist: their nodes live contiguously in compact arrays
//! (`slot * 64 + local index`), so no substep sweeps the whole grid.

use alloc::vec::Vec;

use super::kernel::LaneStencil;
use super::real::{Real, V3};

/// Block edge, in nodes.
pub const BLOCK: usize = 4;
/// Nodes per block.
pub const BLOCK_NODES: usize = BLOCK * BLOCK * BLOCK;
/// Edge of a particle block's local scatter buffer (block plus the two-node stencil overhang).
pub const LOCAL: usize = BLOCK + 2;
/// Nodes in a local scatter buffer.
pub const LOCAL_NODES: usize = LOCAL * LOCAL * LOCAL;
/// Particles whose base nodes [`Blocks::rebuild`] computes together.
const BIN_CHUNK: usize = 16;
/// Marks an absent block in the dense slot maps.
pub const NONE: u32 = u32::MAX;

/// A value on a 64-byte boundary. A hot SIMD kernel keeps one such local so that LLVM realigns
/// its stack frame and its spilled 512-bit registers get aligned slots: otherwise their alignment
/// is whatever the caller's stack depth leaves (16 bytes guaranteed), and spills that straddle
/// cache lines made the same kernel about 25 % slower on a rayon worker than on the main thread.
#[cfg(all(feature = "std", target_arch = "x86_64"))]
#[repr(C, align(64))]
pub(crate) struct Align64<T>(pub T);

/// Make the enclosing function realign its stack frame to 64 bytes (see [`Align64`]): a 64-byte
/// aligned local whose address escapes, so the compiler cannot drop it. Costs one store per call.
#[cfg(all(feature = "std", target_arch = "x86_64"))]
macro_rules! realign_frame {
    () => {
        let frame = $crate::mpm::grid::Align64(0u8);
        core::hint::black_box(&frame);
    };
}
#[cfg(all(feature = "std", target_arch = "x86_64"))]
pub(crate) use realign_frame;

/// Runs `f` compiled for AVX2 where the CPU has it (x86-64 with std), else as it is: for the
/// portable passes, which are otherwise built for the baseline target (SSE2, two-operand code) and
/// ran so on CPUs without AVX-512 (Zen 3: P2G 0.55 ms per substep at 1 thread). Nothing is fused
/// or reassociated at any width, so the bits do not depend on the path. `f` is called once from
/// the wrapper, which lets LLVM inline it there and compile its body with the wider registers.
#[inline(always)]
pub(crate) fn with_avx2<R>(f: impl FnOnce() -> R) -> R {
    #[cfg(all(feature = "std", target_arch = "x86_64"))]
    {
        #[target_feature(enable = "avx2")]
        unsafe fn avx2<R>(f: impl FnOnce() -> R) -> R {
            realign_frame!();
            f()
        }
        if std::is_x86_feature_detected!("avx2") {
            // SAFETY: the CPU supports AVX2 (checked just above).
            return unsafe { avx2(f) };
        }
    }
    f()
}

/// Index of a node inside its block.
#[inline(always)]
pub fn node_in_block(l: [usize; 3]) -> usize {
    (l[0] * BLOCK + l[1]) * BLOCK + l[2]
}

/// Index of a node inside a local scatter buffer.
#[inline(always)]
pub fn node_in_local(l: [usize; 3]) -> usize {
    (l[0] * LOCAL + l[1]) * LOCAL + l[2]
}

/// Binning of particles into blocks and the list of live node blocks.
#[derive(Clone, Debug, Default)]
pub struct Blocks {
    /// Blocks per axis (`N / 4`).
    pub nb: usize,
    /// Particle indices grouped by block (stable).
    pub order: Vec<u32>,
    /// Inverse of `order`: `order[rank[p]] == p`.
    pub rank: Vec<u32>,
    /// `order[start[s]..start[s + 1]]` are the particles of particle block slot `s`.
    pub start: Vec<u32>,
    /// Particle block ids (ascending) that hold particles.
    pub pblocks: Vec<u32>,
    /// Dense map block id → particle block slot, or [`NONE`].
    pub pslot: Vec<u32>,
    /// Node block ids (ascending) that some particle's stencil reaches.
    pub nblocks: Vec<u32>,
    /// Dense map block id → node block slot, or [`NONE`].
    pub nslot: Vec<u32>,
    counts: Vec<u32>,
    block_of: Vec<u32>,
    /// Per particle in block order: its base node's cell in the block ([`node_in_block`]), which
    /// the cell-group passes sort by (computed here once, with the binning, instead of per pass).
    pub cell: Vec<u8>,
    cell_of: Vec<u8>,
}

impl Blocks {
    /// Empty binning for a grid of `n` nodes per axis (`n` a multiple of 4).
    pub fn new(n: usize) -> Self {
        let nb = n / BLOCK;
        let total = nb * nb * nb;
        Self {
            nb,
            order: Vec::new(),
            rank: Vec::new(),
            start: Vec::new(),
            pblocks: Vec::new(),
            pslot: alloc::vec![NONE; total],
            nblocks: Vec::new(),
            nslot: alloc::vec![NONE; total],
            counts: alloc::vec![0; total],
            block_of: Vec::new(),
            cell: Vec::new(),
            cell_of: Vec::new(),
        }
    }

    /// Block coordinates of a block id.
    #[inline(always)]
    pub fn coords(&self, id: u32) -> [usize; 3] {
        let id = id as usize;
        let nb = self.nb;
        [id / (nb * nb), (id / nb) % nb, id % nb]
    }

    /// Block id of block coordinates.
    #[inline(always)]
    pub fn id(&self, b: [usize; 3]) -> usize {
        (b[0] * self.nb + b[1]) * self.nb + b[2]
    }

    /// Compact index of grid node `g` (which must lie in a live node block).
    #[inline(always)]
    pub fn node_index(&self, g: [i32; 3]) -> usize {
        let b = [(g[0] as usize) / BLOCK, (g[1] as usize) / BLOCK, (g[2] as usize) / BLOCK];
        let l = [(g[0] as usize) % BLOCK, (g[1] as usize) % BLOCK, (g[2] as usize) % BLOCK];
        self.nslot[self.id(b)] as usize * BLOCK_NODES + node_in_block(l)
    }

    /// Compact indices of the 27 stencil nodes of a particle with base node `base`, in `(i, j, k)`
    /// order (`k` fastest).
    #[inline(always)]
    pub fn stencil_indices(&self, base: [i32; 3]) -> [u32; 27] {
        let nb = self.nb;
        let mut blk = [[0usize; 3]; 3];
        let mut loc = [[0usize; 3]; 3];
        for a in 0..3 {
            for i in 0..3 {
                let g = base[a] as usize + i;
                blk[a][i] = g / BLOCK;
                loc[a][i] = g % BLOCK;
            }
        }
        let mut out = [0u32; 27];
        for i in 0..3 {
            for j in 0..3 {
                let row = (blk[0][i] * nb + blk[1][j]) * nb;
                let lrow = (loc[0][i] * BLOCK + loc[1][j]) * BLOCK;
                for k in 0..3 {
                    let slot = self.nslot[row + blk[2][k]] as usize;
                    out[(i * 3 + j) * 3 + k] = (slot * BLOCK_NODES + lrow + loc[2][k]) as u32;
                }
            }
        }
        out
    }

    /// Bin the particles at positions `x` by the block of their base node ([`base_node`]'s recipe;
    /// every base node inside `[0, N − 3]`).
    ///
    /// [`base_node`]: super::kernel::base_node
    pub fn rebuild<T: Real>(&mut self, x: &[[T; 3]], inv_dx: T) {
        for &b in &self.pblocks {
            self.pslot[b as usize] = NONE;
        }
        for &b in &self.nblocks {
            self.nslot[b as usize] = NONE;
        }
        self.counts.iter_mut().for_each(|c| *c = 0);
        let n = x.len();
        self.block_of.resize(n, 0);
        self.cell_of.resize(n, 0);
        let nb = self.nb;
        // Base nodes of `BIN_CHUNK` particles at a time from their flat coordinates, in
        // straight-line code the compiler vectorises (per particle through an iterator, the binning
        // took 30 ns a particle).
        let h = T::from_f64(0.5);
        // Counts by runs of equal blocks (the particles arrive sorted by block at the start of an
        // environment step, and mostly stay so): incrementing `counts[id]` per particle chained
        // every increment through memory.
        let (mut run_id, mut run_n) = (0usize, 0u32);
        let counts = &mut self.counts[..];
        let chunks = x.chunks(BIN_CHUNK).zip(self.block_of.chunks_mut(BIN_CHUNK));
        for ((xs, ids), cells) in chunks.zip(self.cell_of.chunks_mut(BIN_CHUNK)) {
            let mut flat = [T::ZERO; 3 * BIN_CHUNK];
            flat[..3 * xs.len()].copy_from_slice(xs.as_flattened());
            let mut base = [0i32; 3 * BIN_CHUNK];
            for (b, &v) in base.iter_mut().zip(&flat) {
                *b = (v * inv_dx - h).floor_i32(); // `base_node`'s recipe
            }
            for (q, (id, cell)) in ids.iter_mut().zip(cells.iter_mut()).enumerate() {
                let g = [0, 1, 2].map(|a| base[3 * q + a] as usize);
                let b = g.map(|c| c / BLOCK);
                let bid = (b[0] * nb + b[1]) * nb + b[2];
                *id = bid as u32;
                *cell = node_in_block(g.map(|c| c % BLOCK)) as u8;
                if bid == run_id {
                    run_n += 1;
                } else {
                    counts[run_id] += run_n;
                    (run_id, run_n) = (bid, 1);
                }
            }
        }
        counts[run_id] += run_n;
        self.pblocks.clear();
        self.start.clear();
        let mut acc = 0u32;
        for (id, c) in self.counts.iter_mut().enumerate() {
            if *c > 0 {
                self.pslot[id] = self.pblocks.len() as u32;
                self.pblocks.push(id as u32);
                self.start.push(acc);
                let n = *c;
                *c = acc; // becomes the write cursor
                acc += n;
            }
        }
        self.start.push(acc);
        // Every entry of the three is written below (no clearing first).
        self.order.resize(n, 0);
        self.rank.resize(n, 0);
        self.cell.resize(n, 0);
        // Local slices: writes through one no longer make the compiler reload the others' pointers.
        let (order, rank, cell) = (&mut self.order[..], &mut self.rank[..], &mut self.cell[..]);
        let (counts, cell_of) = (&mut self.counts[..], &self.cell_of[..]);
        // The write cursor of a run of equal blocks lives in a register (as the counts above).
        let (mut cur_id, mut cur) = (NONE, 0u32);
        for (p, &id) in self.block_of.iter().enumerate() {
            if id != cur_id {
                if cur_id != NONE {
                    counts[cur_id as usize] = cur;
                }
                (cur_id, cur) = (id, counts[id as usize]);
            }
            order[cur as usize] = p as u32;
            rank[p] = cur;
            cell[cur as usize] = cell_of[p];
            cur += 1;
        }
        // Node blocks: each particle block reaches itself and its +1 neighbours.
        for &id in &self.pblocks {
            let b = self.coords(id);
            for o in 0..8usize {
                let n = [b[0] + (o >> 2), b[1] + ((o >> 1) & 1), b[2] + (o & 1)];
                if n[0] < nb && n[1] < nb && n[2] < nb {
                    let nid = self.id(n);
                    self.nslot[nid] = 0;
                }
            }
        }
        self.nblocks.clear();
        for id in 0..self.nslot.len() {
            if self.nslot[id] != NONE {
                self.nslot[id] = self.nblocks.len() as u32;
                self.nblocks.push(id as u32);
            }
        }
    }

    /// Bytes held (capacities of every buffer).
    pub fn bytes(&self) -> usize {
        4 * (self.order.capacity()
            + self.rank.capacity()
            + self.start.capacity()
            + self.pblocks.capacity()
            + self.pslot.capacity()
            + self.nblocks.capacity()
            + self.nslot.capacity()
            + self.counts.capacity()
            + self.block_of.capacity())
            + self.cell.capacity()
            + self.cell_of.capacity()
    }

    /// Number of live node-block nodes.
    pub fn n_nodes(&self) -> usize {
        self.nblocks.len() * BLOCK_NODES
    }
}

/// Gather, for node block `slot`, the local scatter buffers of the particle blocks that overlap it,
/// summing into `out` (length 64) in a fixed order; `W` values per node.
#[inline]
pub fn gather_block<T: Real, const W: usize>(
    blocks: &Blocks,
    slot: usize,
    local: &[[T; W]],
    out: &mut [[T; W]],
) {
    for o in out.iter_mut() {
        *o = [T::ZERO; W];
    }
    let b = blocks.coords(blocks.nblocks[slot]);
    for o in 0..8usize {
        let off = [o >> 2, (o >> 1) & 1, o & 1];
        if (0..3).any(|a| b[a] < off[a]) {
            continue;
        }
        let pb = [b[0] - off[0], b[1] - off[1], b[2] - off[2]];
        let ps = blocks.pslot[blocks.id(pb)];
        if ps == NONE {
            continue;
        }
        let buf = &local[ps as usize * LOCAL_NODES..(ps as usize + 1) * LOCAL_NODES];
        // Nodes of this block with local index l + 4·off < 6 in the particle block's buffer.
        let range = |a: usize| if off[a] == 1 { 0..LOCAL - BLOCK } else { 0..BLOCK };
        for lx in range(0) {
            for ly in range(1) {
                for lz in range(2) {
                    let src =
                        &buf[node_in_local([lx + BLOCK * off[0], ly + BLOCK * off[1], lz + BLOCK * off[2]])];
                    let dst = &mut out[node_in_block([lx, ly, lz])];
                    for c in 0..W {
                        dst[c] += src[c];
                    }
                }
            }
        }
    }
}

/// Particle block slot of the particle at position `j` of [`Blocks::order`] (`hint`: a slot at or
/// before it, for the forward scan).
#[inline(always)]
pub fn slot_of_rank(blocks: &Blocks, j: usize, mut hint: usize) -> usize {
    while blocks.start[hint + 1] as usize <= j {
        hint += 1;
    }
    hint
}

/// Copy the `6³` window of node values that the particles of particle block `slot` can reach
/// (its node block and the `+1` neighbours; nodes of absent blocks read as `zero`) into `out`,
/// laid out like a local scatter buffer ([`node_in_local`]). `get(i)` reads compact node `i`.
#[inline]
pub fn gather_window<V: Copy>(
    blocks: &Blocks,
    slot: usize,
    get: impl Fn(usize) -> V,
    zero: V,
    out: &mut [V; LOCAL_NODES],
) {
    let bc = blocks.coords(blocks.pblocks[slot]);
    let nb = blocks.nb;
    for o in 0..8usize {
        let off = [o >> 2, (o >> 1) & 1, o & 1];
        let b = [bc[0] + off[0], bc[1] + off[1], bc[2] + off[2]];
        let ns = if b[0] < nb && b[1] < nb && b[2] < nb { blocks.nslot[blocks.id(b)] } else { NONE };
        let range = |a: usize| if off[a] == 1 { 0..LOCAL - BLOCK } else { 0..BLOCK };
        for lx in range(0) {
            for ly in range(1) {
                for lz in range(2) {
                    let dst = node_in_local([lx + BLOCK * off[0], ly + BLOCK * off[1], lz + BLOCK * off[2]]);
                    out[dst] = if ns == NONE {
                        zero
                    } else {
                        get(ns as usize * BLOCK_NODES + node_in_block([lx, ly, lz]))
                    };
                }
            }
        }
    }
}

/// Particles per lane group of [`for_cell_groups`] (one AVX2 register of `f32`).
pub const CELL_LANES: usize = 8;

/// Particles per lane group of [`for_cell_groups`] for a cell's last few particles (one SSE
/// register of `f32`).
pub const CELL_LANES_HALF: usize = CELL_LANES / 2;

/// Up to `L` ([`CELL_LANES`], or [`CELL_LANES_HALF`] for the last few of a cell) particles of one
/// block that share a base node, one per lane ([`for_cell_groups`]); lanes from `n` on repeat
/// lane 0.
pub struct CellGroup<T, const L: usize = CELL_LANES> {
    /// The lanes' stencils.
    pub st: LaneStencil<T, L>,
    /// Real lanes.
    pub n: usize,
    /// The common base node in the block's node window ([`node_in_local`] coordinates).
    pub off: [usize; 3],
    /// Rank of each lane's particle in block order.
    pub rank: [usize; L],
    /// Index of each lane's particle.
    pub particle: [usize; L],
}

/// The per-group computation of a [`for_cell_groups`] pass. A trait with an always-inlined method
/// rather than a closure: the pass body is compiled for AVX2, and a closure the compiler left out
/// of line (as it did with both kernels) ran in baseline SSE instead.
pub trait CellKernel<T, V, O>: Sync {
    /// One result per lane of `g`, from the block's node window `win` (lanes compute
    /// independently, so the lane count changes no bits).
    fn run<const L: usize>(&self, g: &CellGroup<T, L>, win: &[V; LOCAL_NODES]) -> [O; L];
}

/// A block-ordered pass that hands `each` up to [`CELL_LANES`] particles at a time that share one
/// base node (so the same 27 window nodes), as a [`CellGroup`]. Lanes then read every node value
/// once for all of them instead of once per particle. `each` returns one entry per lane; the real
/// ones land at the particles' ranks. Per-particle results, so the grouping changes no bits.
#[inline]
pub fn for_cell_groups<T: Real, V: Copy + Send + Sync, O: Copy + Send>(
    blocks: &Blocks,
    xs: &[[T; 3]],
    inv_dx: T,
    chunk: usize,
    out: &mut [O],
    zero: V,
    get: impl Fn(usize) -> V + Sync + Send,
    each: &impl CellKernel<T, V, O>,
) {
    for_chunks(out, chunk, |ci, out| {
        // Same code compiled for wider registers when the CPU has them; nothing is fused, so the
        // bits do not depend on the path.
        #[cfg(all(feature = "std", target_arch = "x86_64"))]
        {
            #[target_feature(enable = "avx2")]
            #[allow(clippy::too_many_arguments)]
            unsafe fn avx2<T: Real, V: Copy, O: Copy>(
                blocks: &Blocks,
                xs: &[[T; 3]],
                inv_dx: T,
                first: usize,
                out: &mut [O],
                zero: V,
                get: &impl Fn(usize) -> V,
                each: &impl CellKernel<T, V, O>,
            ) {
                realign_frame!();
                cell_groups_chunk(blocks, xs, inv_dx, first, out, zero, get, each)
            }
            if std::is_x86_feature_detected!("avx2") {
                // SAFETY: the CPU supports AVX2 (checked just above).
                unsafe { avx2(blocks, xs, inv_dx, ci * chunk, out, zero, &get, each) };
                return None::<()>;
            }
        }
        cell_groups_chunk(blocks, xs, inv_dx, ci * chunk, out, zero, &get, each);
        None::<()>
    });
}

/// Most entries of one [`for_cell_groups`] chunk.
pub(crate) const MAX_CELL_CHUNK: usize = 1024;

/// One chunk of [`for_cell_groups`]: entries `first..first + out.len()` in block order.
#[inline(always)]
#[allow(clippy::too_many_arguments)]
pub(crate) fn cell_groups_chunk<T: Real, V: Copy, O: Copy>(
    blocks: &Blocks,
    xs: &[[T; 3]],
    inv_dx: T,
    first: usize,
    out: &mut [O],
    zero: V,
    get: &impl Fn(usize) -> V,
    each: &impl CellKernel<T, V, O>,
) {
    assert!(
        out.len() <= MAX_CELL_CHUNK,
        "cell-group chunk of {} entries (at most {MAX_CELL_CHUNK})",
        out.len()
    );
    let mut win = [zero; LOCAL_NODES];
    // Per entry of a block segment: its cell in the block (0..64); then the entries sorted by cell
    // (stable: rank order inside a cell).
    let mut cell = [0u8; MAX_CELL_CHUNK];
    let mut sorted = [0u16; MAX_CELL_CHUNK];
    // The kernels' AVX2 builds (f32) take 8 lanes at the cost of 4, so no group is halved there.
    #[cfg(all(feature = "std", target_arch = "x86_64"))]
    let halve = !(core::any::TypeId::of::<T>() == core::any::TypeId::of::<f32>()
        && std::is_x86_feature_detected!("avx2"));
    #[cfg(not(all(feature = "std", target_arch = "x86_64")))]
    let halve = true;
    let end = first + out.len();
    let mut j0 = first;
    let mut slot = 0;
    while j0 < end {
        slot = slot_of_rank(blocks, j0, slot);
        let j1 = (blocks.start[slot + 1] as usize).min(end);
        gather_window(blocks, slot, get, zero, &mut win);
        let bc = blocks.coords(blocks.pblocks[slot]);
        // The binning's cell of each particle: `xs` are the positions it binned.
        #[cfg(debug_assertions)]
        for j in j0..j1 {
            let b = super::kernel::base_node(V3(xs[blocks.order[j] as usize]), inv_dx);
            let c = node_in_block([0, 1, 2].map(|a| b[a] as usize - BLOCK * bc[a]));
            assert_eq!(blocks.cell[j] as usize, c, "binning's cell of block-order entry {j}");
        }
        let counts = sort_segment_by_cell(blocks, j0, j1, &mut cell, &mut sorted);
        let mut g0 = 0;
        while g0 < j1 - j0 {
            let c = cell[sorted[g0] as usize] as usize;
            let run_end = counts[c] as usize;
            let g1 = run_end.min(g0 + CELL_LANES);
            let n = g1 - g0;
            let off = [c / (BLOCK * BLOCK), (c / BLOCK) % BLOCK, c % BLOCK];
            let base = [0, 1, 2].map(|a| (BLOCK * bc[a] + off[a]) as i32);
            // A cell's last few particles run in half as many lanes (a third of the groups hold
            // at most half a register's worth): same lanes, same bits, half the work.
            let pos = |l: usize| j0 + sorted[g0 + if l < n { l } else { 0 }] as usize;
            let store = |l: usize, r: O| out[j0 + sorted[g0 + l] as usize - first] = r;
            if halve && n <= CELL_LANES_HALF {
                run_group::<T, V, O, CELL_LANES_HALF>(
                    blocks, xs, inv_dx, base, off, n, pos, &win, each, store,
                );
            } else {
                run_group::<T, V, O, CELL_LANES>(blocks, xs, inv_dx, base, off, n, pos, &win, each, store);
            }
            g0 = g1;
        }
        j0 = j1;
    }
}

/// Sorts the block-order entries `j0..j1`, all of one particle block, by the binning's cell of each
/// (stable: rank order inside a cell): `cell[j − j0]` receives entry `j`'s cell and `sorted` the
/// entries' offsets from `j0` by cell. Returns `counts`, whose entry `c` is the end of cell `c`'s
/// run in `sorted` (a counting sort; the cell-group and cell-pair passes share it).
#[inline(always)]
pub(crate) fn sort_segment_by_cell(
    blocks: &Blocks,
    j0: usize,
    j1: usize,
    cell: &mut [u8],
    sorted: &mut [u16],
) -> [u16; BLOCK_NODES + 1] {
    let mut counts = [0u16; BLOCK_NODES + 1];
    for j in j0..j1 {
        let c = blocks.cell[j] as usize;
        cell[j - j0] = c as u8;
        counts[c + 1] += 1;
    }
    for c in 0..BLOCK_NODES {
        counts[c + 1] += counts[c];
    }
    for j in j0..j1 {
        let c = &mut counts[cell[j - j0] as usize];
        sorted[*c as usize] = (j - j0) as u16;
        *c += 1;
    }
    counts
}

/// `each` on the [`CellGroup`] of the particles at block-order positions `pos(0..L)` with base node
/// `base`; `store(l, result)` for the `n` real lanes.
#[inline(always)]
#[allow(clippy::too_many_arguments)]
fn run_group<T: Real, V: Copy, O: Copy, const L: usize>(
    blocks: &Blocks,
    xs: &[[T; 3]],
    inv_dx: T,
    base: [i32; 3],
    off: [usize; 3],
    n: usize,
    pos: impl Fn(usize) -> usize,
    win: &[V; LOCAL_NODES],
    each: &impl CellKernel<T, V, O>,
    mut store: impl FnMut(usize, O),
) {
    let mut x = [[T::ZERO; L]; 3];
    let (mut rank, mut particle) = ([0; L], [0; L]);
    for l in 0..L {
        let j = pos(l);
        let p = blocks.order[j] as usize;
        (rank[l], particle[l]) = (j, p);
        for a in 0..3 {
            x[a][l] = xs[p][a];
        }
    }
    let group = CellGroup { st: LaneStencil::new(&x, base, inv_dx), n, off, rank, particle };
    let res = each.run(&group, win);
    for (l, r) in res.into_iter().enumerate().take(n) {
        store(l, r);
    }
}

/// The values `get(node)` the lanes of a cell group read along one window row from `row`, in lanes: `[node][lane]` of nodes `row..row + 3`, or `row + 1..row + 4` for a shifted lane. (The fourth
/// node exists whenever a lane is shifted, `off[2] ≤ 2` then; otherwise the last window node stands
/// in.) One component at a time, so each register is a blend of two broadcasts and the kernels
/// index nothing at run time (a `[node][component][lane]` array went through the stack).
#[inline(always)]
pub(crate) fn row_lanes<V: Copy, T: Copy, const L: usize>(
    win: &[V; LOCAL_NODES],
    row: usize,
    shift: &[bool; L],
    get: impl Fn(&V) -> T,
) -> [[T; L]; 3] {
    let n = [&win[row], &win[row + 1], &win[row + 2], &win[(row + 3).min(LOCAL_NODES - 1)]].map(get);
    let mut out = [[n[0]; L]; 3];
    for (k, o) in out.iter_mut().enumerate() {
        // Both values splatted first: selecting between the two loads, the compiler selected
        // between their addresses and gathered.
        let (lo, hi) = ([n[k]; L], [n[k + 1]; L]);
        for l in 0..L {
            o[l] = if shift[l] { hi[l] } else { lo[l] };
        }
    }
    out
}

/// `(a(), b())`, the two run side by side with `rayon` (one after the other without it). Inside an
/// environment step's team (see [`super::team`]) `a` is offered to the other threads while this
/// one runs `b`.
#[inline]
pub fn join<A: Send, B: Send>(a: impl FnOnce() -> A + Send, b: impl FnOnce() -> B + Send) -> (A, B) {
    #[cfg(feature = "rayon")]
    {
        use super::team::{mode, Mode};
        match mode() {
            Mode::Team(t) => t.join(a, b),
            Mode::Serial => (a(), b()),
            Mode::Rayon => rayon::join(a, b),
        }
    }
    #[cfg(not(feature = "rayon"))]
    {
        (a(), b())
    }
}

/// Run `f` — a whole environment step — with the pool's threads as one team that spins between the
/// step's parallel passes instead of forking and joining at each ([`super::team`]); just `f()`
/// without `rayon`. Same results either way.
#[inline]
pub fn on_team<R: Send>(f: impl FnOnce() -> R + Send) -> R {
    #[cfg(feature = "rayon")]
    {
        super::team::with_team(f)
    }
    #[cfg(not(feature = "rayon"))]
    {
        f()
    }
}

/// Run `f(i)` for every `i` in `0..count`, in parallel with `rayon` (on the step's team inside
/// one); the smallest error any `i` reported (by `Ord`), so errors are deterministic too.
#[inline]
fn for_indices<E: Send + Ord, F>(count: usize, f: F) -> Option<E>
where
    F: Fn(usize) -> Option<E> + Sync + Send,
{
    #[cfg(feature = "rayon")]
    {
        use super::team::{mode, Mode, MAX_CHUNKS};
        use rayon::prelude::*;
        match mode() {
            Mode::Team(t) => {
                let first = std::sync::Mutex::new(None::<E>);
                // A pass of more chunks than a claim word counts goes out in pieces.
                for base in (0..count).step_by(MAX_CHUNKS) {
                    t.for_each(MAX_CHUNKS.min(count - base), &|i| {
                        if let Some(e) = f(base + i) {
                            let mut m = first.lock().unwrap_or_else(|p| p.into_inner());
                            if m.as_ref().is_none_or(|m| e < *m) {
                                *m = Some(e);
                            }
                        }
                    });
                }
                first.into_inner().unwrap_or_else(|p| p.into_inner())
            }
            Mode::Serial => (0..count).filter_map(f).min(),
            Mode::Rayon => (0..count).into_par_iter().filter_map(f).min(),
        }
    }
    #[cfg(not(feature = "rayon"))]
    {
        (0..count).filter_map(f).min()
    }
}

/// A slice handed out in disjoint chunks of `n` (the last one shorter) to parallel loops.
struct Chunks<'a, A> {
    ptr: *mut A,
    len: usize,
    n: usize,
    _slice: core::marker::PhantomData<&'a mut [A]>,
}

// SAFETY: a `Chunks` only hands out disjoint `&mut` chunks of a slice of `Send` elements (see `get`).
unsafe impl<A: Send> Sync for Chunks<'_, A> {}

impl<'a, A> Chunks<'a, A> {
    fn new(a: &'a mut [A], n: usize) -> Self {
        assert!(n > 0, "chunk size must be positive");
        Chunks { ptr: a.as_mut_ptr(), len: a.len(), n, _slice: core::marker::PhantomData }
    }

    fn count(&self) -> usize {
        self.len.div_ceil(self.n)
    }

    /// Chunk `i` (`i < count()`).
    ///
    /// # Safety
    /// No two live results may have the same `i`: the loops below pass each `i` once.
    #[allow(clippy::mut_from_ref)]
    unsafe fn get(&self, i: usize) -> &'a mut [A] {
        let s = i * self.n;
        assert!(s < self.len, "chunk {i} past the end");
        // SAFETY: in bounds (checked), and disjoint from every other chunk (the caller's promise).
        unsafe { core::slice::from_raw_parts_mut(self.ptr.add(s), self.n.min(self.len - s)) }
    }
}

/// Run `f(chunk_index, a_chunk)` over chunks of `a` of size `n`, in parallel with `rayon`.
/// Returns the smallest error any chunk reported (by `key`), so errors are deterministic too.
#[inline]
pub fn for_chunks<A: Send, E: Send + Ord, F>(a: &mut [A], n: usize, f: F) -> Option<E>
where
    F: Fn(usize, &mut [A]) -> Option<E> + Sync + Send,
{
    let a = Chunks::new(a, n);
    // SAFETY: `for_indices` passes each index once.
    for_indices(a.count(), |i| f(i, unsafe { a.get(i) }))
}

/// Run `f(chunk_index)` for the chunks `0..n.div_ceil(chunk)` of `n` items, in parallel with
/// `rayon`, for passes that write through their own indexing; the smallest error, as
/// [`for_chunks`].
#[inline]
pub fn for_ranges<E: Send + Ord, F>(n: usize, chunk: usize, f: F) -> Option<E>
where
    F: Fn(usize) -> Option<E> + Sync + Send,
{
    for_indices(n.div_ceil(chunk), f)
}

/// Like [`for_chunks`] over two arrays chunked in lock-step (as many chunks as the shorter has).
#[inline]
pub fn for_chunks2<A: Send, B: Send, E: Send + Ord, F>(
    a: &mut [A],
    na: usize,
    b: &mut [B],
    nb: usize,
    f: F,
) -> Option<E>
where
    F: Fn(usize, &mut [A], &mut [B]) -> Option<E> + Sync + Send,
{
    let (a, b) = (Chunks::new(a, na), Chunks::new(b, nb));
    // SAFETY: `for_indices` passes each index once.
    for_indices(a.count().min(b.count()), |i| unsafe { f(i, a.get(i), b.get(i)) })
}

/// Like [`for_chunks`] over three arrays chunked in lock-step (`a` and `b` by `n`, `c` by `nc`).
#[inline]
pub fn for_chunks3<A: Send, B: Send, C: Send, E: Send + Ord, F>(
    a: &mut [A],
    b: &mut [B],
    c: &mut [C],
    n: usize,
    nc: usize,
    f: F,
) -> Option<E>
where
    F: Fn(usize, &mut [A], &mut [B], &mut [C]) -> Option<E> + Sync + Send,
{
    let (a, b, c) = (Chunks::new(a, n), Chunks::new(b, n), Chunks::new(c, nc));
    let count = a.count().min(b.count()).min(c.count());
    // SAFETY: `for_indices` passes each index once.
    for_indices(count, |i| unsafe { f(i, a.get(i), b.get(i), c.get(i)) })
}

/// Like [`for_chunks`] over four arrays chunked in lock-step.
#[inline]
pub fn for_chunks4<A: Send, B: Send, C: Send, D: Send, E: Send + Ord, F>(
    a: &mut [A],
    b: &mut [B],
    c: &mut [C],
    d: &mut [D],
    n: usize,
    f: F,
) -> Option<E>
where
    F: Fn(usize, &mut [A], &mut [B], &mut [C], &mut [D]) -> Option<E> + Sync + Send,
{
    let (a, b, c, d) = (Chunks::new(a, n), Chunks::new(b, n), Chunks::new(c, n), Chunks::new(d, n));
    let count = a.count().min(b.count()).min(c.count()).min(d.count());
    // SAFETY: `for_indices` passes each index once.
    for_indices(count, |i| unsafe { f(i, a.get(i), b.get(i), c.get(i), d.get(i)) })
}

/// Position of grid node `g` in simulation units.
#[inline(always)]
pub fn node_position<T: Real>(g: [usize; 3], dx: T) -> V3<T> {
    V3([T::from_i32(g[0] as i32) * dx, T::from_i32(g[1] as i32) * dx, T::from_i32(g[2] as i32) * dx])
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::mpm::kernel::base_node;
    use crate::rng::Pcg32;

    /// The binning against its definition, spelled out per particle: a stable sort by the block
    /// of [`base_node`], each particle's cell, the slot maps, and the node blocks every particle
    /// block reaches. Particles in random order, on cell faces and one ulp below them, a count
    /// that is not a multiple of the chunk, and a second binning into the same buffers with fewer
    /// particles (stale entries must not survive).
    #[test]
    fn binning_is_a_stable_sort_by_base_node_block() {
        const N: usize = 32;
        let inv_dx = N as f32;
        let mut rng = Pcg32::new(17, 4);
        let mut xs: Vec<[f32; 3]> = (0..1003)
            .map(|_| [0, 1, 2].map(|_| rng.range_f32(0.6 / inv_dx, (N as f32 - 2.6) / inv_dx)))
            .collect();
        for p in (0..xs.len()).step_by(7) {
            // On a cell face: x · inv_dx − 0.5 an integer, or one ulp below it.
            let a = p % 3;
            let face = (((xs[p][a] * inv_dx - 0.5) as i32).max(1) as f32 + 0.5) / inv_dx;
            xs[p][a] = if p % 2 == 0 { face } else { f32::from_bits(face.to_bits() - 1) };
        }
        let mut blocks = Blocks::new(N);
        for n in [xs.len(), 301] {
            let xs = &xs[..n];
            blocks.rebuild(xs, inv_dx);
            let base: Vec<[i32; 3]> = xs.iter().map(|x| base_node(V3(*x), inv_dx)).collect();
            let id = |b: [i32; 3]| blocks.id(b.map(|c| c as usize / BLOCK)) as u32;
            let mut want: Vec<u32> = (0..n as u32).collect();
            want.sort_by_key(|&p| id(base[p as usize])); // stable
            assert_eq!(blocks.order, want, "order, {n} particles");
            for (r, &p) in want.iter().enumerate() {
                assert_eq!(blocks.rank[p as usize] as usize, r, "rank of {p}");
                let b = base[p as usize];
                let cell = node_in_block(b.map(|c| c as usize % BLOCK));
                assert_eq!(blocks.cell[r] as usize, cell, "cell of {p}");
            }
            let mut pblocks: Vec<u32> = want.iter().map(|&p| id(base[p as usize])).collect();
            pblocks.dedup();
            assert_eq!(blocks.pblocks, pblocks, "particle blocks");
            for (s, &b) in pblocks.iter().enumerate() {
                assert_eq!(blocks.pslot[b as usize] as usize, s, "slot of block {b}");
                let (lo, hi) = (blocks.start[s] as usize, blocks.start[s + 1] as usize);
                assert!(want[lo..hi].iter().all(|&p| id(base[p as usize]) == b), "slot {s}");
            }
            assert_eq!(*blocks.start.last().unwrap() as usize, n);
            let live = blocks.pslot.iter().filter(|&&s| s != NONE).count();
            assert_eq!(live, pblocks.len(), "stale particle slots");
            let nb = N / BLOCK;
            let mut nblocks: Vec<u32> = Vec::new();
            for &b in &pblocks {
                let c = blocks.coords(b);
                for o in 0..8 {
                    let m = [c[0] + (o >> 2), c[1] + ((o >> 1) & 1), c[2] + (o & 1)];
                    if m.iter().all(|&m| m < nb) {
                        nblocks.push(blocks.id(m) as u32);
                    }
                }
            }
            nblocks.sort_unstable();
            nblocks.dedup();
            assert_eq!(blocks.nblocks, nblocks, "node blocks");
            for (s, &b) in nblocks.iter().enumerate() {
                assert_eq!(blocks.nslot[b as usize] as usize, s, "node slot of block {b}");
            }
            let live = blocks.nslot.iter().filter(|&&s| s != NONE).count();
            assert_eq!(live, nblocks.len(), "stale node slots");
        }
    }
}
