//! Large working buffers on transparent huge pages.
//!
//! The matcher streams through volumes of several megabytes: the band costs (7.5 MB at
//! 640x368) and the path sums (15 MB) of each frame. With 4 KB pages a stream enters a new
//! page every 64 to 128 pixels, more pages than the TLB holds: the aggregation waited on page
//! walks. Where Linux offers transparent huge pages on request (`madvise`, the setting here)
//! or always, [`resize`] asks for 2 MB pages for a buffer's memory before it is first touched,
//! so that the kernel backs it with them from the first fault: the aggregation 4 % (quiet
//! machine) to 10 % (busy one) faster on two threads at 640x368, by turns against 4 KB pages,
//! with the same bits.
//! Elsewhere, or where the kernel declines, the buffer is an ordinary one.

/// A huge page's size (x86-64 and aarch64 with 4 KB base pages).
const HUGE: usize = 2 << 20;

/// `v.resize(n, fill)`, keeping the contents; a buffer that has to grow to a size of at least
/// a huge page is allocated afresh, and the huge-page-aligned part of its memory advised for
/// huge pages before anything is written to it.
pub(crate) fn resize<T: Copy>(v: &mut Vec<T>, n: usize, fill: T) {
    let bytes = n.saturating_mul(std::mem::size_of::<T>());
    if v.capacity() < n && bytes >= HUGE {
        let mut fresh: Vec<T> = Vec::with_capacity(n);
        advise_huge(fresh.as_mut_ptr() as usize, bytes);
        fresh.extend_from_slice(v);
        *v = fresh;
    }
    v.resize(n, fill);
}

/// Advises the whole huge pages inside `len` bytes from `at` for huge pages. The advice only
/// changes how the memory is backed, never its contents; it is refused (and ignored) where
/// transparent huge pages are off.
#[cfg(target_os = "linux")]
fn advise_huge(at: usize, len: usize) {
    let start = at.next_multiple_of(HUGE);
    let end = (at + len) / HUGE * HUGE;
    if end > start {
        // SAFETY: the range lies inside an allocation this process owns (the caller's fresh
        // buffer); MADV_HUGEPAGE does not change what the memory holds.
        unsafe {
            libc::madvise(start as *mut libc::c_void, end - start, libc::MADV_HUGEPAGE);
        }
    }
}

#[cfg(not(target_os = "linux"))]
fn advise_huge(_at: usize, _len: usize) {}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn resize_is_vec_resize() {
        // Growing past a huge page keeps the old values and fills the rest, as Vec::resize.
        let mut v: Vec<u16> = (0..1000).collect();
        resize(&mut v, 3 << 20, 7);
        assert_eq!(v.len(), 3 << 20);
        assert!(v[..1000].iter().enumerate().all(|(i, &x)| x == i as u16));
        assert!(v[1000..].iter().all(|&x| x == 7));
        // Shrinking and small sizes: the same as Vec::resize.
        resize(&mut v, 10, 0);
        assert_eq!(v, (0..10).collect::<Vec<u16>>());
        let mut s = vec![1u8; 3];
        resize(&mut s, 5, 9);
        assert_eq!(s, [1, 1, 1, 9, 9]);
    }
}
