//! A thread team for the length of an environment step (feature `rayon`).
//!
//! A substep has about six parallel passes of 0.03–0.3 ms each. Run as rayon fork-joins from
//! outside the pool, every pass injects a job, wakes a worker and puts the caller to sleep until
//! it is done; the workers idle between passes in `sched_yield` and fall asleep. [`with_team`]
//! instead runs a whole step as one rayon broadcast: the first pool thread to arrive leads (runs
//! the step's serial code and publishes each pass), the others spin on the team's slots for work
//! until the step ends. The passes are split into the same chunks as before, and every chunk
//! computes what it computed before, so the results are the same bits; only which thread runs a
//! chunk changes (claimed from an atomic counter).
//!
//! Two slots: `chunks`, the parallel pass the leader runs now, and `side`, one closure of a
//! [`join`](super::grid::join) that a follower may take while the leader runs the other closure
//! (the binning beside the material pass). Work started inside a job (a pass inside the side
//! closure, a pass inside a chunk) runs serially on the thread that started it.

extern crate std;

use core::cell::Cell;
use core::panic::AssertUnwindSafe;
use core::sync::atomic::{AtomicBool, AtomicPtr, AtomicU64, AtomicUsize, Ordering};
use std::panic::{catch_unwind, resume_unwind};
use std::sync::Mutex;

/// A pass: run chunk `i`.
type Job<'a> = dyn Fn(usize) + Sync + 'a;

/// Bits of the claim word holding the chunk count and the next chunk (the epoch takes the rest).
const INDEX_BITS: u32 = 18;
const INDEX_MASK: u64 = (1 << INDEX_BITS) - 1;
/// The most chunks one published pass may have (larger passes go out in pieces of this many).
pub(crate) const MAX_CHUNKS: usize = INDEX_MASK as usize;
/// Idle polls of a follower before it starts yielding its core between polls.
const SPINS_BEFORE_YIELD: u32 = 1 << 14;

/// One published pass (a cache line pair of its own: the followers poll it).
#[repr(align(128))]
struct Slot {
    /// `epoch << 36 | count << 18 | next`: one word, so a claim sees the count of its own pass.
    claim: AtomicU64,
    /// The pass (a `*const &Job` on the leader's stack), valid while its chunks are not all done.
    job: AtomicPtr<()>,
    /// Chunks finished in this epoch (a run adds its length).
    done: AtomicUsize,
}

impl Slot {
    const fn new() -> Self {
        Slot {
            claim: AtomicU64::new(0),
            job: AtomicPtr::new(core::ptr::null_mut()),
            done: AtomicUsize::new(0),
        }
    }

    /// Publish `job` with `count` chunks (the previous pass of this slot must be done).
    fn publish(&self, job: &&Job<'_>, count: usize) {
        debug_assert!(count <= MAX_CHUNKS);
        self.job.store(job as *const &Job<'_> as *mut (), Ordering::Relaxed);
        self.done.store(0, Ordering::Relaxed);
        let epoch = (self.claim.load(Ordering::Relaxed) >> (2 * INDEX_BITS)) + 1;
        self.claim.store(epoch << (2 * INDEX_BITS) | (count as u64) << INDEX_BITS, Ordering::Release);
    }

    /// Claim a run of chunks of the current pass and run them; false when none is left to claim.
    /// Runs shrink as the pass drains ("guided" scheduling: half of the rest per thread, but not
    /// under 1/16 of the pass per thread), so there are few claims (each a contended atomic, and a
    /// grid pass has hundreds of sub-microsecond chunks) and a short tail when chunks cost unequal
    /// amounts (Rope's blocks).
    fn run_one(&self, team: &Team) -> bool {
        let c = self.claim.load(Ordering::Acquire);
        let (count, next) = (((c >> INDEX_BITS) & INDEX_MASK) as usize, (c & INDEX_MASK) as usize);
        if next >= count {
            return false;
        }
        let grain = (count / (16 * team.threads)).max(1);
        let size = ((count - next) / (2 * team.threads)).max(grain).min(count - next);
        if self.claim.compare_exchange_weak(c, c + size as u64, Ordering::AcqRel, Ordering::Relaxed).is_err()
        {
            return true; // someone else claimed (or a new pass came): poll again
        }
        // SAFETY: chunks `next..next + size` of this epoch are ours and not done, so the leader is
        // still waiting in `run` for this pass, and the job it published (before the claim word we
        // read) lives.
        let job: &Job<'_> = unsafe { *(self.job.load(Ordering::Relaxed) as *const &Job<'_>) };
        let r = IN_JOB.with(|j| {
            let was = j.replace(true);
            let r = catch_unwind(AssertUnwindSafe(|| (next..next + size).for_each(job)));
            j.set(was);
            r
        });
        if r.is_err() {
            team.panicked.store(true, Ordering::Relaxed);
        }
        self.done.fetch_add(size, Ordering::Release);
        true
    }

    /// Leader: publish `job`, run chunks until none is left, wait for the followers' chunks.
    fn run(&self, team: &Team, job: &Job<'_>, count: usize) {
        self.publish(&job, count);
        while self.run_one(team) {}
        self.wait(count);
        if team.panicked.load(Ordering::Relaxed) {
            panic!("a chunk of a parallel pass panicked");
        }
    }

    /// Spin until `count` chunks of the current pass are done.
    fn wait(&self, count: usize) {
        let mut idle = Idle::default();
        while self.done.load(Ordering::Acquire) < count {
            idle.poll();
        }
    }
}

/// Polls without work: a spin hint, then, after [`SPINS_BEFORE_YIELD`] of them, a yield of the core
/// per poll (so an oversubscribed machine still runs the thread being waited for).
#[derive(Default)]
struct Idle(u32);

impl Idle {
    fn poll(&mut self) {
        self.0 = self.0.saturating_add(1);
        if self.0 < SPINS_BEFORE_YIELD {
            core::hint::spin_loop();
        } else {
            std::thread::yield_now();
        }
    }
}

/// The team of one environment step.
pub(crate) struct Team {
    chunks: Slot,
    side: Slot,
    /// A side closure is published and not yet waited for.
    side_busy: Cell<bool>,
    /// Threads of the pool (the leader and its possible followers).
    threads: usize,
    exit: AtomicBool,
    panicked: AtomicBool,
}

// SAFETY: `side_busy` is only touched by the leader thread (the team is reached through the
// leader's thread-local pointer); everything else is atomic.
unsafe impl Sync for Team {}

std::thread_local! {
    /// The team this thread leads, while it leads one.
    static LEADING: Cell<*const Team> = const { Cell::new(core::ptr::null()) };
    /// This thread is running a chunk or a side closure (or following a team).
    static IN_JOB: Cell<bool> = const { Cell::new(false) };
}

/// How a parallel loop runs on this thread now.
pub(crate) enum Mode<'a> {
    /// On the team this thread leads.
    Team(&'a Team),
    /// Inside a team's job: serially.
    Serial,
    /// No team: rayon's fork-join.
    Rayon,
}

/// The mode for a parallel loop started on this thread now.
#[inline]
pub(crate) fn mode<'a>() -> Mode<'a> {
    if IN_JOB.with(Cell::get) {
        return Mode::Serial;
    }
    let t = LEADING.with(Cell::get);
    if t.is_null() {
        Mode::Rayon
    } else {
        // SAFETY: the team lives on `with_team`'s stack for as long as LEADING points to it.
        Mode::Team(unsafe { &*t })
    }
}

impl Team {
    /// Run `f(i)` for `i in 0..count` on the team, `f` called once per `i`, in runs of indices that
    /// fall to whichever thread is free (see `Slot::run_one`).
    pub(crate) fn for_each(&self, count: usize, f: &(dyn Fn(usize) + Sync)) {
        match count {
            0 => {}
            1 => f(0),
            _ => self.chunks.run(self, f, count),
        }
    }

    /// `(a(), b())`: `a` offered to the followers while the leader runs `b`.
    pub(crate) fn join<A: Send, B>(&self, a: impl FnOnce() -> A + Send, b: impl FnOnce() -> B) -> (A, B) {
        if self.side_busy.get() {
            return (a(), b());
        }
        let cell = Mutex::new((Some(a), None::<A>));
        let side = |_: usize| {
            let mut g = cell.lock().unwrap_or_else(|e| e.into_inner());
            if let Some(a) = g.0.take() {
                drop(g);
                let r = a();
                cell.lock().unwrap_or_else(|e| e.into_inner()).1 = Some(r);
            }
        };
        let side: &Job<'_> = &side;
        self.side_busy.set(true);
        self.side.publish(&side, 1);
        // `a` may be running on a follower and borrow this frame: wait for it even if `b` panics.
        let rb = catch_unwind(AssertUnwindSafe(b));
        while self.side.run_one(self) {}
        self.side.wait(1);
        self.side_busy.set(false);
        let rb = rb.unwrap_or_else(|p| resume_unwind(p));
        if self.panicked.load(Ordering::Relaxed) {
            panic!("the side closure of a parallel join panicked");
        }
        let ra = cell.into_inner().unwrap_or_else(|e| e.into_inner()).1;
        (ra.expect("the side closure ran"), rb)
    }

    /// A follower: run whatever the leader publishes until it says the step is over.
    fn follow(&self) {
        IN_JOB.with(|j| j.set(true));
        let mut idle = Idle::default();
        loop {
            if self.side.run_one(self) || self.chunks.run_one(self) {
                idle = Idle::default();
                continue;
            }
            if self.exit.load(Ordering::Acquire) {
                break;
            }
            idle.poll();
        }
        IN_JOB.with(|j| j.set(false));
    }
}

/// Run `f` — an environment step, forward or backward — with the pool's threads as a team (see the
/// module docs). Falls back to calling `f` directly on one thread, inside a rayon worker (a caller
/// that is itself parallel keeps rayon's scheduling), or inside a team. With a pool of one thread
/// the step runs serially on the calling thread (a pass handed to a one-thread pool from outside
/// it would cost a wake-up of the worker and of the caller, for nothing).
pub(crate) fn with_team<R: Send>(f: impl FnOnce() -> R + Send) -> R {
    if rayon::current_thread_index().is_some() || !LEADING.with(Cell::get).is_null() || IN_JOB.with(Cell::get)
    {
        return f();
    }
    let threads = rayon::current_num_threads();
    if threads < 2 {
        /// Clears the serial mark however `f` leaves.
        struct Serial;
        impl Drop for Serial {
            fn drop(&mut self) {
                IN_JOB.with(|j| j.set(false));
            }
        }
        IN_JOB.with(|j| j.set(true));
        let _serial = Serial;
        return f();
    }
    let team = Team {
        chunks: Slot::new(),
        side: Slot::new(),
        side_busy: Cell::new(false),
        threads,
        exit: AtomicBool::new(false),
        panicked: AtomicBool::new(false),
    };
    let lead = Mutex::new(Some(f));
    let out = Mutex::new(None);
    /// Ends the step for the followers however the leader leaves.
    struct Lead<'a>(&'a Team);
    impl Drop for Lead<'_> {
        fn drop(&mut self) {
            LEADING.with(|l| l.set(core::ptr::null()));
            self.0.exit.store(true, Ordering::Release);
        }
    }
    rayon::broadcast(|_| {
        let f = lead.lock().unwrap_or_else(|e| e.into_inner()).take();
        match f {
            Some(f) => {
                let _lead = Lead(&team);
                LEADING.with(|l| l.set(&team));
                let r = f();
                *out.lock().unwrap_or_else(|e| e.into_inner()) = Some(r);
            }
            None => team.follow(),
        }
    });
    out.into_inner().unwrap_or_else(|e| e.into_inner()).expect("the leader ran the step")
}

#[cfg(test)]
mod tests {
    use super::super::grid::{for_chunks, for_ranges, join};
    use super::*;
    use alloc::vec::Vec;
    use core::sync::atomic::AtomicU32;

    /// The global pool with at least two threads (three where this binary builds it), so that
    /// `with_team` from a test thread forms a real team.
    fn pool() {
        let _ = rayon::ThreadPoolBuilder::new().num_threads(3).build_global();
        assert!(rayon::current_num_threads() >= 2, "the team tests need a pool of two or more threads");
    }

    /// Thousands of passes of every size, back to back: each chunk runs exactly once per pass and
    /// sees its own chunk; the smallest error wins; a join runs both closures once, the side one
    /// serially, the other's pass on the team; the followers take part.
    #[test]
    fn every_chunk_runs_once_per_pass_and_errors_are_the_smallest() {
        pool();
        let hits: Vec<AtomicU32> = (0..3000).map(|_| AtomicU32::new(0)).collect();
        let helped = AtomicBool::new(false);
        let leader = with_team(|| {
            assert!(matches!(mode(), Mode::Team(_)), "with_team from outside the pool must lead a team");
            let me = std::thread::current().id();
            let mut passes = 0u32;
            for round in 0..400usize {
                for count in [0usize, 1, 2, 3, 7, 64, 1000, 3000] {
                    let mut data = alloc::vec![0u32; count];
                    let err = for_chunks(&mut data, 1, |i, c| {
                        assert_eq!(c.len(), 1);
                        c[0] += i as u32 + 1;
                        hits[i].fetch_add(1, Ordering::Relaxed);
                        if std::thread::current().id() != me {
                            helped.store(true, Ordering::Relaxed);
                        }
                        (i % 5 == 3 || i + 1 == count).then_some(count - i)
                    });
                    assert!(data.iter().enumerate().all(|(i, &d)| d == i as u32 + 1), "pass of {count}");
                    let want = (0..count).filter(|&i| i % 5 == 3 || i + 1 == count).map(|i| count - i).min();
                    assert_eq!(err, want, "smallest error of a pass of {count}");
                    passes += 1;
                }
                let side = AtomicU32::new(0);
                let (a, b) = join(
                    || {
                        assert!(matches!(mode(), Mode::Serial), "a side closure runs its passes serially");
                        for_ranges(100, 7, |_| {
                            side.fetch_add(1, Ordering::Relaxed);
                            None::<u32>
                        });
                        round
                    },
                    || {
                        assert!(
                            matches!(mode(), Mode::Team(_)),
                            "the leader's closure of a join stays on the team"
                        );
                        for_ranges(256, 1, |i| (i == 200).then_some(i))
                    },
                );
                assert_eq!((a, b, side.load(Ordering::Relaxed)), (round, Some(200), 15));
            }
            passes
        });
        assert_eq!(leader, 400 * 8);
        for (i, h) in hits.iter().enumerate() {
            let want = [1usize, 2, 3, 7, 64, 1000, 3000].iter().filter(|&&c| i < c).count() as u32 * 400;
            assert_eq!(h.load(Ordering::Relaxed), want, "chunk {i}");
        }
        assert!(helped.load(Ordering::Relaxed), "no follower ran any chunk of 3200 passes");
        // More chunks than one claim word counts: published in pieces, each chunk still once.
        let big = MAX_CHUNKS + 1000;
        let seen: Vec<AtomicU32> = (0..big).map(|_| AtomicU32::new(0)).collect();
        let err = with_team(|| {
            for_ranges(big, 1, |i| {
                seen[i].fetch_add(1, Ordering::Relaxed);
                (i % 100_000 == 99_999).then_some(big - i)
            })
        });
        assert!(seen.iter().all(|s| s.load(Ordering::Relaxed) == 1), "a chunk of a {big}-chunk pass");
        assert_eq!(err, Some(big - 199_999), "the smallest error of a {big}-chunk pass");
        assert!(matches!(mode(), Mode::Rayon), "the team is gone after the step");
    }

    /// A panicking chunk — on whichever thread — ends the step with a panic, after the pass's
    /// other chunks are done (they borrow the leader's frame), and the pool works afterwards.
    #[test]
    fn a_panicking_chunk_panics_the_step_and_the_pool_survives() {
        pool();
        let r = std::panic::catch_unwind(|| {
            with_team(|| {
                for_ranges(64, 1, |i| {
                    if i == 41 {
                        panic!("chunk 41");
                    }
                    None::<u8>
                })
            })
        });
        assert!(r.is_err(), "the panic must reach the caller");
        let sum: u64 = with_team(|| {
            let mut v = alloc::vec![1u64; 1000];
            for_chunks(&mut v, 10, |i, c| {
                c.iter_mut().for_each(|x| *x += i as u64);
                None::<u8>
            });
            v.iter().sum()
        });
        assert_eq!(sum, 1000 + 10 * (0..100u64).sum::<u64>());
    }
}
