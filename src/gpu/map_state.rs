//! How an asynchronous buffer map stands: the map callback fills it in (on whichever thread polls
//! the device, or the browser's event loop) and wakes the future or thread waiting on it.
//! Not a `futures` oneshot channel: a thread blocks on it with a timeout (between device polls)
//! and the outcome stays readable by every waiter, while a oneshot hands its value to one
//! receiver, once, and has no timed blocking wait.

use std::sync::{Arc, Condvar, Mutex};
use std::task::Waker;
use std::time::Duration;

/// One map's outcome, once it has landed.
#[derive(Default)]
pub(crate) struct MapState {
    inner: Mutex<MapInner>,
    landed: Condvar,
}

#[derive(Default)]
struct MapInner {
    result: Option<std::result::Result<(), String>>,
    waker: Option<Waker>,
}

impl MapState {
    /// Starts mapping `slice` for reading; its copy must be on the queue already.
    pub fn start(slice: &wgpu::BufferSlice<'_>) -> Arc<Self> {
        let state = Arc::new(Self::default());
        let landed = Arc::clone(&state);
        slice.map_async(wgpu::MapMode::Read, move |r| {
            landed.land(r.map_err(|e| e.to_string()));
        });
        state
    }

    /// The map's outcome once it landed; otherwise `waker` (if any) is woken when it does.
    pub fn outcome(&self, waker: Option<&Waker>) -> Option<std::result::Result<(), String>> {
        let mut inner = self.inner.lock().unwrap_or_else(|p| p.into_inner());
        if inner.result.is_none() {
            if let Some(w) = waker {
                inner.waker = Some(w.clone());
            }
        }
        inner.result.clone()
    }

    /// Waits up to `timeout` for the map's outcome.
    pub fn wait_for(&self, timeout: Duration) -> Option<std::result::Result<(), String>> {
        let inner = self.inner.lock().unwrap_or_else(|p| p.into_inner());
        let (inner, _) = self
            .landed
            .wait_timeout_while(inner, timeout, |i| i.result.is_none())
            .unwrap_or_else(|p| p.into_inner());
        inner.result.clone()
    }

    /// Resolves to the map's outcome.
    pub fn landed(self: &Arc<Self>) -> Landed {
        Landed(Arc::clone(self))
    }

    fn land(&self, result: std::result::Result<(), String>) {
        let mut inner = self.inner.lock().unwrap_or_else(|p| p.into_inner());
        inner.result = Some(result);
        if let Some(w) = inner.waker.take() {
            w.wake();
        }
        self.landed.notify_all();
    }
}

/// The future of [`MapState::landed`].
pub(crate) struct Landed(Arc<MapState>);

impl std::future::Future for Landed {
    type Output = std::result::Result<(), String>;

    fn poll(
        self: std::pin::Pin<&mut Self>,
        cx: &mut std::task::Context<'_>,
    ) -> std::task::Poll<Self::Output> {
        match self.0.outcome(Some(cx.waker())) {
            Some(outcome) => std::task::Poll::Ready(outcome),
            None => std::task::Poll::Pending,
        }
    }
}
