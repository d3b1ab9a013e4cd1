//! Scratch planes: the per-pixel buffers the filters work in, kept per thread between calls.
//!
//! One corner detection allocates about twenty planes the size of the image and frees them all
//! at the end. In a process whose heap is otherwise small, glibc hands the freed memory back to
//! the system, and the next call faults every page of it in again. In criterion's harness that
//! doubled detection's time (`docs/BENCHMARKS.md`, "The front end without wasted passes"). A
//! [`Plane`] gives its buffer back to its thread's pool when dropped, and the next plane takes
//! it from there. A pool holds at most [`POOL_BYTES`]; buffers beyond that are freed as usual.
//!
//! Invariant: a plane's contents never depend on the pool. [`Plane::zeroed`] clears what it
//! takes, [`Plane::empty`] starts empty and grows only by what is appended, and collecting into
//! a plane overwrites it.

use std::cell::RefCell;
use std::ops::{Deref, DerefMut};

/// The most a thread's pool keeps, bytes: the planes of several 256² or 512² eye-points.
const POOL_BYTES: usize = 32 << 20;

thread_local! {
    static POOL: RefCell<Vec<Vec<f32>>> = const { RefCell::new(Vec::new()) };
}

/// A buffer of `f32` that returns to its thread's pool when dropped.
#[derive(Debug)]
pub(crate) struct Plane(Vec<f32>);

impl Plane {
    /// `n` zeros.
    pub(crate) fn zeroed(n: usize) -> Self {
        let mut v = take(n);
        v.resize(n, 0.0);
        Plane(v)
    }

    /// An empty plane with room for `n` values, for a filter that writes every value in order:
    /// no zeros written first only to be overwritten.
    pub(crate) fn empty(n: usize) -> Self {
        Plane(take(n))
    }

    /// Appends `values`.
    pub(crate) fn extend_from_slice(&mut self, values: &[f32]) {
        self.0.extend_from_slice(values);
    }
}

impl Extend<f32> for Plane {
    fn extend<I: IntoIterator<Item = f32>>(&mut self, iter: I) {
        self.0.extend(iter);
    }
}

/// An empty buffer that holds at least `n` values: the pool's smallest such, else a new one.
fn take(n: usize) -> Vec<f32> {
    let pooled = POOL
        .try_with(|pool| {
            let mut pool = pool.borrow_mut();
            let best = (0..pool.len()).filter(|&i| pool[i].capacity() >= n).min_by_key(|&i| pool[i].capacity());
            best.map(|i| pool.swap_remove(i))
        })
        .ok()
        .flatten();
    match pooled {
        Some(mut v) => {
            v.clear();
            v
        }
        None => Vec::with_capacity(n),
    }
}

impl Drop for Plane {
    fn drop(&mut self) {
        let v = std::mem::take(&mut self.0);
        if v.capacity() == 0 {
            return;
        }
        // During the thread's teardown the pool may be gone: the buffer is then freed.
        let _ = POOL.try_with(|pool| {
            let mut pool = pool.borrow_mut();
            let held: usize = pool.iter().map(|b| b.capacity() * size_of::<f32>()).sum();
            if held + v.capacity() * size_of::<f32>() <= POOL_BYTES {
                pool.push(v);
            }
        });
    }
}

impl Deref for Plane {
    type Target = [f32];
    fn deref(&self) -> &[f32] {
        &self.0
    }
}

impl DerefMut for Plane {
    fn deref_mut(&mut self) -> &mut [f32] {
        &mut self.0
    }
}

impl<'a> IntoIterator for &'a Plane {
    type Item = &'a f32;
    type IntoIter = std::slice::Iter<'a, f32>;
    fn into_iter(self) -> Self::IntoIter {
        self.0.iter()
    }
}

impl FromIterator<f32> for Plane {
    fn from_iter<I: IntoIterator<Item = f32>>(iter: I) -> Self {
        let iter = iter.into_iter();
        let mut v = take(iter.size_hint().0);
        v.extend(iter);
        Plane(v)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_reused_buffer_starts_as_a_fresh_one() {
        let mut a = Plane::zeroed(1000);
        a.iter_mut().for_each(|v| *v = 7.0);
        let ptr = a.as_ptr();
        drop(a);
        let b = Plane::zeroed(600);
        assert_eq!(b.as_ptr(), ptr, "the freed buffer was not reused");
        assert_eq!(b.len(), 600);
        assert!(b.iter().all(|&v| v == 0.0));
        drop(b);
        let c: Plane = (0..5).map(|i| i as f32).collect();
        assert_eq!(&*c, &[0.0, 1.0, 2.0, 3.0, 4.0]);
        let ptr = c.as_ptr();
        drop(c);
        // An empty plane holds only what is appended, whatever its buffer held before.
        let mut d = Plane::empty(3);
        assert_eq!(d.as_ptr(), ptr, "the freed buffer was not reused");
        assert!(d.is_empty());
        d.extend_from_slice(&[9.0]);
        d.extend([8.0, 7.0]);
        assert_eq!(&*d, &[9.0, 8.0, 7.0]);
    }

    #[test]
    fn the_pool_keeps_no_more_than_its_share() {
        let held = || POOL.with(|p| p.borrow().iter().map(|b| b.capacity() * size_of::<f32>()).sum::<usize>());
        drop(Plane::zeroed(POOL_BYTES / size_of::<f32>() + 1));
        assert_eq!(held(), 0, "a plane larger than the pool was kept");
        // 200 planes of 256 KiB, 50 MiB in all, freed together.
        drop((0..200).map(|_| Plane::zeroed(1 << 16)).collect::<Vec<_>>());
        assert!(held() > 0 && held() <= POOL_BYTES, "the pool holds {} bytes", held());
    }
}
