//! The bounded, ordered worker pool every streaming verb runs on.
//!
//! `threads` workers take items in index order and compute results in parallel; a
//! single sink consumes the results strictly in index order (so files are written
//! in storage order and outputs never depend on scheduling). At most `in_flight`
//! results exist at once, finished-but-unwritten ones included, which bounds peak
//! memory to about `in_flight` items' working sets. The first error stops the pool
//! and is returned; no further items are started.

use std::collections::BTreeMap;
use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};
use std::sync::{mpsc, Condvar, Mutex};

use crate::error::Result;

/// Runs `work` over `items` on `threads` workers, feeding `sink` in order.
pub fn ordered_map<T, R, W, S>(
    items: &[T],
    threads: usize,
    in_flight: usize,
    work: W,
    mut sink: S,
) -> Result<()>
where
    T: Sync,
    R: Send,
    W: Fn(usize, &T) -> Result<R> + Sync,
    S: FnMut(usize, &T, R) -> Result<()>,
{
    let threads = threads.max(1);
    let in_flight = in_flight.max(threads);
    if threads == 1 {
        for (i, it) in items.iter().enumerate() {
            let r = work(i, it)?;
            sink(i, it, r)?;
        }
        return Ok(());
    }
    let next = AtomicUsize::new(0);
    let stop = AtomicBool::new(false);
    // `written` = how many results the sink has consumed; workers wait on it.
    let written = Mutex::new(0usize);
    let cv = Condvar::new();
    let (tx, rx) = mpsc::channel::<(usize, Result<R>)>();
    std::thread::scope(|scope| {
        for _ in 0..threads {
            let tx = tx.clone();
            let (next, stop, written, cv, work) = (&next, &stop, &written, &cv, &work);
            scope.spawn(move || loop {
                let i = next.fetch_add(1, Ordering::SeqCst);
                if i >= items.len() || stop.load(Ordering::SeqCst) {
                    break;
                }
                {
                    let mut w = written.lock().unwrap_or_else(|e| e.into_inner());
                    while i >= *w + in_flight && !stop.load(Ordering::SeqCst) {
                        w = cv.wait(w).unwrap_or_else(|e| e.into_inner());
                    }
                }
                if stop.load(Ordering::SeqCst) {
                    break;
                }
                let r = work(i, &items[i]);
                if tx.send((i, r)).is_err() {
                    break;
                }
            });
        }
        drop(tx);
        let mut pending: BTreeMap<usize, Result<R>> = BTreeMap::new();
        let mut expect = 0usize;
        let mut outcome = Ok(());
        for (i, r) in rx.iter() {
            pending.insert(i, r);
            while let Some(r) = pending.remove(&expect) {
                let res = r.and_then(|r| sink(expect, &items[expect], r));
                expect += 1;
                *written.lock().unwrap_or_else(|e| e.into_inner()) = expect;
                cv.notify_all();
                if let Err(e) = res {
                    outcome = Err(e);
                    stop.store(true, Ordering::SeqCst);
                    cv.notify_all();
                    break;
                }
            }
            if outcome.is_err() {
                break;
            }
        }
        outcome
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn order_is_kept_and_errors_stop() {
        let items: Vec<u64> = (0..50).collect();
        let mut seen = Vec::new();
        ordered_map(
            &items,
            3,
            4,
            |_, &x| Ok(x * x),
            |i, _, r| {
                seen.push((i, r));
                Ok(())
            },
        )
        .unwrap();
        assert_eq!(
            seen,
            items
                .iter()
                .map(|&x| (x as usize, x * x))
                .collect::<Vec<_>>()
        );
        let r = ordered_map(
            &items,
            2,
            2,
            |_, &x| {
                if x == 7 {
                    Err(crate::Error::Usage("seven".into()))
                } else {
                    Ok(x)
                }
            },
            |_, _, _| Ok(()),
        );
        assert!(r.is_err());
    }
}
