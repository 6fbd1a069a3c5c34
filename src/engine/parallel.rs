//! A second core for one frame's work: [`join`] runs two halves of it at once, the
//! second on a helper thread that lives as long as the process.
//!
//! The hot path's rules hold: a join allocates nothing (the halves are borrowed closures
//! handed over by pointer, the hand-over a mutex and two condition variables) and never
//! waits on a thread that is not working for it: where the helper is busy (another
//! element's frame) or has not yet picked the half up when the caller's own half is done,
//! the caller runs it too. A half the helper has started is waited for, though: where the
//! helper's core is shared with other busy threads it may be preempted in the middle,
//! and the join then costs more than one core would.

use std::any::Any;
use std::panic::{AssertUnwindSafe, catch_unwind, resume_unwind};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Condvar, Mutex, MutexGuard, OnceLock, PoisonError};
use std::time::{Duration, Instant};

/// How long the helper watches for the next half before it sleeps: a frame's halves
/// come a few tens of microseconds apart (a warp's copy, then its rows), and a
/// sleeping thread takes about as long to wake.
const WATCH: Duration = Duration::from_micros(60);

/// A half handed to the helper: a borrowed closure with its lifetime erased. [`join`]
/// does not return (nor unwind) before the helper is done with it or it was taken back,
/// so the borrow outlives every use.
struct Task(*const (dyn Fn() + Sync));

// SAFETY: the closure is `Sync` (called from the helper while the caller waits or runs
// its own half) and lives as [`Task`] says.
unsafe impl Send for Task {}

/// What the caller and the helper share, under the mutex.
#[derive(Default)]
struct Slot {
    /// The half waiting for the helper (at most one).
    task: Option<Task>,
    /// The ticket of the last half handed over; whether the helper runs a half.
    ticket: u64,
    running: bool,
    /// The ticket of the last half the helper finished, and the ticket and panic of a
    /// half that panicked, kept until its caller takes it (no half is handed over
    /// meanwhile, so that it reaches the caller whose half it was).
    finished: u64,
    panic: Option<(u64, Box<dyn Any + Send>)>,
}

struct Helper {
    slot: Mutex<Slot>,
    /// Set with a half handed over, for the helper to see without the lock.
    pending: AtomicBool,
    /// Signalled when a half is handed over, and when the helper finishes one.
    work: Condvar,
    done: Condvar,
}

impl Helper {
    fn lock(&self) -> MutexGuard<'_, Slot> {
        // Nothing panics with the lock held; a poisoned lock's data is still whole.
        self.slot.lock().unwrap_or_else(PoisonError::into_inner)
    }

    /// The helper thread's loop: each half handed over, run and reported.
    fn serve(&self) {
        loop {
            let watched = Instant::now();
            while !self.pending.load(Ordering::Acquire) && watched.elapsed() < WATCH {
                std::hint::spin_loop();
            }
            let mut slot = self.lock();
            while slot.task.is_none() {
                slot = self.work.wait(slot).unwrap_or_else(PoisonError::into_inner);
            }
            self.pending.store(false, Ordering::Relaxed);
            let (task, ticket) = (slot.task.take(), slot.ticket);
            slot.running = true;
            drop(slot);
            // SAFETY: `join` keeps the closure alive until `finished` reaches `ticket`.
            let result = task.map(|t| catch_unwind(AssertUnwindSafe(|| unsafe { (*t.0)() })));
            let mut slot = self.lock();
            slot.running = false;
            slot.finished = ticket;
            if let Some(Err(panic)) = result {
                slot.panic = Some((ticket, panic));
            }
            drop(slot);
            self.done.notify_all();
        }
    }
}

/// The process's helper, started on first use; `None` where no thread can be started
/// (then every join runs on the caller).
fn helper() -> Option<&'static Helper> {
    static HELPER: OnceLock<Option<&'static Helper>> = OnceLock::new();
    *HELPER.get_or_init(|| {
        let helper: &'static Helper = Box::leak(Box::new(Helper {
            slot: Mutex::new(Slot::default()),
            pending: AtomicBool::new(false),
            work: Condvar::new(),
            done: Condvar::new(),
        }));
        std::thread::Builder::new()
            .name("facecompose-helper".into())
            .spawn(move || helper.serve())
            .ok()
            .map(|_| helper)
    })
}

/// Work of fewer pixels than this is not shared: its half would cost less than the
/// hand-over (tens of microseconds).
const MIN_SHARED_PIXELS: usize = 60_000;

/// Where rows `first..last` of work over `pixels` pixels split into an upper and a lower
/// half for [`join`]: the middle row where `parallel` and the work is large enough to
/// share, else `last` (no lower half).
pub fn split_row(parallel: bool, (first, last): (usize, usize), pixels: usize) -> usize {
    if parallel && pixels >= MIN_SHARED_PIXELS && last > first + 1 {
        first + (last - first) / 2
    } else {
        last
    }
}

/// Runs `f(rows, a, b)` over rows `first..last` of `buffer` (rows `row_len` elements
/// apart, its row 0 being row `first`), in the halves [`split_row`] gives, the lower one
/// on the helper: `rows` is that half's part of `buffer`, starting at its row `a`.
pub fn rows<T: Send>(
    parallel: bool,
    buffer: &mut [T],
    row_len: usize,
    (first, last): (usize, usize),
    pixels: usize,
    f: impl Fn(&mut [T], usize, usize) + Sync,
) {
    let split = split_row(parallel, (first, last), pixels);
    let (upper, lower) = buffer.split_at_mut(((split - first) * row_len).min(buffer.len()));
    join(
        split < last,
        || f(upper, first, split),
        || f(lower, split, last),
    );
}

/// Runs `a` and `b`, `b` on the helper thread where `parallel` and the helper is free;
/// returns when both are done. A panic in either is resumed on the caller (after the
/// other half is done with what they borrow).
pub fn join<A: FnOnce(), B: FnOnce() + Send>(parallel: bool, a: A, b: B) {
    // (Not `parallel`: the helper is not even started.)
    let Some(helper) = parallel.then(helper).flatten() else {
        a();
        b();
        return;
    };
    // `b` as a `Fn` the helper can call through a shared reference, taken once by
    // whoever runs it.
    let cell = Mutex::new(Some(b));
    let half = || {
        let b = cell.lock().unwrap_or_else(PoisonError::into_inner).take();
        if let Some(b) = b {
            b();
        }
    };
    let ticket = {
        let mut slot = helper.lock();
        if slot.task.is_some() || slot.running || slot.panic.is_some() {
            // Busy with another caller's half: this frame does both.
            drop(slot);
            a();
            half();
            return;
        }
        let erased: &(dyn Fn() + Sync) = &half;
        // SAFETY: only the lifetime is erased; see `Task`.
        let erased: &'static (dyn Fn() + Sync) = unsafe { std::mem::transmute(erased) };
        slot.ticket += 1;
        slot.task = Some(Task(erased));
        helper.pending.store(true, Ordering::Release);
        slot.ticket
    };
    helper.work.notify_one();
    let own = catch_unwind(AssertUnwindSafe(a));
    let mut slot = helper.lock();
    // Still waiting for the helper: taken back. (A half waiting there is this one only
    // if no other was handed over since: once the helper has finished this one, another
    // caller may hand over its own.)
    let taken_back = slot.ticket == ticket && slot.task.take().is_some();
    if taken_back {
        helper.pending.store(false, Ordering::Relaxed);
    }
    let mut other = None;
    if !taken_back {
        while slot.finished < ticket {
            slot = helper
                .done
                .wait(slot)
                .unwrap_or_else(PoisonError::into_inner);
        }
        if slot.panic.as_ref().is_some_and(|(t, _)| *t == ticket) {
            other = slot.panic.take().map(|(_, panic)| panic);
        }
    }
    drop(slot);
    if let Err(panic) = own {
        resume_unwind(panic);
    }
    if taken_back {
        half();
    }
    if let Some(panic) = other {
        resume_unwind(panic);
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::sync::atomic::{AtomicUsize, Ordering};

    #[test]
    fn both_halves_run_once_either_way() {
        for parallel in [false, true] {
            for _ in 0..200 {
                let (mut left, mut right) = (vec![0u32; 1000], vec![0u32; 1000]);
                join(
                    parallel,
                    || left.iter_mut().for_each(|v| *v += 1),
                    || right.iter_mut().for_each(|v| *v += 2),
                );
                assert!(left.iter().all(|&v| v == 1) && right.iter().all(|&v| v == 2));
            }
        }
    }

    /// Callers on several threads at once, their halves of every length from none to a
    /// few microseconds: each join returns with both its halves run, once, and a half
    /// that panics (now and then, on thread 0) panics its own caller's join only.
    #[test]
    fn joins_from_several_threads_each_run_their_halves() {
        let count = AtomicUsize::new(0);
        std::thread::scope(|s| {
            for t in 0..4 {
                let count = &count;
                s.spawn(move || {
                    for k in 0..2000usize {
                        let spin = |n: usize| (0..n).fold(0u64, |a, i| a ^ i as u64);
                        let (mut a, mut b) = (0, 0);
                        let planned = t == 0 && k % 400 == 0;
                        let result = catch_unwind(AssertUnwindSafe(|| {
                            join(
                                true,
                                || {
                                    // Often longer than the other half: the helper is
                                    // free again, for another caller, before this returns.
                                    if (k + t) % 3 == 0 {
                                        std::thread::sleep(std::time::Duration::from_micros(80));
                                    }
                                    std::hint::black_box(spin((k * 7 + t) % 300));
                                    a += 1;
                                },
                                || {
                                    std::hint::black_box(spin((k * 13) % 300));
                                    b += 1;
                                    assert!(!planned, "a planned panic");
                                },
                            )
                        }));
                        assert_eq!(result.is_err(), planned, "thread {t}, join {k}");
                        assert_eq!((a, b), (1, 1), "thread {t}, join {k}");
                        // Now and then a pause, so that the helper sleeps and the next
                        // hand-over waits for it to wake.
                        if (k * 5 + t) % 7 == 0 {
                            std::thread::sleep(std::time::Duration::from_micros(150));
                        }
                        count.fetch_add(1, Ordering::Relaxed);
                    }
                });
            }
        });
        assert_eq!(count.load(Ordering::Relaxed), 4 * 2000);
    }

    #[test]
    fn a_panic_in_the_helpers_half_reaches_the_caller_and_the_helper_serves_on() {
        let caught = catch_unwind(|| {
            join(
                true,
                || std::thread::sleep(std::time::Duration::from_millis(20)),
                || panic!("the second half fails"),
            )
        });
        assert!(caught.is_err());
        let mut ran = false;
        join(true, || {}, || ran = true);
        assert!(ran);
    }
}
