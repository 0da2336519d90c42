//! SIGINT and SIGTERM during a run: the first lets the batch in flight finish and the output be
//! put in place; a second ends the process at once (what was written stays in the output's
//! .partial file, for --resume).

use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};
use std::sync::Arc;

use anyhow::Context;
use signal_hook::consts::{SIGINT, SIGTERM};

pub struct Signal {
    seen: Arc<AtomicBool>,
    which: Arc<AtomicUsize>,
}

impl Signal {
    pub fn watch() -> anyhow::Result<Self> {
        let seen = Arc::new(AtomicBool::new(false));
        let which = Arc::new(AtomicUsize::new(0));
        for (sig, code) in [(SIGINT, 130), (SIGTERM, 143)] {
            // Checked before the flag is set: only a second signal exits here.
            signal_hook::flag::register_conditional_shutdown(sig, code, seen.clone())
                .context("cannot watch for signals")?;
            signal_hook::flag::register(sig, seen.clone()).context("cannot watch for signals")?;
            signal_hook::flag::register_usize(sig, which.clone(), sig as usize)
                .context("cannot watch for signals")?;
        }
        Ok(Self { seen, which })
    }

    pub fn is_set(&self) -> bool {
        self.seen.load(Ordering::SeqCst)
    }

    /// The signal's name, once one came.
    pub fn received(&self) -> Option<&'static str> {
        match self.which.load(Ordering::SeqCst) as i32 {
            SIGINT => Some("SIGINT"),
            SIGTERM => Some("SIGTERM"),
            _ => None,
        }
    }

    /// 128 + the signal number, as shells report a process the signal ended.
    pub fn exit_code(&self) -> u8 {
        match self.received() {
            Some("SIGTERM") => 143,
            _ => 130,
        }
    }
}
