//! A pool of scoped worker threads taking indices from an atomic counter,
//! with a progress bar; results come back by index, so their order does
//! not depend on scheduling.

use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::Mutex;

use super::progress::Progress;

/// `f(0) … f(n−1)` on `workers` threads.
pub fn run_indexed<T: Send>(
    label: &str,
    n: usize,
    workers: usize,
    f: impl Fn(usize) -> T + Sync,
) -> Vec<T> {
    let next = AtomicUsize::new(0);
    let results: Mutex<Vec<Option<T>>> = Mutex::new((0..n).map(|_| None).collect());
    let bar = Mutex::new(Progress::new(label, n));
    std::thread::scope(|s| {
        for _ in 0..workers.clamp(1, n.max(1)) {
            s.spawn(|| loop {
                let i = next.fetch_add(1, Ordering::Relaxed);
                if i >= n {
                    break;
                }
                let r = f(i);
                if let Ok(mut v) = results.lock() {
                    v[i] = Some(r);
                }
                if let Ok(mut b) = bar.lock() {
                    b.tick();
                }
            });
        }
    });
    // A worker that panicked aborts the scope above, so every slot is set.
    results
        .into_inner()
        .unwrap_or_default()
        .into_iter()
        .flatten()
        .collect()
}
