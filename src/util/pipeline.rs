//! The bounded, ordered worker pool every streaming verb runs on.
//!
//! `threads` workers take items in index order and compute results in parallel; a
//! single sink consumes the results strictly in index order (so files are written
//! in storage order and outputs never depend on scheduling). A [`Window`] bounds what
//! is in flight, finished-but-unwritten results included, and so peak memory: a
//! number of items, or a total weight (the bytes of the checkpoint pieces a
//! streaming pass works on, so that a run of small tensors does not stall the
//! workers behind one large one). The first error stops the pool and is returned; no
//! further items are started.

use std::collections::BTreeMap;
use std::ops::Range;
use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};
use std::sync::{mpsc, Condvar, Mutex};

use crate::error::Result;

/// What the pool lets into flight: the `threads` items after the last one written
/// always, and beyond them an item while the total weight from the oldest unwritten
/// item through it stays within the cap.
#[derive(Clone, Debug)]
pub struct Window {
    /// `cum[i]`: the weight of the items before item `i` (`len + 1` entries).
    cum: Vec<u64>,
    cap: u64,
}

impl Window {
    /// At most `in_flight` of `len` items at once (each weighs 1).
    pub fn items(len: usize, in_flight: usize) -> Window {
        Window::weighted(std::iter::repeat_n(1, len), in_flight as u64)
    }

    /// Items of these weights, at most `cap` of weight at once (beyond the first
    /// `threads`).
    pub fn weighted(weights: impl IntoIterator<Item = u64>, cap: u64) -> Window {
        let mut cum = vec![0u64];
        for w in weights {
            cum.push(cum[cum.len() - 1] + w);
        }
        Window { cum, cap }
    }

    fn len(&self) -> usize {
        self.cum.len() - 1
    }

    /// Whether item `i` may start once `written` items have been written.
    fn admits(&self, i: usize, written: usize, threads: usize) -> bool {
        i < written + threads || self.cum[i + 1] - self.cum[written] <= self.cap
    }

    /// The items to read ahead when item `k` starts: those beginning a window's
    /// weight further on than `k` does, up to as far beyond `k`'s end (for item 0:
    /// from its end), so that over a pass each item is named once, about when the
    /// workers are a window's weight short of it.
    pub fn ahead(&self, k: usize) -> Range<usize> {
        if k >= self.len() {
            return 0..0;
        }
        let lo = if k == 0 {
            self.cum[1]
        } else {
            self.cum[k] + self.cap
        };
        let hi = self.cum[k + 1] + self.cap;
        let starts = &self.cum[..self.len()];
        let first = starts.partition_point(|&c| c < lo).max(k + 1);
        let end = starts.partition_point(|&c| c < hi).max(first);
        first..end
    }
}

/// Runs `work` over `items` on `threads` workers, feeding `sink` in order, with at
/// most `in_flight` items at once (see [`ordered_map_in`]).
pub fn ordered_map<T, R, W, S>(
    items: &[T],
    threads: usize,
    in_flight: usize,
    work: W,
    sink: S,
) -> Result<()>
where
    T: Sync,
    R: Send,
    W: Fn(usize, &T) -> Result<R> + Sync,
    S: FnMut(usize, &T, R) -> Result<()>,
{
    let window = Window::items(items.len(), in_flight.max(threads));
    ordered_map_in(items, threads, &window, work, sink)
}

/// Runs `work` over `items` on `threads` workers, feeding `sink` in order, with what
/// `window` admits in flight (it was made for `items`).
pub fn ordered_map_in<T, R, W, S>(
    items: &[T],
    threads: usize,
    window: &Window,
    work: W,
    mut sink: S,
) -> Result<()>
where
    T: Sync,
    R: Send,
    W: Fn(usize, &T) -> Result<R> + Sync,
    S: FnMut(usize, &T, R) -> Result<()>,
{
    assert_eq!(window.len(), items.len(), "a window made for other items");
    let threads = threads.max(1);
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
                    while !window.admits(i, *w, threads) && !stop.load(Ordering::SeqCst) {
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
    fn a_weighted_window_admits_the_first_threads_and_then_by_weight() {
        // Weights 5, 1, 1, 1, 9, 1 and a cap of 4 (prefix sums 0 5 6 7 8 17 18).
        let w = Window::weighted([5, 1, 1, 1, 9, 1], 4);
        // Two threads, nothing written: items 0 and 1 always; 2 weighs 5+1+1 = 7 > 4.
        assert!(w.admits(0, 0, 2) && w.admits(1, 0, 2) && !w.admits(2, 0, 2));
        // Item 0 written: 1..=3 weigh 3, 1..=4 weigh 12.
        assert!(w.admits(3, 1, 2) && !w.admits(4, 1, 2));
        // Items 0..4 written: item 4 (9, over the cap) is among the first two.
        assert!(w.admits(4, 4, 2) && w.admits(5, 4, 2));
        // Counting items is weighing each 1.
        let c = Window::items(6, 3);
        assert!(c.admits(2, 0, 2) && !c.admits(3, 0, 2) && c.admits(3, 1, 2));
    }

    #[test]
    fn read_ahead_names_every_later_item_once_a_window_early() {
        let w = Window::weighted([5, 1, 1, 1, 9, 1, 0, 2], 4);
        // Prefix sums 0 5 6 7 8 17 18 18 20. Item 0 names the starts in [5, 9): 1–4;
        // item 1 [9, 10), item 2 [10, 11), item 3 [11, 12): none; item 4 [12, 21): 5–7.
        let got: Vec<Range<usize>> = (0..9).map(|k| w.ahead(k)).collect();
        assert_eq!(
            got,
            vec![1..5, 5..5, 5..5, 5..5, 5..8, 8..8, 8..8, 8..8, 0..0]
        );
        let named: Vec<usize> = got.into_iter().flatten().collect();
        assert_eq!(named, (1..8).collect::<Vec<_>>());
    }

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
