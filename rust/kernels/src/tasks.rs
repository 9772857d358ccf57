//! How a kernel spreads its work: contiguous tasks of the output, run on rayon's current pool or
//! one after the other on the calling thread.
//!
//! Every task is one sequential loop over its items, so the split never changes a result bit;
//! it only decides which threads do the work. A job of one task never touches rayon, and
//! [`on_calling_thread`] keeps a whole job off the pool: handing a job to a rayon worker and
//! waiting for it costs 7 µs when the worker's vCPU is busy and 50–100 µs when it is idle (woken
//! by the hypervisor), more than a small kernel call itself.

use std::cell::RefCell;
use std::sync::{Arc, Mutex};

use rayon::prelude::*;
use rayon::ThreadPool;

/// States handled by one task: large enough to amortize scheduling, small enough to balance.
pub const STATES_PER_TASK: usize = 64;

/// Time steps (episodes × T) handled by one task of the return kernels: a few µs of work.
pub const STEPS_PER_TASK: usize = 8192;

/// Who runs the tasks of the kernels called on this thread.
enum Mode {
    /// rayon's current pool (the global one unless inside `ThreadPool::install`): the default.
    Rayon,
    /// the calling thread alone, one task after the other.
    CallingThread,
    /// the calling thread, joined by up to `threads - 1` workers of this pool as they wake.
    SharedWith(Arc<ThreadPool>),
}

thread_local! {
    static MODE: RefCell<Mode> = const { RefCell::new(Mode::Rayon) };
}

/// Runs `work` with this thread's mode set to `mode`, restored afterwards (also on unwind).
fn with_mode<R>(mode: Mode, work: impl FnOnce() -> R) -> R {
    struct Restore(Option<Mode>);
    impl Drop for Restore {
        fn drop(&mut self) {
            if let Some(mode) = self.0.take() {
                MODE.with(|m| *m.borrow_mut() = mode);
            }
        }
    }
    let _restore = Restore(Some(MODE.with(|m| m.replace(mode))));
    work()
}

/// Runs `work` so that every kernel it calls does its tasks one after the other on this thread,
/// without entering any rayon pool (the results are the same bits). Nests, and is restored on
/// unwind.
pub fn on_calling_thread<R>(work: impl FnOnce() -> R) -> R {
    with_mode(Mode::CallingThread, work)
}

/// Runs `work` so that every kernel it calls works through its tasks on this thread while up to
/// `pool.current_num_threads() - 1` workers of `pool` join in, each taking the next task as it
/// frees up (the results are the same bits). Unlike `pool.install`, the caller never sleeps
/// while a worker wakes: a job is never slower than on the calling thread alone by more than
/// the wait for a late worker's last task.
pub fn sharing_with<R>(pool: &Arc<ThreadPool>, work: impl FnOnce() -> R) -> R {
    with_mode(Mode::SharedWith(pool.clone()), work)
}

/// How a job of `tasks` tasks runs on this thread: `None` = sequentially here,
/// `Some(None)` = on rayon's current pool, `Some(Some(pool))` = shared with `pool`.
fn placement(tasks: usize) -> Option<Option<Arc<ThreadPool>>> {
    if tasks <= 1 {
        return None;
    }
    MODE.with_borrow(|mode| match mode {
        Mode::Rayon => Some(None),
        Mode::CallingThread => None,
        Mode::SharedWith(pool) if pool.current_num_threads() > 1 => Some(Some(pool.clone())),
        Mode::SharedWith(_) => None,
    })
}

/// Runs `body` on every item of `items` (`tasks` of them), taken one at a time from a shared
/// queue by this thread and by helpers spawned on `pool`.
fn share<I>(pool: &ThreadPool, tasks: usize, items: I, body: impl Fn(I::Item) + Sync)
where
    I: Iterator + Send,
{
    let queue = Mutex::new(items);
    // a poisoned lock only means another participant panicked; the scope re-raises that panic
    let next = || queue.lock().unwrap_or_else(|poisoned| poisoned.into_inner()).next();
    let drain = || {
        while let Some(item) = next() {
            body(item);
        }
    };
    let helpers = (pool.current_num_threads() - 1).min(tasks - 1);
    pool.in_place_scope(|scope| {
        for _ in 0..helpers {
            scope.spawn(|_| drain());
        }
        drain();
    });
}

/// Calls `body(task, chunk)` for the consecutive chunks of `out` of `task_len` elements (the last
/// may be shorter), in parallel unless there is one chunk or [`on_calling_thread`] is in effect.
pub(crate) fn for_each_task<A: Send>(out: &mut [A], task_len: usize, body: impl Fn(usize, &mut [A]) + Sync + Send) {
    let task_len = task_len.max(1);
    let tasks = out.len().div_ceil(task_len);
    match placement(tasks) {
        None => out.chunks_mut(task_len).enumerate().for_each(|(task, chunk)| body(task, chunk)),
        Some(None) => out.par_chunks_mut(task_len).enumerate().for_each(|(task, chunk)| body(task, chunk)),
        Some(Some(pool)) => share(&pool, tasks, out.chunks_mut(task_len).enumerate(), |(task, chunk)| body(task, chunk)),
    }
}

/// As [`for_each_task`] over two outputs split alike: task i gets `a`'s i-th chunk of `a_len`
/// and `b`'s i-th chunk of `b_len` elements (e.g. per-state values and per-state greedy actions).
pub(crate) fn for_each_task_pair<A: Send, B: Send>(
    a: &mut [A],
    a_len: usize,
    b: &mut [B],
    b_len: usize,
    body: impl Fn(usize, &mut [A], &mut [B]) + Sync + Send,
) {
    let (a_len, b_len) = (a_len.max(1), b_len.max(1));
    let tasks = a.len().div_ceil(a_len);
    match placement(tasks) {
        None => a.chunks_mut(a_len).zip(b.chunks_mut(b_len)).enumerate().for_each(|(task, (x, y))| body(task, x, y)),
        Some(None) => a.par_chunks_mut(a_len).zip(b.par_chunks_mut(b_len)).enumerate().for_each(|(task, (x, y))| body(task, x, y)),
        Some(Some(pool)) => {
            share(&pool, tasks, a.chunks_mut(a_len).zip(b.chunks_mut(b_len)).enumerate(), |(task, (x, y))| body(task, x, y))
        }
    }
}

/// Calls `body(task, item)` for every item of `items` (one task each: e.g. tuples of chunks of
/// several outputs split alike) and returns the results in the order of `items`.
pub(crate) fn for_each_item_set<I: Send, R: Send>(items: Vec<I>, body: impl Fn(usize, I) -> R + Sync + Send) -> Vec<R> {
    let mut results: Vec<Option<R>> = (0..items.len()).map(|_| None).collect();
    let tasks = items.len();
    let run = |(task, (item, slot)): (usize, (I, &mut Option<R>))| *slot = Some(body(task, item));
    match placement(tasks) {
        None => items.into_iter().zip(results.iter_mut()).enumerate().for_each(run),
        Some(None) => items.into_par_iter().zip(results.par_iter_mut()).enumerate().for_each(run),
        Some(Some(pool)) => share(&pool, tasks, items.into_iter().zip(results.iter_mut()).enumerate(), run),
    }
    results.into_iter().map(|r| r.expect("every task ran")).collect()
}

/// Calls `body(item, item_out)` for every item of `out` (`item_len` elements each), in tasks of
/// `items_per_task` consecutive items.
pub(crate) fn for_each_item<A: Send>(out: &mut [A], item_len: usize, items_per_task: usize, body: impl Fn(usize, &mut [A]) + Sync + Send) {
    let item_len = item_len.max(1);
    let items_per_task = items_per_task.max(1);
    for_each_task(out, item_len * items_per_task, |task, chunk| {
        for (i, item) in chunk.chunks_mut(item_len).enumerate() {
            body(task * items_per_task + i, item);
        }
    });
}

/// Episodes per task of a return kernel whose episodes have `time` elements each.
pub(crate) fn episodes_per_task(time: usize) -> usize {
    (STEPS_PER_TASK / time.max(1)).max(1)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_item_once_in_order_within_tasks() {
        let pool = Arc::new(rayon::ThreadPoolBuilder::new().num_threads(3).thread_name(|i| format!("helper-{i}")).build().unwrap());
        let caller = std::thread::current().id();
        for mode in ["rayon", "calling thread", "shared"] {
            let mut out = vec![0usize; 1000];
            let run = |out: &mut [usize]| {
                for_each_item(out, 3, 7, |item, o| {
                    let here = std::thread::current();
                    if mode != "rayon" {
                        let helper = mode == "shared" && here.name().is_some_and(|n| n.starts_with("helper-"));
                        assert!(here.id() == caller || helper, "{mode}: ran on {:?}", here.name());
                    }
                    o.iter_mut().for_each(|x| *x = item + 1)
                })
            };
            match mode {
                "calling thread" => on_calling_thread(|| run(&mut out)),
                "shared" => sharing_with(&pool, || run(&mut out)),
                _ => run(&mut out),
            }
            let expected: Vec<usize> = (0..1000).map(|i| i / 3 + 1).collect();
            assert_eq!(out, expected, "{mode}");
        }
    }

    #[test]
    fn calling_thread_mode_stays_on_this_thread_and_is_restored() {
        let me = std::thread::current().id();
        on_calling_thread(|| {
            let mut out = vec![0u8; 10 * STATES_PER_TASK];
            for_each_task(&mut out, STATES_PER_TASK, |_, _| assert_eq!(std::thread::current().id(), me));
            on_calling_thread(|| ());
            assert!(placement(2).is_none(), "an inner call must not clear the outer one");
        });
        assert!(matches!(placement(2), Some(None)));
        let caught = std::panic::catch_unwind(|| on_calling_thread(|| panic!("inside")));
        assert!(caught.is_err());
        assert!(matches!(placement(2), Some(None)), "restored on unwind");
    }

    #[test]
    fn pair_splits_both_outputs_alike() {
        let (mut a, mut b) = (vec![0usize; 130], vec![0usize; 260]);
        for_each_task_pair(&mut a, 64, &mut b, 128, |task, x, y| {
            x.iter_mut().for_each(|v| *v = task);
            y.iter_mut().for_each(|v| *v = task);
        });
        assert_eq!(a[63], 0);
        assert_eq!(a[64], 1);
        assert_eq!(a[129], 2);
        assert_eq!(b[127], 0);
        assert_eq!(b[128], 1);
        assert_eq!(b[259], 2);
    }
}
