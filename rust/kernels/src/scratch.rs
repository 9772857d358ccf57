//! Scratch buffers reused across calls, one pool per thread.
//!
//! The learner calls the DRQN sequence kernels three times per update, each needing a few MB of
//! scratch per block of sequences. Fresh buffers cost a zero-fill each time and land on memory
//! that is cold in cache; a buffer kept from the previous call is neither. A buffer taken from
//! the pool holds whatever its last user left: callers must write every element before they read
//! it (the kernels that use the pool do: every scratch buffer is the destination of a product
//! that replaces it, or is filled row by row, before any read).

use std::any::Any;
use std::cell::RefCell;

use crate::error::{KernelError, Result};

thread_local! {
    static POOL: RefCell<Vec<Box<dyn Any>>> = const { RefCell::new(Vec::new()) };
}

/// A vector of exactly `len` elements of `T` from this thread's pool: the smallest pooled
/// `Vec<T>` that holds `len` elements (else the largest, grown; else a new one). Its first
/// elements are unspecified; elements beyond its previous length are `fill`.
pub(crate) fn take<T: Clone + 'static>(what: &str, len: usize, fill: T) -> Result<Vec<T>> {
    let pooled = POOL.with_borrow_mut(|pool| {
        let fits = |b: &Box<dyn Any>| b.downcast_ref::<Vec<T>>().map(|v| v.capacity());
        let best = pool
            .iter()
            .enumerate()
            .filter_map(|(i, b)| fits(b).map(|cap| (i, cap)))
            .min_by_key(|&(_, cap)| if cap >= len { (0, cap) } else { (1, usize::MAX - cap) })
            .map(|(i, _)| i)?;
        pool.swap_remove(best).downcast::<Vec<T>>().ok().map(|b| *b)
    });
    let mut buffer = pooled.unwrap_or_default();
    if buffer.len() < len {
        buffer
            .try_reserve_exact(len - buffer.len())
            .map_err(|_| KernelError::Alloc(format!("{what}: cannot allocate {len} elements of scratch")))?;
        buffer.resize(len, fill);
    }
    buffer.truncate(len); // keeps the capacity for the next, possibly larger, use
    Ok(buffer)
}

/// Returns `buffer` to this thread's pool (at most [`MAX_POOLED`] buffers are kept).
pub(crate) fn give<T: 'static>(buffer: Vec<T>) {
    POOL.with_borrow_mut(|pool| {
        if pool.len() < MAX_POOLED {
            pool.push(Box::new(buffer));
        }
    });
}

/// Buffers a thread's pool keeps: more than the kernels use at once.
pub(crate) const MAX_POOLED: usize = 16;

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn buffers_come_back_with_their_capacity_and_exact_lengths() {
        let mut a: Vec<f32> = take("t", 1000, 0.0).unwrap();
        assert_eq!(a.len(), 1000);
        a.fill(3.0);
        let ptr = a.as_ptr();
        give(a);
        let b: Vec<f32> = take("t", 10, 0.0).unwrap(); // the same allocation, cut to 10 (stale contents)
        assert_eq!((b.len(), b.as_ptr()), (10, ptr));
        assert!(b.iter().all(|&v| v == 3.0));
        give(b);
        let c: Vec<f32> = take("t", 2000, 0.0).unwrap(); // grown: the new part is zero
        assert_eq!(c.len(), 2000);
        assert!(c[1000..].iter().all(|&v| v == 0.0));
        let d: Vec<f64> = take("t", 5, 0.0).unwrap(); // another type never gets an f32 buffer
        assert_eq!(d, vec![0.0; 5]);
        give(c);
        give(d);
    }

    #[test]
    fn the_best_fitting_buffer_is_taken() {
        let (small, large): (Vec<u16>, Vec<u16>) = (take("t", 10, 0).unwrap(), take("t", 500, 0).unwrap());
        let (ps, pl) = (small.as_ptr(), large.as_ptr());
        give(large);
        give(small);
        let a: Vec<u16> = take("t", 8, 0).unwrap();
        let b: Vec<u16> = take("t", 400, 0).unwrap();
        assert_eq!((a.as_ptr(), b.as_ptr()), (ps, pl));
    }

    #[test]
    fn a_size_that_cannot_exist_is_an_error() {
        assert!(matches!(take::<u64>("t", usize::MAX / 4, 0), Err(KernelError::Alloc(_))));
    }
}
