//! Working memory kept per thread between calls of a hot function: fresh buffers of a few MB
//! would be page-faulted in on every call (a third of the time of a stereo match or of the
//! automatic labeller at 640x368).

use std::cell::RefCell;
use std::thread::LocalKey;

/// Runs `f` on this thread's kept working memory in `key`. The memory is taken out for the
/// call rather than borrowed: while `f` waits on rayon, this thread may run another job —
/// work stealing — that wants the same memory; that job then finds it empty (`T::default()`)
/// and makes its own, where a held borrow would panic ("already borrowed").
pub fn with_scratch<T: Default, R>(
    key: &'static LocalKey<RefCell<T>>,
    f: impl FnOnce(&mut T) -> R,
) -> R {
    let mut v = key.with_borrow_mut(std::mem::take);
    let r = f(&mut v);
    key.with_borrow_mut(|s| *s = v);
    r
}

#[cfg(test)]
mod tests {
    use super::*;

    thread_local! {
        static KEPT: RefCell<Vec<u8>> = const { RefCell::new(Vec::new()) };
    }

    #[test]
    fn memory_is_kept_and_a_nested_call_gets_its_own() {
        // First call: empty memory, which it fills.
        let len = with_scratch(&KEPT, |v| {
            let seen = v.len();
            v.resize(1000, 7);
            seen
        });
        assert_eq!(len, 0);
        // Second call: the same buffer back; a call nested inside it (a stolen job) finds
        // the slot empty instead of panicking, and its memory is dropped for the outer one.
        let (outer, inner) = with_scratch(&KEPT, |v| {
            let inner = with_scratch(&KEPT, |w| {
                let seen = w.len();
                w.push(1);
                seen
            });
            (v.len(), inner)
        });
        assert_eq!((outer, inner), (1000, 0));
        assert_eq!(with_scratch(&KEPT, |v| (v.len(), v[999])), (1000, 7));
    }
}
