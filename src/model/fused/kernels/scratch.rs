//! A per-thread pool of large scratch buffers.

use super::param::Real;

/// A large scratch buffer (the `[2C, N k]` edge matrices of GCET, the kNN's distance
/// blocks), taken from and given back to a small per-thread pool. Fresh allocations of
/// that size are new pages to the kernel, and faulting them in cost ~4 % of a forward pass
/// at N = 2000; reused buffers are already mapped. Buffers above 64 MiB are not kept, and
/// the pool holds at most four, so a thread keeps at most 256 MiB after a forward pass.
///
/// A pooled buffer keeps the length it was last grown to and lends out its first `len`
/// elements: shortening it and growing it back on the next use zero-filled the difference
/// each time (a memset of up to the whole `[2C, N k]` matrix, ~3 % of a forward pass).
pub struct Scratch<T: Real> {
    buf: Vec<T>,
    len: usize,
}

impl<T: Real> Scratch<T> {
    const POOLED: usize = 4;
    const MAX_BYTES: usize = 64 << 20;

    /// `len` elements, whatever values an earlier user left (callers overwrite them).
    pub fn new(len: usize) -> Self {
        let mut buf = T::with_pool(|pool| {
            let fits = (0..pool.len())
                .filter(|&i| pool[i].len() >= len)
                .min_by_key(|&i| pool[i].len());
            let largest = (0..pool.len()).max_by_key(|&i| pool[i].len());
            fits.or(largest).map(|i| pool.swap_remove(i))
        })
        .flatten()
        .unwrap_or_default();
        if buf.len() < len {
            buf.resize(len, T::zero());
        }
        Self { buf, len }
    }
}

impl<T: Real> std::ops::Deref for Scratch<T> {
    type Target = [T];
    fn deref(&self) -> &[T] {
        &self.buf[..self.len]
    }
}

impl<T: Real> std::ops::DerefMut for Scratch<T> {
    fn deref_mut(&mut self) -> &mut [T] {
        &mut self.buf[..self.len]
    }
}

impl<T: Real> Drop for Scratch<T> {
    fn drop(&mut self) {
        let buf = std::mem::take(&mut self.buf);
        if buf.capacity() * std::mem::size_of::<T>() > Self::MAX_BYTES {
            return;
        }
        T::with_pool(|pool| {
            pool.push(buf);
            if pool.len() > Self::POOLED {
                let smallest = (0..pool.len()).min_by_key(|&i| pool[i].capacity());
                smallest.map(|i| pool.swap_remove(i));
            }
        });
    }
}

/// Keeps memory that the fused engine frees mapped for its next allocations, process-wide
/// and once: glibc's mmap threshold fixed at its 32 MiB maximum and its trim threshold at
/// 512 MiB. The library never calls it, since it changes the whole process's allocator;
/// a program that runs many forward passes calls it once at start-up (`gct-infer` does). By default both move with the sizes freed, so the `[C, N]` matrices of one
/// forward pass come from fresh pages often enough that ~3000 page faults (~12 MB) were
/// taken per pass at N = 2000, ~5 % of its time; with the thresholds
/// fixed a warm process takes almost none. The cost: freed memory up to the peak of a
/// pass stays with the process. Elsewhere than glibc, nothing to do.
pub fn keep_freed_memory() {
    #[cfg(all(target_os = "linux", target_env = "gnu"))]
    {
        static ONCE: std::sync::Once = std::sync::Once::new();
        ONCE.call_once(|| {
            // SAFETY: `mallopt` takes no pointers and only sets allocator parameters under
            // the main arena's lock; its one hazard in glibc's manual (`init`) is racing
            // the allocator's first-use initialisation, long done once a network is loaded.
            // A refused value (return 0) leaves glibc's defaults, which stay correct.
            unsafe {
                libc::mallopt(libc::M_MMAP_THRESHOLD, 32 << 20);
                libc::mallopt(libc::M_TRIM_THRESHOLD, 512 << 20);
            }
        });
    }
}
