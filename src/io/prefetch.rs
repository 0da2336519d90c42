//! Loading ahead on a pool of threads, consuming in order: what keeps a GPU fed while camera
//! frames are decoded on the CPU.

use std::collections::BTreeMap;
use std::ops::ControlFlow;
use std::sync::{Condvar, Mutex};

struct State<T> {
    /// The next item a worker takes.
    next: usize,
    /// Items consumed so far; workers stay within `window` of it.
    consumed: usize,
    done: BTreeMap<usize, std::thread::Result<T>>,
    stop: bool,
}

/// Loads `items` on `jobs` threads, at most `window` ahead of the consumer, and calls `consume`
/// with each result in item order on the calling thread. `consume` returning `Break` stops the
/// run (the workers finish the item in hand). A panic in `load` reaches the caller when its
/// item's turn comes.
pub fn in_order<I, T>(
    items: &[I],
    jobs: usize,
    window: usize,
    load: impl Fn(&I) -> T + Sync,
    mut consume: impl FnMut(usize, T) -> ControlFlow<()>,
) where
    I: Sync,
    T: Send,
{
    let (jobs, window) = (jobs.clamp(1, items.len().max(1)), window.max(jobs.max(1)));
    let state = Mutex::new(State {
        next: 0,
        consumed: 0,
        done: BTreeMap::new(),
        stop: false,
    });
    let (room, ready) = (Condvar::new(), Condvar::new());
    let lock = || state.lock().unwrap_or_else(|p| p.into_inner());
    std::thread::scope(|scope| {
        for _ in 0..jobs {
            scope.spawn(|| loop {
                let mut s = lock();
                while !s.stop && s.next < items.len() && s.next >= s.consumed + window {
                    s = room.wait(s).unwrap_or_else(|p| p.into_inner());
                }
                if s.stop || s.next >= items.len() {
                    return;
                }
                let i = s.next;
                s.next += 1;
                drop(s);
                let result =
                    std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| load(&items[i])));
                lock().done.insert(i, result);
                ready.notify_all();
            });
        }
        let finish = || {
            lock().stop = true;
            room.notify_all();
        };
        for i in 0..items.len() {
            let mut s = lock();
            let result = loop {
                if let Some(r) = s.done.remove(&i) {
                    break r;
                }
                s = ready.wait(s).unwrap_or_else(|p| p.into_inner());
            };
            s.consumed = i + 1;
            drop(s);
            room.notify_all();
            let value = match result {
                Ok(v) => v,
                Err(panic) => {
                    finish();
                    std::panic::resume_unwind(panic);
                }
            };
            if consume(i, value).is_break() {
                break;
            }
        }
        finish();
    });
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::sync::atomic::{AtomicUsize, Ordering};

    #[test]
    fn results_come_in_order_within_the_window() {
        let items: Vec<u64> = (0..200).collect();
        let running_ahead = AtomicUsize::new(0);
        let consumed = AtomicUsize::new(0);
        let mut seen = Vec::new();
        in_order(
            &items,
            4,
            6,
            |&x| {
                // Later items finish first.
                std::thread::sleep(std::time::Duration::from_micros((200 - x) * 20));
                let ahead = x as usize - consumed.load(Ordering::SeqCst);
                running_ahead.fetch_max(ahead, Ordering::SeqCst);
                x * 2
            },
            |i, v| {
                seen.push((i, v));
                consumed.store(i + 1, Ordering::SeqCst);
                ControlFlow::Continue(())
            },
        );
        assert_eq!(
            seen,
            (0..200).map(|i| (i as usize, i * 2)).collect::<Vec<_>>()
        );
        assert!(running_ahead.load(Ordering::SeqCst) < 6 + 1);
    }

    #[test]
    fn a_break_stops_early_and_a_panic_reaches_the_caller() {
        let items: Vec<u32> = (0..50).collect();
        let loaded = AtomicUsize::new(0);
        let mut last = 0;
        in_order(
            &items,
            3,
            4,
            |&x| {
                loaded.fetch_add(1, Ordering::SeqCst);
                x
            },
            |i, _| {
                last = i;
                if i == 5 {
                    ControlFlow::Break(())
                } else {
                    ControlFlow::Continue(())
                }
            },
        );
        assert_eq!(last, 5);
        assert!(
            loaded.load(Ordering::SeqCst) <= 10,
            "the window bounds work past the break"
        );
        let caught = std::panic::catch_unwind(|| {
            in_order(
                &items,
                2,
                2,
                |&x| {
                    assert!(x != 7, "item 7 is broken");
                    x
                },
                |_, _| ControlFlow::Continue(()),
            )
        });
        assert!(caught.is_err());
    }
}
